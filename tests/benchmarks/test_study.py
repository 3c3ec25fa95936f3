"""The study end to end at the smoke preset (real env, coach, DAgger, Leaderboard, report), its stage cache, a kill
mid-stage resumed to identical results, the no-test-leakage guarantee at the study's stages, and the dry run."""
import json
from dataclasses import replace

import pytest
import torch

import agents.cilrs.collect as collect_mod
from agents.cilrs.conditions import TestConditionError
from agents.encoders import make_encoder, save_encoder_checkpoint
from benchmarks import study as study_mod
from benchmarks.evaluation import comparable
from benchmarks.study import Study, config_hash, estimate, parse_weights
from benchmarks.study_presets import PRESETS, StudyPreset


@pytest.fixture(scope="module")
def dino_weights(tmp_path_factory):
    # the shipped encoders may not exist yet: a random-init file stands in for a pre-trained one
    path = tmp_path_factory.mktemp("w") / "dino_random.pt"
    save_encoder_checkpoint(path, encoder=make_encoder("random", "resnet18", seed=5), method="dino")
    return str(path)


def run_smoke(out, weights, **kw):
    # one thread: a resumed run must train to the same weights, and the tests stay within 2 cores
    s = Study(preset=PRESETS["smoke"], out=out / "run", weights={"dino": weights}, report_dir=out / "report",
              command="python -m benchmarks.study --preset smoke (test)", log=lambda m: None, threads=1, **kw)
    return s, s.run()


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, dino_weights):
    out = tmp_path_factory.mktemp("smoke")
    s, report = run_smoke(out, dino_weights)
    return out, s, report


def test_smoke_runs_every_stage_and_writes_the_report(smoke):
    out, s, report = smoke
    names = [st["stage"] for st in s.stage_log]
    assert names[:2] == ["encoders", "demos"]
    for m in ("random", "dino"):
        for mode in ("frozen", "finetune"):
            assert f"dagger-{m}-{mode}" in names and f"eval-{m}-{mode}" in names
    for mode in ("frozen", "finetune"):  # the imitation BC (log-likelihood) baseline rows
        assert f"bc-random-{mode}" in names and f"eval-random-{mode}-bcll" in names
    md = (out / "report" / "study_smoke.md").read_text()
    assert md.startswith("<!-- made by: python -m benchmarks.study --preset smoke")
    for title in ("Table 3: route completion", "Table 4: distance completion", "Driving score and infractions",
                  "autopilot (ceiling)", "coach (ceiling)", "Verdict", "72.67 +- 3",
                  "| random | frozen + imitation BC (log-likelihood) |", "dino: best RC of finetune - frozen",
                  "random, finetune: RC of imitation BC (log-likelihood, round 0) vs the paper's L1 loss"):
        assert title in md
    for f in report["figures"]:
        assert (out / "report" / f).stat().st_size > 1000
    interim = (out / "report" / "study_smoke_curves.md").read_text()  # written before the final evaluations
    assert "interim" in interim and "| random | frozen | 1 |" in interim
    # the shared demonstrations: one folder for every method, with recovery noise on some steps
    demos = report["demos"]
    assert demos["frames"] >= 40 and demos["noisy_steps"] > 0
    for run in report["runs"].values():
        log = run["dagger"]["log"]
        assert int(log[0]["train_frames"]) == demos["frames"]
        if "imitation BC" in run["mode"]:  # round 0 only: BC on the demonstrations
            assert len(log) == 1 and len(run["dagger"]["agents"]) == 1
            continue
        assert int(log[1]["frames_used"]) <= PRESETS["smoke"].frame_cap
    # the arithmetic each row ran in is in its records and the report: fine-tuning at the CPU's resolved precision
    for run in report["runs"].values():
        want = s.train_precision() if run["mode"].startswith("finetune") else "fp32"
        assert run["arithmetic"] == {"training": want, "threads": 1, "evaluation": "bf16"}, run["mode"]
    assert "## Arithmetic (from the stage records)" in md and "train_precision=auto" in md
    # a rerun skips every stage (same hashes) and writes the same tables
    s2, report2 = run_smoke(out, s.weights["dino"])
    assert all(st["cached"] for st in s2.stage_log)
    assert report2["rows"] == report["rows"]


def test_the_archive_lets_a_fresh_run_folder_skip_every_stage(tmp_path, dino_weights):
    # a later session on a fresh machine: an empty run folder, the committed archive under the report folder
    torch.set_num_threads(1)
    preset = PRESETS["smoke"].with_overrides(archive=True)
    kw = dict(preset=preset, weights={"dino": dino_weights}, report_dir=tmp_path / "report", log=lambda m: None,
              archive_dir=tmp_path / "archive", threads=1,
              command="python -m benchmarks.study --preset smoke (test)")
    a = Study(out=tmp_path / "a", **kw)
    report = a.run()
    stored = sorted(p.relative_to(a.archive_dir) for p in a.archive_dir.rglob("*") if p.is_file())
    assert any(p.name == "head.pt" for p in stored) and any(p.name.endswith(".episodes.jsonl") for p in stored)
    assert not any(p.name == "agent.pt" or p.suffix == ".npz" for p in stored)  # no full agents, no frames
    b = Study(out=tmp_path / "b", **kw)
    report_b = b.run()
    assert all(st["cached"] for st in b.stage_log)
    assert report_b["rows"] == report["rows"]
    # a fine-tuned agent (not archived) that a half-done evaluation still needs is trained again from its seeds,
    # (to the same weights here), and its half-done evaluation starts over
    run = report["runs"]["dino/finetune"]
    next(a.archive_dir.glob("eval-dino-finetune-*/DONE.json")).unlink()
    c = Study(out=tmp_path / "c", **kw)
    logs = []
    c.log = logs.append
    report_c = c.run()
    assert any("running it again from its seeds" in m for m in logs)
    assert {st["stage"] for st in c.stage_log if not st["cached"]} == {"demos", "dagger-dino-finetune", "eval-dino-finetune"}
    assert (tmp_path / "c" / run["dagger"]["agents"][-1]).is_file()
    assert report_c["rows"] == report["rows"]


def test_training_seeds_and_the_drive_recipes_knobs(tmp_path, dino_weights):
    """train_seeds: one DAgger run per seed (stages "-s<seed>"), the demos and their frozen features shared, a row
    per seed and the training-seed spread in the verdict; the recipe's knobs reach the trainer (docs/cilrs.md)."""
    from agents.cilrs.model import load_cilrs

    preset = PRESETS["smoke"].with_overrides(methods=("dino",), modes=("frozen",), bc_baseline=(), train_seeds=(0, 1),
                                             pool="spatial", standstill_rule=True, demo_cover=True, collect_envs=2,
                                             retrain="finetune", finetune_epochs=1, restart_share=0.5, brake_share=0.5,
                                             overspeed_margin=2.0, restart_after_s=20.0, ceilings="none")
    s = Study(preset=preset, out=tmp_path / "run", weights={"dino": dino_weights}, report_dir=tmp_path / "report",
              log=lambda m: None, threads=1, command="python -m benchmarks.study (test)")
    report = s.run()
    names = [st["stage"] for st in s.stage_log]
    for stage in ("dagger-dino-frozen", "dagger-dino-frozen-s1", "eval-dino-frozen", "eval-dino-frozen-s1"):
        assert stage in names
    assert sorted(report["runs"]) == ["dino/frozen", "dino/frozen/s1"]
    assert [r["train_seed"] for r in report["runs"].values()] == [0, 1]
    md = (tmp_path / "report" / "study_smoke.md").read_text()
    assert "| dino (train seed 1) | frozen |" in md and "per training seed" in md
    # the two seeds encode the shared demonstrations once (one f_E), into one folder outside their stages (a random
    # f_E would differ per seed, and so would its folder)
    (shared,) = (tmp_path / "run" / "features").iterdir()
    assert any((shared / "round_00").iterdir())
    for run in report["runs"].values():
        folder = tmp_path / "run" / run["dagger_folder"]
        assert not (folder / "features" / "round_00").exists()
        record = json.loads((folder / "DONE.json").read_text())
        assert record["config"]["finetune"]["restart_share"] == 0.5 and record["config"]["brake_share"] == 0.5
        assert record["config"]["collect_envs"] == 2
        model = load_cilrs(tmp_path / "run" / run["dagger"]["agents"][-1])
        assert model.config.pool == "spatial" and model.config.standstill_rule
        assert model.config.overspeed_margin is None  # the DAgger rounds drive without the overspeed rule
        assert model.config.restart_after_s is None  # ... and without the restart rule
    # ... and the agents are scored with them: a copy of each file, the stage key says so
    for ev in (tmp_path / "run").glob("eval-dino-frozen*"):
        key = json.loads((ev / "DONE.json").read_text())["config"]
        assert key["overspeed_margin"] == 2.0 and key["restart_after_s"] == 20.0
        copies = sorted((ev / "acting_rules").glob("*.pt"))
        assert copies and all((load_cilrs(c).config.overspeed_margin, load_cilrs(c).config.restart_after_s) == (2.0, 20.0)
                              for c in copies)
    heads = [load_cilrs(tmp_path / "run" / r["dagger"]["agents"][0]).state_dict() for r in report["runs"].values()]
    assert any(not torch.equal(heads[0][k], heads[1][k]) for k in heads[0])  # two trainings, not one twice


def test_a_changed_config_runs_into_a_new_folder():
    a = PRESETS["smoke"]
    assert config_hash({"x": 1, "p": list(a.eval_seeds)}) == config_hash({"p": [0], "x": 1})
    assert config_hash({"x": 1}) != config_hash({"x": 2})


def test_killed_mid_stage_resumes_to_identical_results(tmp_path, smoke, dino_weights, monkeypatch):
    out0, _, report0 = smoke
    calls = {"n": 0}
    real = collect_mod.write_shard

    def dying(*a, **k):  # the process dies right after the first demonstration shard is written
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("simulated kill")
        return real(*a, **k)

    monkeypatch.setattr(collect_mod, "write_shard", dying)
    with pytest.raises(KeyboardInterrupt):
        run_smoke(tmp_path, dino_weights)
    assert not list((tmp_path / "run").glob("demos-*/DONE.json"))
    monkeypatch.setattr(collect_mod, "write_shard", real)
    s, report = run_smoke(tmp_path, dino_weights)
    assert report["rows"] == report0["rows"]
    for key, run in report["runs"].items():
        ref = report0["runs"][key]
        strip = lambda rows: [{k: v for k, v in r.items() if not k.endswith("_s")} for r in rows]  # noqa: E731
        assert strip(run["dagger"]["log"]) == strip(ref["dagger"]["log"])
        for f in (run["dagger"]["agents"][-1],):
            a = torch.load(tmp_path / "run" / f, weights_only=True)["state_dict"]
            b = torch.load(out0 / "run" / f, weights_only=True)["state_dict"]
            assert all(torch.equal(a[k], b[k]) for k in a), key
        for r in range(len(run["dagger"]["agents"])):
            name = f"round_{r:02d}_curve.episodes.jsonl"
            rows = lambda p: [comparable(json.loads(x)) for x in p.read_text().splitlines()[1:]]  # noqa: E731
            assert sorted(map(json.dumps, rows(tmp_path / "run" / run["eval_folder"] / name))) == \
                   sorted(map(json.dumps, rows(out0 / "run" / ref["eval_folder"] / name)))


def test_the_study_refuses_test_conditions_before_driving(tmp_path, dino_weights):
    def no_env():
        raise AssertionError("no env may be built")

    for routes in (("Town02-test-00",), ("Town01-train-00", "Town04-test-02")):
        preset = replace(PRESETS["smoke"], train_routes=routes)
        s = Study(preset=preset, out=tmp_path, weights={"dino": dino_weights}, expert=object(), env_fn=no_env,
                  log=lambda m: None)
        with pytest.raises(TestConditionError, match="demonstrations"):
            s.stage_demos()
        enc = {"random": {"weights": None}}
        with pytest.raises(TestConditionError, match="DAgger collection"):
            s.stage_dagger("random", "frozen", enc, {"hash": "x", "result": {"data": "d"}})


def test_options_and_bad_input(tmp_path, dino_weights):
    assert parse_weights(f"dino={dino_weights}") == {"dino": dino_weights}
    with pytest.raises(ValueError, match="valid"):
        parse_weights(f"fancy={dino_weights}")
    with pytest.raises(FileNotFoundError):
        parse_weights("vpr=/nowhere.pt")
    with pytest.raises(ValueError, match="valid"):
        StudyPreset(modes=("frozen", "half"))
    with pytest.raises(ValueError, match="unknown StudyPreset settings"):
        PRESETS["lite"].with_overrides(epochz=3)
    with pytest.raises(ValueError, match="preset="):
        study_mod.StudyOptions(preset="huge")
    with pytest.raises(ValueError, match="threads"):
        study_mod.StudyOptions(threads=0)
    with pytest.raises(ValueError, match=r"eval_precision='half'; valid: \['auto', 'fp32', 'bf16'\]"):
        StudyPreset(eval_precision="half")


def test_dry_run_estimates_every_stage_from_rates():
    rates = {"reset_s": 1.0, "demo_steps_per_s": 40.0, "dagger_steps_per_s": 14.0, "feature_img_per_s": 200.0,
             "head_frames_per_s": 5000.0, "finetune_frames_per_s": 12.0, "eval_steps_per_s_per_worker": 20.0}
    rows = estimate(replace(PRESETS["lite"], modes=("frozen", "finetune")), rates)
    by = {r["stage"].split(" ")[0]: r for r in rows}
    assert {"demos", "dagger-<method>-frozen", "dagger-<method>-finetune", "eval-<method>-frozen", "total"} <= set(by)
    assert by["dagger-<method>-frozen"]["hours"] < by["dagger-<method>-finetune"]["hours"]
    assert by["total"]["hours"] > by["demos"]["hours"]


def test_dry_run_refuses_rates_measured_on_another_device(tmp_path):
    from benchmarks.study import dry_run

    path = tmp_path / "rates.json"
    path.write_text(json.dumps({"device": "cpu", "reset_s": 1.0}))
    with pytest.raises(ValueError, match="measured on 'cpu' and preset full runs on 'cuda'"):
        dry_run(PRESETS["full"], rates_path=path, log=lambda m: None)


def test_set_changes_one_setting_by_its_type_and_names_the_valid_ones():
    from benchmarks.study import apply_settings

    lite = PRESETS["lite"]
    p = apply_settings(lite, ["modes=frozen,finetune", "train_precision=bf16", "final_routes=8", "archive=false"])
    assert p.modes == ("frozen", "finetune") and p.train_precision == "bf16" and p.final_routes == 8
    assert p.archive is False and p.name == "lite-custom" and p.demo_frames == lite.demo_frames
    assert apply_settings(lite, []) is lite
    # lite-frozen shares lite's run folder and archive (same stage hashes: its stages are lite's frozen ones);
    # a custom preset gets its own
    frozen = PRESETS["lite-frozen"]
    assert frozen.modes == ("frozen",) and lite.modes == ("finetune",) and frozen.home_name == "lite"
    assert replace(frozen, modes=lite.modes, name="lite", home="") == lite
    assert Study(preset=frozen, out="unused").archive_dir == study_mod.ARCHIVE_ROOT / "lite"
    assert apply_settings(frozen, ["rounds=1"]).home_name == "lite-frozen-custom"
    with pytest.raises(ValueError, match="demo_frames"):
        apply_settings(lite, ["demo_framez=3"])
    with pytest.raises(ValueError, match="not int"):
        apply_settings(lite, ["rounds=two"])
    with pytest.raises(ValueError, match="valid"):
        apply_settings(lite, ["train_precision=fp8"])


def test_the_archive_keeps_a_training_stage_once_it_is_done(tmp_path):
    s = Study(preset=PRESETS["smoke"], out=tmp_path / "run", archive_dir=tmp_path / "archive", log=lambda m: None)
    for name in ("dagger-dino-finetune-0123456789", "final-dino-finetune-r00-0123456789"):
        d = tmp_path / "run" / name
        d.mkdir(parents=True)
        (d / "dagger_log.csv").write_text("round\n0\n")
    assert [p.parent.name for p in s.archive_files(tmp_path / "run" / "dagger-dino-finetune-0123456789")] == []
    assert len(s.archive_files(tmp_path / "run" / "final-dino-finetune-r00-0123456789")) == 1  # rows as they come
    (tmp_path / "run" / "dagger-dino-finetune-0123456789" / "DONE.json").write_text("{}")
    assert len(s.archive_files(tmp_path / "run" / "dagger-dino-finetune-0123456789")) == 2


def test_the_verdict_calls_a_gap_inside_the_seed_spread_unresolved():
    from benchmarks.study import make_verdict

    def run(method, success, std):
        summary = {s: {"success_rate": {"mean": success, "std": std}, "route_completion": {"mean": 30.0, "std": std},
                       "routes": {"mean": 10}, "seeds": [0, 1, 2]} for s in ("eval", "test")}
        return {"method": method, "mode": "finetune",
                "eval": {"every_round_final": False, "best_round": 0, "last_round": 0, "final": {0: {"summary": summary}}}}

    def headline(dino, supervised, std=1.0):
        runs = {"a": run("supervised", supervised, std), "b": run("dino", dino, std)}
        return next(v for v in make_verdict(runs=runs, preset=PRESETS["lite"]) if "headline" in v)

    assert "is not resolved here" in headline(0.0, 0.0, 0.0) and "neither completes a route" in headline(0.0, 0.0, 0.0)
    assert "is not resolved here" in headline(5.0, 4.5) and "within the seed spread" in headline(5.0, 4.5)
    assert " holds here: dino - supervised = +6.0" in headline(8.0, 2.0)
    assert "does not hold here: dino - supervised = -6.0" in headline(2.0, 8.0)


def test_a_second_process_on_the_run_folder_waits_for_a_stage_and_finds_it_done(tmp_path):
    import fcntl
    import threading

    study = Study(preset=PRESETS["smoke"], out=tmp_path, log=lambda m: None)
    config, calls, out = {"x": 1}, [], {}
    folder = tmp_path / f"toy-{config_hash(config)}"
    with open(tmp_path / f".{folder.name}.lock", "a") as f:  # another process is inside that stage
        fcntl.flock(f, fcntl.LOCK_EX)
        t = threading.Thread(target=lambda: out.update(rec=study.run_stage("toy", config, lambda d: calls.append(d))))
        t.start()
        t.join(0.5)
        assert t.is_alive() and not calls  # waiting, not running the stage a second time
        folder.mkdir()  # the other process finishes the stage, then lets go
        (folder / "DONE.json").write_text(json.dumps({"stage": "toy", "seconds": 2.0, "result": 7}))
        fcntl.flock(f, fcntl.LOCK_UN)
    t.join(30)
    assert not t.is_alive() and not calls and out["rec"]["result"] == 7


def test_a_stage_another_process_holds_is_skipped_without_waiting_when_asked(tmp_path):
    import fcntl

    study = Study(preset=PRESETS["smoke"], out=tmp_path, log=lambda m: None)
    config, calls = {"x": 2}, []
    folder = tmp_path / f"toy-{config_hash(config)}"
    with open(tmp_path / f".{folder.name}.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        assert study.run_stage("toy", config, lambda d: calls.append(d), wait=False) is None and not calls
        fcntl.flock(f, fcntl.LOCK_UN)
    assert study.run_stage("toy", config, lambda d: calls.append(d) or 5, wait=False)["result"] == 5


def test_a_resumed_stage_records_the_seconds_of_every_process_that_worked_on_it(tmp_path):
    study = Study(preset=PRESETS["smoke"], out=tmp_path, log=lambda m: None)
    config = {"x": 3}
    folder = tmp_path / f"toy-{config_hash(config)}"
    folder.mkdir()
    (folder / "seconds-1-1.json").write_text("100.0")  # what a killed earlier process left behind
    rec = study.run_stage("toy", config, lambda d: 1)
    assert 100.0 <= rec["seconds"] < 130.0 and rec["seconds_last_process"] < 30.0
    assert study.stage_log[-1]["every_process"]


def test_measure_rates_times_every_unit_the_dry_run_needs():
    from agents.hardware import bf16_units, resolve_precision
    from benchmarks.study import measure_rates

    rates = measure_rates(PRESETS["smoke"], steps=5, images=8, threads=1, log=lambda m: None)
    keys = ["reset_s", "demo_steps_per_s", "dagger_steps_per_s", "feature_img_per_s", "head_frames_per_s",
            "finetune_frames_per_s", "eval_steps_per_s_per_worker"]
    if bf16_units():  # the bf16 probe runs where it is cheap, or where the preset asks for bf16
        keys.append("finetune_bf16_frames_per_s")
    for key in keys:
        assert rates[key] > 0, key
    assert rates["device"] == "cpu" and rates["threads"] == 1 and rates["bf16_units"] == bf16_units()
    assert rates["train_precision"] == resolve_precision("auto") and rates["eval_precision"] == "bf16"
    if not torch.cuda.is_available():  # the full preset's rates are measured on the GPU machine that runs it
        with pytest.raises(RuntimeError, match="no CUDA device"):
            measure_rates(PRESETS["full"], steps=5, images=8, log=lambda m: None)


def test_auto_precision_follows_the_cpu_and_keeps_the_stage_keys_of_the_value_it_resolves_to(monkeypatch):
    import agents.hardware as hw

    lite, dag = PRESETS["lite"], {"hash": "0123456789"}
    assert lite.train_precision == lite.eval_precision == "auto"
    for flags, want in (("fpu sse2 avx2 avx512f", "fp32"), ("fpu avx512f avx512_bf16 amx_bf16 amx_tile", "bf16")):
        monkeypatch.setattr(hw, "cpu_flags", lambda path="/proc/cpuinfo", f=flags: frozenset(f.split()))
        auto = Study(preset=lite, out="unused", threads=1)
        explicit = Study(preset=lite.with_overrides(train_precision=want, eval_precision=want), out="unused", threads=1)
        assert auto.train_precision() == auto.eval_precision() == want
        assert auto.train_options("finetune").amp == (want == "bf16") and not auto.train_options("frozen").amp
        # the same stage folders as the explicit value: runs made with train/eval_precision=bf16 resume under auto
        assert auto.train_options("finetune") == explicit.train_options("finetune")
        assert config_hash(auto._eval_base(dag)) == config_hash(explicit._eval_base(dag))
        assert "emulated" not in auto.arithmetic_note()
    # bf16 asked of a CPU without bf16 units is honoured, with a warning
    monkeypatch.setattr(hw, "cpu_flags", lambda path="/proc/cpuinfo": frozenset({"fpu", "avx2"}))
    bf16 = Study(preset=lite.with_overrides(train_precision="bf16"), out="unused", threads=1)
    assert bf16.train_options("finetune").amp and "runs emulated" in bf16.arithmetic_note()


def test_the_dry_run_follows_the_cpu_it_runs_on():
    from benchmarks.study_rates import rates_caveats

    rates = {"reset_s": 1.0, "demo_steps_per_s": 40.0, "dagger_steps_per_s": 14.0, "feature_img_per_s": 200.0,
             "head_frames_per_s": 5000.0, "finetune_frames_per_s": 12.0, "finetune_bf16_frames_per_s": 24.0,
             "eval_steps_per_s_per_worker": 20.0, "bf16_units": ["amx_bf16"], "eval_precision": "bf16", "threads": 2}
    lite = PRESETS["lite"]

    def finetune_hours(preset, flags):
        return next(r["hours"] for r in estimate(preset, rates, flags=flags) if r["stage"].startswith("dagger-"))

    amx, plain = "avx512f amx_bf16", "avx2"
    assert finetune_hours(lite, plain) > 1.5 * finetune_hours(lite, amx)  # fp32 there: the fp32 rate
    assert finetune_hours(lite, plain) == finetune_hours(lite.with_overrides(train_precision="fp32"), amx)
    assert rates_caveats(lite, rates, threads=2, flags=amx) == []
    notes = rates_caveats(lite, rates, threads=1, flags=plain)
    assert len(notes) == 3 and "measure them here" in notes[0] and "runs in fp32 here" in notes[1]


def test_the_study_trains_on_every_core_unless_told(monkeypatch):
    from agents.hardware import default_threads

    assert study_mod.StudyOptions().threads is None
    assert Study(preset=PRESETS["smoke"], out="unused").threads == default_threads()
    assert Study(preset=PRESETS["smoke"], out="unused", threads=3).threads == 3
    with pytest.raises(ValueError, match="threads"):
        Study(preset=PRESETS["smoke"], out="unused", threads=0)
    seen = []

    class FakeStudy:
        def __init__(self, **kw):
            seen.append(kw["threads"])

        def run(self):
            return {"verdict": []}

    monkeypatch.setattr(study_mod, "Study", FakeStudy)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    study_mod.main(["--preset", "smoke"])
    study_mod.main(["--preset", "smoke", "--threads", "1"])
    assert seen == [2, 1]
    before = torch.get_num_threads()
    try:  # a training stage sets them at its start (an in-process evaluation leaves one thread)
        torch.set_num_threads(1)
        assert Study(preset=PRESETS["smoke"], out="unused", threads=2).use_threads() == 2 == torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


def test_the_study_evaluates_through_the_leaderboard_runner_on_its_explicit_routes():
    from benchmarks.leaderboard import LeaderboardOptions, agent_policy, make_jobs

    opts = LeaderboardOptions(agent="autopilot", splits=("eval", "test"), seeds=(0,),
                              route_ids=PRESETS["smoke"].eval_routes)
    jobs, routes = make_jobs(opts)
    assert routes == {"eval": ["Town01-train-00"], "test": ["Town02-test-00"]} and len(jobs) == 2
    with pytest.raises(ValueError, match="no route of split"):
        make_jobs(LeaderboardOptions(agent="autopilot", splits=("eval", "test"), route_ids=("Town01-train-00",)))
    with pytest.raises(ValueError, match="valid"):
        LeaderboardOptions(precision="half")
    # the episode log's header names the precision only where it is not fp32 on the CPU (older logs resume)
    assert agent_policy(LeaderboardOptions(agent="cilrs:a.pt"))[1] == {}
    policy, extra = agent_policy(LeaderboardOptions(agent="cilrs:a.pt", precision="bf16"))
    assert extra == {"precision": "bf16"} and policy.keywords == {"path": "a.pt", "precision": "bf16", "device": "cpu"}
    assert agent_policy(LeaderboardOptions(agent="autopilot", precision="bf16")) == ("autopilot", {})


def test_the_committed_lite_archive_resumes_every_stage(tmp_path, monkeypatch):
    # a fresh clone's --preset lite and --preset lite-frozen, on a CPU with bf16 units as the archive's: every stage
    # key must name an archived folder, or hours of training and evaluation run again (benchmarks/study_pipeline.py
    # KEY_NEUTRAL keeps settings added since out of the keys)
    import agents.hardware as hw

    if not (study_mod.ARCHIVE_ROOT / "lite").is_dir():
        pytest.skip("no committed lite archive")
    monkeypatch.setattr(hw, "cpu_flags", lambda path="/proc/cpuinfo": frozenset({"avx512_bf16", "amx_bf16"}))
    real = Study._run_stage_locked

    def cached_only(self, name, config, fn, *, h, d, done):
        assert done.is_file(), f"{d.name}: no such stage in the archive (its key changed)"
        return real(self, name, config, fn, h=h, d=d, done=done)

    monkeypatch.setattr(Study, "_run_stage_locked", cached_only)
    for name in ("lite", "lite-frozen"):
        s = Study(preset=PRESETS[name], out=tmp_path / "run", report_dir=tmp_path / name, log=lambda m: None, threads=1)
        report = s.run()
        assert s.stage_log and all(st["cached"] for st in s.stage_log)
        assert {r["arithmetic"]["evaluation"] for r in report["runs"].values()} == {"bf16"}


def test_the_preset_names_its_coach_and_its_stages_key_on_that_file(tmp_path, smoke):
    from agents.coach import DEFAULT_COACH_PATH
    from agents.coach.coach_file import load_coach_file, save_coach_file

    out, s, _ = smoke
    assert s.preset.coach_path == DEFAULT_COACH_PATH  # the default: the cloned coach
    assert "demonstrations and DAgger labels by the coach `agents/coach/checkpoints/coach.zip`" in \
        (out / "report" / "study_smoke.md").read_text()
    policy = load_coach_file(DEFAULT_COACH_PATH)
    with torch.no_grad():
        next(policy.parameters()).add_(1e-3)  # another coach: other weights, another file hash
    other = tmp_path / "other_coach.zip"
    save_coach_file(policy, other)
    s2 = Study(preset=PRESETS["smoke"].with_overrides(coach=str(other)), out=tmp_path / "run", log=lambda m: None)
    assert s2.expert_id()["sha256"] != s.expert_id()["sha256"]
    assert s2.expert.coach.policy is not None
    with pytest.raises(FileNotFoundError, match="missing.zip"):
        Study(preset=PRESETS["smoke"].with_overrides(coach=str(tmp_path / "missing.zip")), out=tmp_path / "r2",
              log=lambda m: None).expert
