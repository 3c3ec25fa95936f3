"""What the CPU offers a trainer or an evaluator: bfloat16 units (the arithmetic to pick) and cores (torch threads).

bfloat16 pays only where the CPU has it in hardware. With AMX or AVX512-BF16 units, bf16 autocast fine-tunes
resnet18 at 64x114 at ~1.9x the fp32 frames/s (results/study_rates_lite.json); without them PyTorch emulates it,
and a training step ran 26x slower than fp32, the bf16 encoder's forward 6.6x slower (docs/study.md). So the
setting "auto" resolves to bf16 where the CPU's flags name such a unit and to fp32 elsewhere: never slower than
fp32 (on CUDA: bf16 where the GPU supports it). It imports nothing heavy on the CPU path, so any trainer or
benchmark can resolve its settings before it builds a model.
"""
from __future__ import annotations

import functools
import os
from typing import Iterable, Optional, Union

PRECISIONS = ("fp32", "bf16")  # what a model runs in
PRECISION_CHOICES = ("auto", *PRECISIONS)  # what a setting may say
BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of CPUs that run bf16 in hardware

Flags = Union[str, Iterable[str]]


@functools.lru_cache(maxsize=None)
def cpu_flags(path: str = "/proc/cpuinfo") -> frozenset:
    """The CPU's feature flags (the first ``flags`` line of Linux's /proc/cpuinfo); empty where there is none
    (macOS, Windows), so "auto" is then fp32."""
    try:
        with open(path) as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip() == "flags":
                    return frozenset(value.split())
    except OSError:
        pass
    return frozenset()


def bf16_units(flags: Optional[Flags] = None) -> list:
    """The bf16 units among ``flags`` (a flags line or its words; None: this CPU's), e.g. ['amx_bf16']."""
    words = cpu_flags() if flags is None else set(flags.split() if isinstance(flags, str) else flags)
    return [f for f in BF16_FLAGS if f in words]


def check_precision(value: str, *, name: str = "precision") -> str:
    """``value`` if it is one of PRECISION_CHOICES; else a ValueError naming them."""
    if value not in PRECISION_CHOICES:
        raise ValueError(f"{name}={value!r}; valid: {list(PRECISION_CHOICES)} (auto: bf16 where the CPU has bf16 "
                         f"units, {' or '.join(BF16_FLAGS)} in its flags, else fp32)")
    return value


def resolve_precision(value: str, *, device: str = "cpu", flags: Optional[Flags] = None,
                      name: str = "precision") -> str:
    """'fp32' or 'bf16' for a precision setting on ``device``: an explicit one as it is; 'auto' on the CPU from
    its ``flags`` (None: this CPU's), on CUDA bf16 where torch says the GPU supports it (Ampere and later)."""
    check_precision(value, name=name)
    if value != "auto":
        return value
    if str(device).split(":")[0] == "cuda":
        import torch  # only here: the CPU path stays free of torch

        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if bf16_units(flags) else "fp32"


def default_threads(environ: Optional[dict] = None) -> int:
    """Torch threads for a job that may use the whole CPU: OMP_NUM_THREADS where it is set (the user's word on
    how many cores this job gets), else every core this process may run on (its affinity mask, which a
    container's CPU set or ``taskset`` narrows; os.cpu_count() where the OS has no masks)."""
    env = os.environ if environ is None else environ
    given = (env.get("OMP_NUM_THREADS") or "").strip()
    if given.isdigit() and int(given) >= 1:
        return int(given)
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)
