"""agents.hardware: "auto" precision from the CPU's flags (bf16 only where the CPU has bf16 units, never slower
than fp32), explicit values honoured, bad values named; the default torch threads."""
import pytest

from agents import hardware
from agents.hardware import bf16_units, check_precision, cpu_flags, default_threads, resolve_precision

# /proc/cpuinfo flags lines, shortened: an AMD EPYC without bf16 units, an Intel Xeon with AMX, a Zen 4 with AVX512-BF16
EPYC_ROME = "fpu vme de pse tsc msr sse sse2 ssse3 fma cx16 sse4_1 sse4_2 avx f16c avx2 sha_ni"
XEON_AMX = "fpu sse2 avx2 avx512f avx512bw avx512_vnni avx512_bf16 avx512_fp16 amx_bf16 amx_tile amx_int8"
ZEN4 = "fpu sse2 avx2 avx512f avx512bw avx512_vnni avx512_bf16 avx512_vbmi2"


def test_auto_is_bf16_only_where_the_flags_name_a_bf16_unit():
    assert resolve_precision("auto", flags=EPYC_ROME) == "fp32"
    assert resolve_precision("auto", flags=XEON_AMX) == "bf16"
    assert resolve_precision("auto", flags=ZEN4) == "bf16"
    assert resolve_precision("auto", flags="") == "fp32"  # no /proc/cpuinfo (macOS, Windows)
    assert resolve_precision("auto", flags=XEON_AMX.split()) == "bf16"  # a flags line or its words
    assert bf16_units(XEON_AMX) == ["amx_bf16", "avx512_bf16"] and bf16_units(EPYC_ROME) == []
    # a flag that only contains the name is not the flag
    assert resolve_precision("auto", flags="avx512_bf16_extra amx_bf16x") == "fp32"


def test_explicit_precision_is_honoured_and_cuda_auto_asks_the_gpu(monkeypatch):
    import torch

    for flags in (EPYC_ROME, XEON_AMX):
        assert resolve_precision("fp32", flags=flags) == "fp32"
        assert resolve_precision("bf16", flags=flags) == "bf16"  # the user's choice, even where it is emulated
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    for supported, want in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda s=supported: s)
        assert resolve_precision("auto", device="cuda", flags=EPYC_ROME) == want
        assert resolve_precision("auto", device="cuda:1", flags=EPYC_ROME) == want


def test_a_bad_precision_names_the_valid_choices():
    with pytest.raises(ValueError, match=r"train_precision='fp16'; valid: \['auto', 'fp32', 'bf16'\]"):
        resolve_precision("fp16", name="train_precision")
    with pytest.raises(ValueError, match="valid"):
        check_precision("BF16")


def test_cpu_flags_reads_the_first_flags_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nmodel name\t: x\nflags\t\t: {XEON_AMX}\n\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert cpu_flags(str(info)) == frozenset(XEON_AMX.split())
    assert cpu_flags(str(tmp_path / "absent")) == frozenset()


def test_default_threads_is_omp_num_threads_where_set_else_every_core_the_process_may_use(monkeypatch):
    assert default_threads({"OMP_NUM_THREADS": "3"}) == 3
    monkeypatch.setattr(hardware.os, "sched_getaffinity", lambda pid: {0, 1, 4, 5}, raising=False)
    assert default_threads({}) == 4
    assert default_threads({"OMP_NUM_THREADS": ""}) == 4 and default_threads({"OMP_NUM_THREADS": "0"}) == 4
    monkeypatch.delattr(hardware.os, "sched_getaffinity", raising=False)
    monkeypatch.setattr(hardware.os, "cpu_count", lambda: 6)
    assert default_threads({}) == 6
