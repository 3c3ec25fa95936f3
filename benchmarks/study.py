"""The study end to end: encoders -> shared demonstrations -> DAgger per method and mode -> Leaderboard -> report.

    python -m benchmarks.study --preset smoke                 # every stage at tiny sizes (minutes, 2 CPU cores)
    python -m benchmarks.study --preset lite --dry-run        # each stage's estimated time from measured rates
    python -m benchmarks.study --preset lite --measure-rates  # measure the rates --dry-run reads (minutes)
    python -m benchmarks.study --preset lite                  # the same command after a kill resumes
    python -m benchmarks.study --preset lite --weights dino=runs/dino_lite/encoder.pt,vpr=runs/vpr_lite/encoder.pt

Stages (benchmarks/study_presets.py has their settings), each in the run folder ``--out`` (runs/study_<preset>):

    encoders-H             which f_E each method gets: the shipped file (make_encoder(method, arch)), a
                           ``--weights METHOD=PATH``, or the seeded random init; the preset's extra methods
                           (imagenet, supervised_scene, ...) join when their weights file exists
    demos-H                round-0 coach demonstrations, collected ONCE and shared by every method (the same
                           frames: a controlled comparison), on the train split only, with recovery noise on the
                           executed action while the label stays the coach's (agents/cilrs/recovery.py)
    dagger-METHOD-MODE-H   DAgger rounds 0..R with the coach correcting (agents/cilrs/dagger.py); a round's kept
                           frames are capped at frame_cap_fraction x demo_frames (Roach: ~20 % per round).
                           frozen: f_E fixed, features cached once per frame (agents/cilrs/frozen.py); finetune:
                           f_E trained (the paper)
    eval-METHOD-MODE-H     every round's agent on split eval (train towns, eval weathers: the paper's "train town
                           & weather") and test ("new town & weather"), busy traffic, batched lockstep
                           (benchmarks.leaderboard run folders); per-round curves on ``curve_routes`` routes,
                           the last round and the best one (chosen on the eval split's curve DS, never on test)
                           on ``final_routes`` (all 76 when None)
    ceilings-H             the autopilot and the coach: the committed results files, or rerun at this scale
    report                 results/study_<preset>/: Tables 3-4 in the paper's format, DS and
                           infractions/km, Figs 1-2, the paper's numbers, a verdict (rewritten at every run)

Caching: a stage's folder is named by a hash of its config (upstream stages' hashes included); a finished stage
(DONE.json) with the same hash is skipped; a changed config runs again into a new folder. Stages write
atomically and long ones resume from their own shards / epoch checkpoints / episode rows, so a killed run loses
at most the episode or epoch in flight. Every training stage refuses test towns/routes/weathers
(agents/cilrs/conditions.py).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

try:
    import fcntl  # POSIX: per-stage locks (Study._stage_lock)
except ImportError:  # Windows: one process per run folder is then the user's to keep
    fcntl = None

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np

from benchmarks.results_io import RESULTS
from benchmarks.study_rates import dry_run, episode_steps_estimate, estimate, measure_rates  # noqa: F401 (the CLI, tests)
from benchmarks.study_presets import EVAL_SPLITS, MODES, PAPER_ROW_OF, PAPER_TABLES, PRESETS, StudyPreset
from carlalite_env.atomic import atomic_path, is_temporary, write_text
from carlalite_env.cli import option, parse_settings
from carlalite_env.digest import file_sha256
from carlalite_env.progress import progress_bar

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE_ROOT = RESULTS / "study_archive"  # <preset>/: the stages' small files, committed
SPLIT_TITLE = {"eval": "train town & weather", "test": "new town & weather"}
RATES_NAME = "study_rates_{preset}.json"
ARCHIVE_SUFFIXES = (".json", ".jsonl", ".csv", ".md")  # a stage folder's small files (records, logs, rows)
BC_SUFFIX, BC_LABEL = "-bcll", " + imitation BC (log-likelihood)"  # the BC baseline's stage/row names
ARCHIVE_EVERY = 12  # [episodes] an evaluation copies its rows to the archive this often


# ------------------------------------------------------------------------------------------------ helpers

def config_hash(config: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:10]


def _repo_path(path: Path) -> str:
    """``path`` as the repository-relative name a report cites (``results/leaderboard_autopilot.json``)."""
    return path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else str(path)


def portable(d: Mapping[str, Any]) -> Dict[str, Any]:
    """A config without machine paths (weights are named by their sha256), so a stage's hash is the same on
    another machine or checkout."""
    return {k: v for k, v in d.items() if k != "weights"}


def parse_weights(text: str) -> Dict[str, str]:
    """'dino=a.pt,vpr=b.pt' -> {"dino": "a.pt", "vpr": "b.pt"} (methods checked against ENCODER_METHODS)."""
    from agents.encoders import ENCODER_METHODS

    out: Dict[str, str] = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        method, sep, path = part.partition("=")
        if not sep or not path:
            raise ValueError(f"--weights takes METHOD=PATH[,METHOD=PATH...], got {part!r}")
        if method not in ENCODER_METHODS or method == "random":
            raise ValueError(f"--weights method {method!r}; valid: {[m for m in ENCODER_METHODS if m != 'random']}")
        if not Path(path).is_file():
            raise FileNotFoundError(f"--weights {method}={path}: no such file")
        out[method] = path
    return out


# ------------------------------------------------------------------------------------------------ the study

CLOCK_EVERY_S = 30.0


@contextlib.contextmanager
def _clock(d: Path):
    """Keeps ``d/seconds-<pid>-<start>.json`` (archived with the stage) at this process's time inside the stage,
    rewritten every CLOCK_EVERY_S, so a stage that was killed and resumed, in the same run folder or in one restored
    from the archive, records the time of every process that worked on it (``_clocked_seconds``), not only the
    last one's (at most CLOCK_EVERY_S lost per kill)."""
    import threading

    t0, stop = time.time(), threading.Event()
    path = d / f"seconds-{os.getpid()}-{int(t0)}.json"

    def tick():
        while not stop.wait(CLOCK_EVERY_S):
            write_text(path, f"{time.time() - t0:.1f}")

    write_text(path, "0.0")
    th = threading.Thread(target=tick, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()
        write_text(path, f"{time.time() - t0:.1f}")


def _clocked_seconds(d: Path) -> float:
    return sum(float(f.read_text() or 0) for f in d.glob("seconds-*.json") if not is_temporary(f))


class Study:
    """Runs (and resumes) the stages of one preset in ``out``; ``expert``/``env_fn`` override the coach and
    the env (tests). ``command`` heads every report file."""

    def __init__(self, *, preset: StudyPreset, out: str | os.PathLike, weights: Optional[Mapping[str, str]] = None,
                 report_dir: Optional[str | os.PathLike] = None, expert: Any = None,
                 env_fn: Optional[Callable[[], Any]] = None, command: Optional[str] = None,
                 archive_dir: Optional[str | os.PathLike] = None, log: Callable[[str], None] = print):
        self.preset = preset
        self.out = Path(out)
        self.weights = dict(weights or {})
        self.report_dir = Path(report_dir) if report_dir else RESULTS / f"study_{preset.name}"
        self._expert, self.env_fn, self.log = expert, env_fn, log
        self.command = command or "python -m benchmarks.study " + " ".join(sys.argv[1:])
        self.stage_log: List[Dict[str, Any]] = []
        self._stages: Dict[str, tuple] = {}
        self._rebuilt: set = set()  # stage folders run again in this process (rebuild_stage)
        self._held: set = set()  # stage folders whose lock this process holds (_stage_lock)
        self.archive_dir = Path(archive_dir) if archive_dir else ARCHIVE_ROOT / preset.home_name

    # -------------------------------------------------------------------------------------------- stages
    def run_stage(self, name: str, config: Mapping[str, Any], fn: Callable[[Path], Any], *,
                  wait: bool = True) -> Dict[str, Any] | None:
        """Run ``fn(folder)`` unless ``name-hash(config)/DONE.json`` exists; returns that stage's record."""
        h = config_hash(config)
        d = self.out / f"{name}-{h}"
        done = d / "DONE.json"
        self._stages[d.name] = (name, config, fn)  # how to rebuild it (rebuild_stage)
        with self._stage_lock(d.name, wait=wait) as held:
            return self._run_stage_locked(name, config, fn, h=h, d=d, done=done) if held else None

    @contextlib.contextmanager
    def _stage_lock(self, folder: str, *, wait: bool = True):
        """One process at a time per stage folder: a second ``python -m benchmarks.study`` (or a helper script) on
        the same run folder waits here, then finds the stage done instead of writing the same rows twice. With
        ``wait=False`` it yields False at once instead of waiting, so the caller can do other work first."""
        if folder in self._held or fcntl is None:  # a stage this process is already inside (or no POSIX locks)
            yield True
            return
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / f".{folder}.lock", "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if not wait:
                    self.log(f"[study] {folder}: another process is running this stage; coming back to it later")
                    yield False
                    return
                self.log(f"[study] {folder}: another process is running this stage; waiting for it to finish")
                fcntl.flock(f, fcntl.LOCK_EX)
            self._held.add(folder)
            try:
                yield True
            finally:
                self._held.discard(folder)
                fcntl.flock(f, fcntl.LOCK_UN)

    def _run_stage_locked(self, name: str, config: Mapping[str, Any], fn: Callable[[Path], Any], *, h: str, d: Path,
                          done: Path) -> Dict[str, Any]:
        if done.is_file():
            rec = json.loads(done.read_text())
            self.log(f"[study] {name}: done already ({d.name}, {rec['seconds']:.0f} s when run)")
            self.stage_log.append({"stage": name, "folder": d.name, "seconds": rec["seconds"], "cached": True,
                                   "every_process": "seconds_last_process" in rec})
            return rec
        d.mkdir(parents=True, exist_ok=True)
        write_text(d / "config.json", json.dumps(config, indent=1, sort_keys=True, default=str))
        self.log(f"[study] {name}: running in {d}")
        t0 = time.time()
        with _clock(d):
            result = fn(d)
        rec = {"stage": name, "hash": h, "folder": d.name, "config": config, "result": result,
               "seconds": round(_clocked_seconds(d), 1), "seconds_last_process": round(time.time() - t0, 1)}
        write_text(done, json.dumps(rec, indent=1, sort_keys=True, default=str))
        if self.preset.archive:
            self.archive()
        self.stage_log.append({"stage": name, "folder": d.name, "seconds": rec["seconds"], "cached": False,
                               "every_process": True})
        return rec

    def rebuild_stage(self, folder: str, why: str = "an evaluation needs its agent files") -> Dict[str, Any]:
        """Run a finished stage again from its seeds: what a run folder restored from the archive does when an
        evaluation still needs an agent file that the archive does not keep (fine-tuned agents, ~50 MB each). The
        old folder is kept aside as ``<folder>.stale-<time>``."""
        name, config, fn = self._stages[folder]
        self._rebuilt.add(folder)
        d = self.out / folder
        if d.is_dir():
            d.rename(d.with_name(f"{folder}.stale-{int(time.time())}"))
        self.log(f"[study] {name}: {why}, which the run folder lacks (the archive does not keep them): running "
                 f"it again from its seeds into {d}")
        return self.run_stage(name, config, fn)

    def ensure_demos(self, demos: Mapping[str, Any]) -> None:
        """The demonstrations' frames are not archived (only their record): in a run folder restored from the
        archive a training stage collects them again first, from the same seeds."""
        from agents.cilrs.data import round_dir

        if not (round_dir(self.out / demos["result"]["data"], 0) / "COMPLETE.json").is_file():
            self.rebuild_stage(demos["folder"], why="a training stage needs its frames")

    @property
    def expert(self):
        if self._expert is None:
            from agents.cilrs.dagger import make_expert

            self._expert = make_expert("coach")
        return self._expert

    def expert_id(self) -> Dict[str, Any]:
        from agents.coach.coach import DEFAULT_COACH_PATH

        if getattr(self.expert, "name", "") == "coach" and DEFAULT_COACH_PATH.is_file():
            return {"name": "coach", "sha256": file_sha256(DEFAULT_COACH_PATH)}
        return {"name": getattr(self.expert, "name", type(self.expert).__name__)}

    # -------------------------------------------------------------------------------------------- archive
    def archive_files(self, stage: Path) -> List[Path]:
        """The small files of a stage folder that the archive keeps: its records, logs, episode rows and
        frozen-mode head files (not demos, features, full agent files or training states); a training stage's only
        once it is done, an evaluation's as its rows come."""
        if not (stage / "DONE.json").is_file() and not stage.name.startswith(("eval-", "final-")):
            return []  # a training stage's logs are of no use without its frames and states: kept once it is done
        out = [f for f in stage.iterdir() if f.is_file() and f.suffix in ARCHIVE_SUFFIXES and not is_temporary(f)]
        return sorted(out + list(stage.glob("agents/round_*/head.pt")))

    def archive(self) -> int:
        """Copy every stage folder's small files to ``archive_dir`` (results/study_archive/<preset>: what ``restore``
        fills an empty run folder from, in a fresh clone). Returns the number of files written."""
        n = 0
        for stage in sorted(p for p in self.out.glob("*-*") if p.is_dir() and ".stale-" not in p.name):
            for f in self.archive_files(stage):
                dst = self.archive_dir / f.relative_to(self.out)
                a, b = f.stat(), dst.stat() if dst.is_file() else None
                if b is not None and (b.st_size, b.st_mtime_ns) == (a.st_size, a.st_mtime_ns):
                    continue  # copied already (copy2 keeps the time): no re-reading of heads every 12 episodes
                with atomic_path(dst) as tmp:
                    shutil.copy2(f, tmp)
                n += 1
        return n

    def restore(self) -> int:
        """Copy archived files that this run folder lacks (or holds fewer episode rows of) into it, so that
        finished stages are skipped and a half-done evaluation goes on. Returns the number copied."""
        n = 0
        if not self.archive_dir.is_dir():
            return 0
        for f in sorted(self.archive_dir.rglob("*")):
            if not f.is_file() or is_temporary(f):
                continue
            dst = self.out / f.relative_to(self.archive_dir)
            fewer = (dst.is_file() and f.name.endswith(".episodes.jsonl")
                     and dst.read_text().count("\n") < f.read_text().count("\n"))
            if dst.is_file() and not fewer:
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(dst) as tmp:
                shutil.copyfile(f, tmp)
            n += 1
        if n:
            self.log(f"[study] restored {n} files from {self.archive_dir}")
        return n

    def run(self) -> Dict[str, Any]:
        """Every stage in order, then the report; returns the report's payload."""
        p = self.preset
        if p.archive:
            self.restore()
        methods = self.methods()
        n_stages = 3 + 2 * (len(methods) + len(p.bc_baseline)) * len(p.modes)
        bar = progress_bar(total=n_stages, unit="stage", desc=f"study {p.name}", smoothing=0.0)

        def step(name: str) -> None:
            bar.set_postfix_str(name)
            bar.update(1)

        enc = self.stage_encoders(methods)
        step("encoders")
        demos = self.stage_demos()
        step("demos")
        # Every method's DAgger and per-round curves come first, so the curves of all methods are there (and can
        # be looked at) before the long final evaluations start.
        curves: Dict[str, Any] = {}
        for m in methods:
            for mode in p.modes:
                dag = self.stage_dagger(m, mode, enc, demos)
                step(f"dagger {m} {mode}")
                curves[f"{m}/{mode}"] = (dag, self.stage_curves(m, mode, dag))
        for m in p.bc_baseline:  # the "imitation BC (log-likelihood)" rows: round 0 only, BC's own loss
            for mode in p.modes:
                bc = self.stage_bc_baseline(m, mode, enc, demos)
                step(f"bc {m} {mode}")
                curves[f"{m}/{mode}{BC_SUFFIX}"] = (bc, self.stage_curves(m, mode + BC_SUFFIX, bc))
        write_curves_report(preset=p, curves={k: (d["result"], c["result"]) for k, (d, c) in curves.items()},
                            out_dir=self.report_dir, command=self.command)
        runs: Dict[str, Dict[str, Any]] = {}
        for key, (dag, cur) in curves.items():
            m, mode = key.split("/")
            ev = self.stage_finals(m, mode, dag, cur)
            mode = mode.replace(BC_SUFFIX, BC_LABEL)
            step(f"eval {m} {mode}")
            runs[key] = {"method": m, "mode": mode, "dagger": dag["result"], "eval": ev["result"],
                         "dagger_folder": dag["folder"], "eval_folder": ev["folder"]}
        ceil = self.stage_ceilings()
        step("ceilings")
        report = write_report(preset=p, runs=runs, ceilings=ceil["result"], demos=demos["result"],
                              stages=self.stage_log, out_dir=self.report_dir, command=self.command)
        bar.close()
        return report

    # ------------------------------------------------------------------------------------- a. encoders
    def methods(self) -> List[str]:
        """The preset's methods, plus its extra ones whose weights file exists (given by ``--weights`` or shipped)."""
        from agents.encoders import default_weights_path

        out = list(self.preset.methods)
        for m in self.preset.extra_methods:
            present = m in self.weights or default_weights_path(m, self.preset.arch).is_file()
            if present and m not in out:
                out.append(m)
        return out

    def encoder_entry(self, method: str) -> Dict[str, Any]:
        from agents.encoders import default_weights_path

        if method == "random":
            return {"source": "random init", "weights": None, "seed": self.preset.seed}
        if method in self.weights:
            path, source = Path(self.weights[method]), "given"
        else:
            path = default_weights_path(method, self.preset.arch)
            source = "torchvision file" if method == "imagenet" else "shipped"
        if not path.is_file():
            raise FileNotFoundError(f"no {method} encoder for {self.preset.arch}: {path} is absent ({source}); pass "
                                    f"--weights {method}=PATH or drop {method!r} from the preset's methods")
        return {"source": source, "weights": str(path.resolve()), "sha256": file_sha256(path)}

    def stage_encoders(self, methods: Sequence[str]) -> Dict[str, Any]:
        entries = {m: self.encoder_entry(m) for m in methods}
        config = {"arch": self.preset.arch, "encoders": {m: portable(e) for m, e in entries.items()}}

        def fn(d: Path):
            from agents.encoders import make_encoder

            out = {}
            for m, e in entries.items():  # load each once: a bad file fails here, not hours later
                enc = (make_encoder("random", self.preset.arch, seed=e["seed"]) if m == "random"
                       else make_encoder(m, self.preset.arch, e["weights"]))
                out[m] = {**e, "out_dim": int(enc.out_dim)}
            return out

        result = self.run_stage("encoders", config, fn)["result"]
        # the stage record names weights by sha256 (portable); the caller gets the local paths to load them from
        return {m: {**result[m], "weights": entries[m]["weights"]} for m in entries}

    # ------------------------------------------------------------------------------------- b. demos
    def train_routes(self) -> List[str]:
        import carlalite_env

        return list(self.preset.train_routes) if self.preset.train_routes else carlalite_env.list_routes("train")

    def noise(self):
        from agents.cilrs.recovery import RecoveryNoise

        p = self.preset
        return RecoveryNoise(start_prob=p.noise_start_prob, burst_steps=p.noise_burst_steps,
                             steer_peak=p.noise_steer_peak, seed=p.seed)

    def dagger_options(self, *, rounds: int):
        from agents.cilrs.dagger import DaggerOptions
        from agents.cilrs.model import image_size_for

        p = self.preset
        return DaggerOptions(rounds=rounds, demo_frames=p.demo_frames, dagger_steps=p.dagger_steps,
                             max_episode_steps=p.collect_max_episode_steps, traffic=p.traffic,
                             store_size=image_size_for(p.image_size), seed=p.seed)

    def make_env_fn(self, options, obs_keys, *, noise=None):
        from agents.cilrs.dagger import default_env_fn
        from agents.cilrs.recovery import RecoveryNoiseWrapper

        base = self.env_fn or default_env_fn(options, obs_keys)
        if noise is None:
            return base
        return lambda: RecoveryNoiseWrapper(base(), noise=noise)

    def stage_demos(self) -> Dict[str, Any]:
        from agents.cilrs.conditions import check_training_conditions

        routes = self.train_routes()
        check_training_conditions(stage="demonstrations", routes=routes)  # before anything is driven
        p = self.preset
        noise = self.noise()
        config = {"expert": self.expert_id(), "routes": routes, "options": asdict(self.dagger_options(rounds=0)),
                  "noise": asdict(noise)}

        def fn(d: Path):
            from agents.cilrs.dagger import DaggerTrainer
            from agents.cilrs.data import read_shard_meta, round_summary
            from agents.cilrs.model import OBS_KEYS, CILRSConfig
            from agents.cilrs.train import TrainOptions

            opts = self.dagger_options(rounds=0)
            obs_keys = tuple(dict.fromkeys((*OBS_KEYS, *getattr(self.expert, "obs_keys", ()))))
            trainer = DaggerTrainer(out_dir=d, model_config=CILRSConfig(method="random", arch=p.arch, seed=p.seed),
                                    train_options=TrainOptions(), options=opts, expert=self.expert,
                                    env_fn=self.make_env_fn(opts, obs_keys, noise=noise), routes=routes,
                                    check_conditions=True, log=self.log)
            trainer._check_options()
            try:
                summary = round_summary(trainer.data_dir, 0) or trainer.collect_round(0, beta=1.0)
            finally:
                if trainer._env is not None:
                    trainer._env.close()
            metas = [read_shard_meta(s) for s in trainer.round_shards(0)]
            steps = sum(m["visited_steps"] for m in metas)
            return {"data": str((d / "data").relative_to(self.out)), "frames": summary["frames_kept"],
                    "episodes": summary["episodes"], "noisy_steps": sum(m.get("noisy_steps", 0) for m in metas),
                    "visited_steps": steps, "seconds": summary["seconds"],
                    "steps_per_s": round(float(np.mean([m["steps_per_s"] for m in metas])), 2) if metas else None}

        return self.run_stage("demos", config, fn)

    # ------------------------------------------------------------------------------------- c. DAgger
    def model_config(self, method: str, mode: str, enc: Mapping[str, Any]):
        from agents.cilrs.model import CILRSConfig, image_size_for

        p = self.preset
        e = enc[method]
        return CILRSConfig(method=method, arch=p.arch, weights=e.get("weights"), image_size=image_size_for(p.image_size),
                           freeze="all" if mode == "frozen" else p.finetune_freeze,
                           seed=p.seed if method == "random" else None)

    def train_options(self, mode: str):
        from agents.cilrs.train import TrainOptions

        p = self.preset
        # bf16 mixed precision: the full preset's CUDA path, and CPU fine-tuning with train_precision="bf16"
        dev = {"device": p.device, "amp": p.device == "cuda" or (mode == "finetune" and p.train_precision == "bf16")}
        if mode == "frozen":
            return TrainOptions(epochs=p.head_epochs, batch_size=p.head_batch_size, lr=p.head_lr,
                                lr_step_epoch=p.head_lr_step_epoch, seed=p.seed, **dev)
        return TrainOptions(epochs=p.epochs, batch_size=p.batch_size, lr=p.lr, lr_step_epoch=p.lr_step_epoch,
                            seed=p.seed, **dev)

    def stage_dagger(self, method: str, mode: str, enc: Mapping[str, Any], demos: Mapping[str, Any]) -> Dict[str, Any]:
        if mode not in MODES:
            raise ValueError(f"mode={mode!r}; valid: {list(MODES)}")
        p = self.preset
        routes = self.train_routes()
        from agents.cilrs.conditions import check_training_conditions

        check_training_conditions(stage="DAgger collection", routes=routes)
        model = self.model_config(method, mode, enc)
        config = {"demos": demos["hash"], "encoder": portable(enc[method]), "mode": mode, "model": portable(asdict(model)),
                  "train": asdict(self.train_options(mode)), "options": asdict(self.dagger_options(rounds=p.rounds)),
                  "frame_cap": p.frame_cap, "routes": routes, "expert": self.expert_id(), "device": p.device}

        def fn(d: Path):
            from agents.cilrs.dagger import DaggerTrainer
            from agents.cilrs.frozen import FrozenDaggerTrainer
            from agents.cilrs.model import OBS_KEYS

            self.ensure_demos(demos)
            opts = self.dagger_options(rounds=p.rounds)
            obs_keys = tuple(dict.fromkeys((*OBS_KEYS, *getattr(self.expert, "obs_keys", ()))))
            cls = FrozenDaggerTrainer if mode == "frozen" else DaggerTrainer
            trainer = cls(out_dir=d, model_config=model, train_options=self.train_options(mode), options=opts,
                          expert=self.expert, env_fn=self.make_env_fn(opts, obs_keys), routes=routes,
                          demos=self.out / demos["result"]["data"], frame_cap=p.frame_cap, check_conditions=True,
                          log=self.log)
            agents = trainer.run()
            if mode == "frozen":  # the agents evaluated (and archived) are head files: f_E is the shipped one
                from agents.cilrs.model import load_cilrs, save_cilrs_head

                agents = [save_cilrs_head(load_cilrs(a), Path(a).with_name("head.pt")) for a in agents]
            import csv

            with open(d / "dagger_log.csv", newline="") as f:
                rows = list(csv.DictReader(f))
            return {"agents": [str(Path(a).relative_to(self.out)) for a in agents], "log": rows}

        return self.run_stage(f"dagger-{method}-{mode}", config, fn)

    def stage_bc_baseline(self, method: str, mode: str, enc: Mapping[str, Any], demos: Mapping[str, Any]) -> Dict[str, Any]:
        """imitation's BC with its own loss (Gaussian log-likelihood; agents/cilrs/imitation_data.py) on the round-0
        demonstrations: the same CILRS network and encoder as ``method``'s ``mode`` row, another loss, no DAgger.
        Returns a record shaped like ``stage_dagger``'s (one agent)."""
        if method not in self.methods():
            raise ValueError(f"bc_baseline method {method!r} is not among this study's methods {self.methods()}")
        p = self.preset
        model = self.model_config(method, mode, enc)
        config = {"demos": demos["hash"], "encoder": portable(enc[method]), "mode": mode, "model": portable(asdict(model)),
                  "loss": "imitation BC log-likelihood", "epochs": p.bc_epochs, "batch_size": p.bc_batch_size,
                  "lr": p.bc_lr, "seed": p.seed, "amp": self.train_options(mode).amp, "expert": self.expert_id()}

        def fn(d: Path):
            import torch

            from agents.cilrs.conditions import check_training_shards
            from agents.cilrs.data import list_shards, round_dir
            from agents.cilrs.imitation_data import train_bc_baseline
            from agents.cilrs.model import CILRS, save_cilrs, save_cilrs_head

            self.ensure_demos(demos)
            shards = list_shards(round_dir(self.out / demos["result"]["data"], 0))
            check_training_shards(shards, stage="imitation BC baseline")
            torch.manual_seed(p.seed)  # the head's init
            net = CILRS(model)
            res = train_bc_baseline(shards=shards, model=net, out_dir=d, epochs=p.bc_epochs,
                                    batch_size=p.bc_batch_size, lr=p.bc_lr, seed=p.seed,
                                    amp=self.train_options(mode).amp, log=self.log)
            meta = {"loss": "imitation BC log-likelihood", "epochs": res["epochs"]}
            agent = (save_cilrs_head(net, d / "agents/round_00/head.pt", meta=meta) if mode == "frozen"
                     else save_cilrs(net, d / "agents/round_00/agent.pt", meta=meta))
            write_text(d / "bc_log.json", json.dumps(res, indent=1) + "\n")
            row = {"round": "0", "visited_steps": demos["result"]["visited_steps"], "frames_kept": res["frames"],
                   "frames_used": res["frames"], "train_frames": res["frames"]}
            return {"agents": [str(Path(agent).relative_to(self.out))], "log": [row], "bc": res["epochs"]}

        return self.run_stage(f"bc-{method}-{mode}", config, fn)

    # ------------------------------------------------------------------------------------- d. evaluation
    def route_ids(self, split: str, n: Optional[int]) -> List[str]:
        """The preset's explicit ``eval_routes`` of ``split``, else ``n`` town-stratified routes (all when None)."""
        import carlalite_env

        from benchmarks.leaderboard import stratified_routes

        if self.preset.eval_routes:
            valid = set(carlalite_env.list_routes(split))
            return [r for r in self.preset.eval_routes if r in valid]
        return stratified_routes(split, n)

    def _stage_of(self, agent: str) -> Optional[str]:
        """The stage folder a ``cilrs:PATH`` agent file lives in when it is this study's (None otherwise)."""
        kind, _, path = agent.partition(":")
        return Path(path).relative_to(self.out).parts[0] if kind == "cilrs" and Path(path).is_relative_to(self.out) else None

    def _prepare_agent(self, agent: str) -> Tuple[Any, Dict[str, Any]]:
        """The policy to evaluate ``agent`` with (an agent spec, or a CILRSPolicy factory at ``eval_precision``)
        and its episode-log header; a study agent file that is missing is trained again first (rebuild_stage)."""
        p = self.preset
        kind, _, path = agent.partition(":")
        stage = self._stage_of(agent)
        if stage and not Path(path).is_file():
            self.rebuild_stage(stage)
        from benchmarks.leaderboard import agent_fingerprint

        header = {"agent": agent, "agent_sha256": agent_fingerprint(agent), "traffic": p.traffic,
                  "max_episode_steps": p.eval_max_episode_steps}
        policy: Any = agent
        if kind == "cilrs" and (p.eval_precision != "fp32" or p.device != "cpu"):
            import functools

            from benchmarks.evaluation import CILRSPolicy

            header["precision"] = p.eval_precision
            if p.device != "cpu":  # (CPU logs keep the header they were started with)
                header["device"] = p.device
            policy = functools.partial(CILRSPolicy, path=path, precision=p.eval_precision, device=p.device)
        return policy, header

    def _episode_log(self, log_path: Path, header: Mapping[str, Any], *, name: str, agent: str):
        """The evaluation's episode log (rows appended, resumed); rows scored by an agent file that this process
        trained again are set aside (``*.stale-*.jsonl.old``), never mixed with the new file's."""
        from benchmarks.leaderboard import EpisodeLog

        if self._stage_of(agent) in self._rebuilt and log_path.is_file():
            stale = log_path.with_name(f"{name}.stale-{int(time.time())}.jsonl.old")
            log_path.rename(stale)
            self.log(f"[study] {name}: its rows came from the agent before it was trained again; kept as "
                     f"{stale.name}, starting over")
        return EpisodeLog(log_path, dict(header))

    def leaderboard(self, *, agent: str, routes: Optional[int], name: str, out: Path,
                    splits: Sequence[str] = EVAL_SPLITS, seeds: Optional[Sequence[int]] = None) -> Dict[str, Any]:
        """benchmarks.leaderboard's run on explicit routes: its episode log (rows appended, resumed), engine
        (batched lockstep), summary and files, in ``out``. Returns {"summary", "routes_note", "file"}."""
        from benchmarks.evaluation import EpisodeJob, run_episodes
        from benchmarks.leaderboard import benchmark_weather, markdown, subset_note, summarise
        from benchmarks.results_io import write_results

        p = self.preset
        ids = {s: self.route_ids(s, routes) for s in splits}
        jobs = [EpisodeJob(split=s, route=r, seed=seed, weather=benchmark_weather(s, r, seed), traffic=p.traffic,
                           max_episode_steps=p.eval_max_episode_steps)
                for s in splits for seed in (seeds or p.eval_seeds) for r in ids[s]]
        policy, header = self._prepare_agent(agent)
        log = self._episode_log(out / f"{name}.episodes.jsonl", header, name=name, agent=agent)
        pending = [j for j in jobs if j.key not in log.rows]
        bar = progress_bar(total=len(jobs), initial=len(jobs) - len(pending), unit="episode", desc=name, leave=False,
                           smoothing=0.0)
        t0 = time.time()
        for i, row in enumerate(run_episodes(policy, pending, workers=p.workers,
                                             episodes_per_worker=p.episodes_per_worker), start=1):
            log.append(row)
            if p.archive and i % ARCHIVE_EVERY == 0:
                self.archive()
            bar.update(1)
        bar.close()
        keys = {j.key for j in jobs}
        rows = sorted((r for k, r in log.rows.items() if k in keys), key=lambda r: (r["split"], r["route"], r["seed"]))
        summ = {s: summarise(rows, s) for s in splits}
        notes = {s: subset_note(s, ids[s]) for s in splits}
        md = (markdown(agent, p.traffic, summ) + "\n\nRoutes:\n" + "\n".join(f"- {s}: {n}" for s, n in notes.items())
              + (f"\n- episodes capped at {p.eval_max_episode_steps} env steps" if p.eval_max_episode_steps else "")
              + f"\n\nWall time: {time.time() - t0:.0f} s for {len(pending)} episodes ({p.workers} workers).")
        payload = {"agent": agent, "agent_sha256": header["agent_sha256"], "precision": p.eval_precision, "traffic": p.traffic,
                   "max_episode_steps": p.eval_max_episode_steps, "routes": ids, "routes_note": notes, "summary": summ}
        write_results(name, {"study_command": self.command, **payload}, md, rows, out_dir=out)
        return {"summary": summ, "routes_note": notes, "file": f"{name}.json"}

    def _eval_base(self, dag: Mapping[str, Any]) -> Dict[str, Any]:
        p = self.preset
        base = {"dagger": dag["hash"], "seeds": p.eval_seeds, "traffic": p.traffic, "eval_routes": p.eval_routes,
                "max_episode_steps": p.eval_max_episode_steps, "precision": p.eval_precision}
        return base if p.device == "cpu" else {**base, "device": p.device}  # CPU stages keep their hashes

    def stage_curves(self, method: str, mode: str, dag: Mapping[str, Any]) -> Dict[str, Any]:
        """Every round's agent on ``curve_routes`` routes x ``curve_seeds`` (one stage): Figs 1-2 and the choice
        of the best round."""
        p = self.preset
        agents = dag["result"]["agents"]
        curve_seeds = p.curve_seeds or p.eval_seeds

        def curves(d: Path):
            return {r: self.leaderboard(agent=f"cilrs:{self.out / a}", routes=p.curve_routes, seeds=curve_seeds,
                                        name=f"round_{r:02d}_curve", out=d) for r, a in enumerate(agents)}

        return self.run_stage(f"eval-{method}-{mode}", {**self._eval_base(dag), "routes": p.curve_routes,
                                                        "seeds": curve_seeds}, curves)

    def stage_finals(self, method: str, mode: str, dag: Mapping[str, Any], rec: Mapping[str, Any]) -> Dict[str, Any]:
        """The last and the best round on the final routes (one stage each, so no stage holds more than one
        agent's full Leaderboard), after ``stage_curves``' record ``rec``. Returns {"folder", "result"}."""
        p = self.preset
        every = (p.final_routes == p.curve_routes or bool(p.eval_routes)) and not p.curve_seeds
        base = self._eval_base(dag)
        agents = dag["result"]["agents"]
        curve = {int(r): v for r, v in rec["result"].items()}  # JSON keys are strings once read back
        # best round: the eval split's (train towns) curve DS; the test split never selects
        best = max(curve, key=lambda r: (curve[r]["summary"]["eval"]["driving_score"]["mean"], r))
        last = len(agents) - 1
        if every:
            final = {r: curve[r] for r in sorted(curve)}
        else:
            def one(r: int, wait: bool) -> Dict[str, Any] | None:
                return self.run_stage(f"final-{method}-{mode}-r{r:02d}", {**base, "routes": p.final_routes, "round": r},
                                      lambda d: self.leaderboard(agent=f"cilrs:{self.out / agents[r]}",
                                                                 routes=p.final_routes, name=f"round_{r:02d}_final",
                                                                 out=d), wait=wait)
            # a round that another process is evaluating now is left to last, so this one is not idle meanwhile
            final = {r: fr["result"] for r in sorted({best, last}) if (fr := one(r, wait=False)) is not None}
            final.update({r: one(r, wait=True)["result"] for r in sorted({best, last}) if r not in final})
            final = dict(sorted(final.items()))
        return {"folder": rec["folder"], "result": {"curve": curve, "final": final, "best_round": best,
                                                    "last_round": last, "every_round_final": every}}

    def stage_ceilings(self) -> Dict[str, Any]:
        p = self.preset
        if p.ceilings == "none":
            return {"result": {}}
        if p.ceilings == "files":
            out = {}
            for name, file in (("autopilot", "leaderboard_autopilot.json"), ("coach", "coach_d4b_seed012.json")):
                path = RESULTS / file
                if path.is_file():
                    d = json.loads(path.read_text())
                    out[name] = {"summary": d["summary"], "file": _repo_path(path),
                                 "command": d.get("command"), "note": "committed file (splits train/test)"}
            return {"result": out}
        config = {"seeds": p.eval_seeds, "traffic": p.traffic, "routes": p.final_routes, "eval_routes": p.eval_routes,
                  "max_episode_steps": p.eval_max_episode_steps, "expert": self.expert_id()}

        def fn(d: Path):
            return {a: {**self.leaderboard(agent=a, routes=p.final_routes, name=a, out=d), "note": "rerun at this scale"}
                    for a in ("autopilot", "coach")}

        return self.run_stage("ceilings", config, fn)


# ------------------------------------------------------------------------------------------------ report

def _ms(d: Optional[Mapping[str, Any]], key: str, p: int = 1) -> str:
    if not d or key not in d:
        return "-"
    return f"{d[key]['mean']:.{p}f} +- {d[key]['std']:.{p}f}"


def _mean(d, key) -> float:
    return float(d[key]["mean"]) if d and key in d else float("nan")


def _ceiling_split(summary: Mapping[str, Any], split: str) -> Optional[Mapping[str, Any]]:
    """A ceiling's row for a split: its own, or (committed files have train/test) train for eval, noted."""
    if split in summary:
        return summary[split]
    if split == "eval" and "train" in summary:
        return summary["train"]
    return None


def best_over_rounds(res: Mapping[str, Any], split: str, key: str) -> Mapping[str, Any]:
    """The paper's "highest of all DAgger iterations" when every round ran on the final routes; otherwise the
    final-route score of the round chosen on the eval split's curve (results of stage_eval)."""
    if res["every_round_final"]:
        r = max(res["final"], key=lambda k: (_mean(res["final"][k]["summary"][split], key), k))
        return {"round": r, **res["final"][r]["summary"][split][key]}
    r = res["best_round"]
    return {"round": r, **res["final"][r]["summary"][split][key]}


def last_round_summary(res: Mapping[str, Any]) -> Mapping[str, Any]:
    """{split: summary} of the last DAgger round on the final routes (results of stage_finals)."""
    return res["final"][res["last_round"]]["summary"]


def _gap(a: Mapping[str, float], b: Mapping[str, float]) -> Tuple[float, float]:
    """(a - b, the two rows' summed std): a gap no larger than that spread is read as no difference."""
    return a["mean"] - b["mean"], a["std"] + b["std"]


def write_report(*, preset: StudyPreset, runs: Mapping[str, Any], ceilings: Mapping[str, Any], demos: Mapping[str, Any],
                 stages: Sequence[Mapping[str, Any]], out_dir: Path, command: str) -> Dict[str, Any]:
    """Tables 3-4, DS and infractions, Figs 1-2 and the verdict under ``out_dir`` (each file names ``command``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = f"study_{preset.name}"
    head = f"<!-- made by: {command} -->\n\nCommand: `{command}`\n\n"
    L: List[str] = [f"# The study ({preset.name}): pre-training methods x agent modes, CILRS by DAgger with the coach", ""]
    any_run = next(iter(runs.values()), None)
    notes = any_run["eval"]["final"][any_run["eval"]["last_round"]]["routes_note"] if any_run else {}
    curve_notes = any_run["eval"]["curve"][0]["routes_note"] if any_run else {}
    L += [f"Preset `{preset.name}`: {preset.arch} at {preset.image_size} px, {len(runs)} runs, rounds 0..{preset.rounds}, "
          f"{demos.get('frames')} shared demonstration frames ({demos.get('episodes')} episodes, "
          f"{demos.get('noisy_steps')} of {demos.get('visited_steps')} steps with recovery noise), round cap "
          f"{preset.frame_cap} frames, eval seeds {list(preset.eval_seeds)}, {preset.traffic} traffic"
          + (f", episodes capped at {preset.eval_max_episode_steps} steps" if preset.eval_max_episode_steps else "") + ".",
          "", "Final/best rounds: " + "; ".join(f"{s}: {n}" for s, n in notes.items()) + ". Per-round curves: "
          + "; ".join(f"{s}: {n}" for s, n in curve_notes.items()) + ".", "",
          "\"Route completion\" (the paper's name) = success rate: routes fully completed; \"distance completion\" "
          "= RC, the mean % of route distance. Mean +- std over eval seeds. \"best\" = "
          + ("the highest over DAgger rounds (the paper's protocol: every round ran on the final routes)"
             if any_run and any_run["eval"]["every_round_final"] else
             "the round with the best eval-split DS on the per-round curve, scored on the final routes "
             "(rounds are not chosen on the test split)") + "; \"last\" = round " + str(preset.rounds) + ".", ""]

    paper_cols = lambda m, metric: PAPER_TABLES[metric].get(PAPER_ROW_OF.get(m, ""), None)  # noqa: E731
    payload_rows = []
    for title, metric in (("Table 3: route completion (success %)", "success_rate"),
                          ("Table 4: distance completion (RC %)", "route_completion")):
        pk = "success" if metric == "success_rate" else "route_completion"
        L += [f"## {title}", "", "| method | mode | best: train town & weather | best: new town & weather | best round | "
              "last: train town & weather | last: new town & weather | paper: train | paper: new |",
              "|---|---|---|---|---|---|---|---|---|"]
        for key, run in runs.items():
            res = run["eval"]
            b = {s: best_over_rounds(res, s, metric) for s in EVAL_SPLITS}
            last = last_round_summary(res)
            pc = paper_cols(run["method"], pk) if run["mode"] in MODES else None  # the paper has no BC row
            paper = (f"{pc[0][0]} +- {pc[0][1]} ({PAPER_ROW_OF[run['method']]})", f"{pc[1][0]} +- {pc[1][1]}") if pc else ("-", "-")
            L.append(f"| {run['method']} | {run['mode']} | {b['eval']['mean']:.1f} +- {b['eval']['std']:.1f} | "
                     f"{b['test']['mean']:.1f} +- {b['test']['std']:.1f} | {b['eval']['round']}/{b['test']['round']} | "
                     f"{_ms(last['eval'], metric)} | {_ms(last['test'], metric)} | {paper[0]} | {paper[1]} |")
            payload_rows.append({"table": pk, "method": run["method"], "mode": run["mode"],
                                 "best": {s: b[s] for s in EVAL_SPLITS},
                                 "last": {s: last[s][metric] for s in EVAL_SPLITS}})
        for cname, c in ceilings.items():
            ev, te = _ceiling_split(c["summary"], "eval"), _ceiling_split(c["summary"], "test")
            L.append(f"| {cname} (ceiling) | - | {_ms(ev, metric)} | {_ms(te, metric)} | - | {_ms(ev, metric)} | "
                     f"{_ms(te, metric)} | - | - |")
        L.append("")
    if any(c.get("note", "").startswith("committed") for c in ceilings.values()):
        L += ["Ceiling rows from committed files: " + "; ".join(f"{k}: `{c['file']}` (`{c.get('command')}`)"
                                                               for k, c in ceilings.items())
              + ". Those ran the train split (train weathers) where the study's rows run eval (eval weathers), "
                "on all routes.", ""]

    L += ["## Driving score and infractions per km (last round)", "",
          "| method | mode | split | DS | penalty | coll. ped/km | coll. veh/km | coll. layout/km | red light/km | "
          "stop/km | route dev/km | blocked eps |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    rows_ds = [(f"{r['method']}", r["mode"], last_round_summary(r["eval"])) for r in runs.values()]
    rows_ds += [(f"{k} (ceiling)", "-", {s: _ceiling_split(c["summary"], s) for s in EVAL_SPLITS}) for k, c in ceilings.items()]
    for m, mode, summ in rows_ds:
        for s in EVAL_SPLITS:
            d = summ.get(s)
            if not d:
                continue
            L.append(f"| {m} | {mode} | {SPLIT_TITLE[s]} | {_ms(d, 'driving_score')} | {_ms(d, 'infraction_penalty', 3)} | "
                     f"{_ms(d, 'collisions_pedestrian_per_km', 3)} | {_ms(d, 'collisions_vehicle_per_km', 3)} | "
                     f"{_ms(d, 'collisions_layout_per_km', 3)} | {_ms(d, 'red_light_per_km', 3)} | "
                     f"{_ms(d, 'stop_infraction_per_km', 3)} | {_ms(d, 'route_dev_per_km', 3)} | "
                     f"{_ms(d, 'blocked_episodes')} |")
    L.append("")

    L += ["## DAgger data per round", "", "| method | mode | round | visited steps | frames kept | frames used | train frames |",
          "|---|---|---|---|---|---|---|"]
    for run in runs.values():
        for row in run["dagger"]["log"]:
            L.append(f"| {run['method']} | {run['mode']} | {row['round']} | {row['visited_steps']} | {row['frames_kept']} | "
                     f"{row.get('frames_used', '-')} | {row['train_frames']} |")
    L.append("")

    figs = write_figures(preset=preset, runs=runs, out_dir=out_dir, command=command)
    L += ["## Figures 1-2 (per DAgger round)", "", "Lines: the per-round curves on the curve routes; hollow diamonds: "
          "the best and last rounds on all routes x seeds (the tables' numbers).", ""] + [f"![{f}]({f})" for f in figs] + [""]
    verdict = make_verdict(runs=runs, preset=preset)
    L += ["## Verdict (generated from the numbers above)", ""] + [f"- {v}" for v in verdict] + [""]
    # "every process": the stage's seconds sum every process that worked on it (_clock); a record without
    # "seconds_last_process" holds its last process's seconds only, so where one is "no" the total is a lower bound
    L += ["## Stages", "", "| stage | folder | seconds | every process | cached now |", "|---|---|---|---|---|"]
    L += [f"| {s['stage']} | {s['folder']} | {s['seconds']} | {'yes' if s.get('every_process') else 'no'} "
          f"| {s['cached']} |" for s in stages]
    total = sum(float(s["seconds"]) for s in stages)
    partial = sum(not s.get("every_process") for s in stages)
    note = f"; {partial} stages count their last process only" if partial else ""
    L += [f"| total | | {total:.0f} ({total / 3600:.2f} h{note}) | | |", ""]
    md = head + "\n".join(L)
    write_text(out_dir / f"{name}.md", md)
    payload = {"command": command, "preset": asdict(preset), "rows": payload_rows, "runs": runs, "ceilings": ceilings,
               "demos": demos, "verdict": verdict, "stages": list(stages), "figures": figs}
    write_text(out_dir / f"{name}.json", json.dumps(payload, indent=1, sort_keys=True, default=float) + "\n")
    return payload


def write_curves_report(*, preset: StudyPreset, curves: Mapping[str, Any], out_dir: Path, command: str) -> Path:
    """The interim report, once every method's per-round curves are in (before the long final evaluations):
    ``study_<preset>_curves.md`` with each round's success, RC and DS per split, and Figs 1-2."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = {}
    for key, (dag, cur) in curves.items():
        m, mode = key.split("/")
        runs[key] = {"method": m, "mode": mode.replace(BC_SUFFIX, BC_LABEL), "dagger": dag,
                     "eval": {"curve": {int(r): v for r, v in cur.items()}}}
    L = [f"<!-- made by: {command} -->", "", f"Command: `{command}`", "",
         f"# The study ({preset.name}), interim: every round on the curve routes", ""]
    first = next(iter(runs.values()))["eval"]["curve"]
    notes = first[min(first)]["routes_note"]
    L += ["Routes: " + "; ".join(f"{s}: {n}" for s, n in notes.items())
          + f". Seeds {list(preset.curve_seeds or preset.eval_seeds)}. The final tables (all routes x "
          f"{len(preset.eval_seeds)} seeds, best and last rounds) come in study_{preset.name}.md when the final "
          "evaluations are done.", "",
          "| method | mode | round | train frames | split | success % | RC % | DS | routes x seeds |",
          "|---|---|---|---|---|---|---|---|---|"]
    for run in runs.values():
        frames = {int(r["round"]): r["train_frames"] for r in run["dagger"]["log"]}
        for r, res in sorted(run["eval"]["curve"].items()):
            for split in EVAL_SPLITS:
                d = res["summary"][split]
                one = len(d["seeds"]) == 1  # no spread to show over one seed
                cell = (lambda k: f"{d[k]['mean']:.1f}") if one else (lambda k: _ms(d, k))  # noqa: E731
                L.append(f"| {run['method']} | {run['mode']} | {r} | {frames.get(r, '-')} | {SPLIT_TITLE[split]} | "
                         f"{cell('success_rate')} | {cell('route_completion')} | {cell('driving_score')} | "
                         f"{d['routes']['mean']:.0f} x {len(d['seeds'])} |")
    figs = write_figures(preset=preset, runs=runs, out_dir=out_dir, command=command)
    L += ["", "## Figures 1-2 (per DAgger round, curve routes)", ""] + [f"![{f}]({f})" for f in figs] + [""]
    path = out_dir / f"study_{preset.name}_curves.md"
    write_text(path, "\n".join(L))
    return path


def _all_route_finals(run: Mapping[str, Any]) -> Mapping[int, Any]:
    """The rounds scored on all routes apart from the curve ({} in the interim report and where every round ran
    on the final routes, since the curve is then those scores)."""
    return {} if run["eval"].get("every_round_final", True) else run["eval"].get("final", {})


def write_figures(*, preset: StudyPreset, runs: Mapping[str, Any], out_dir: Path, command: str) -> List[str]:
    """Fig 1 (success %) and Fig 2 (RC %) per DAgger round: train vs new conditions, one line per method/mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, colours = [], {}
    for fig_no, metric, label in ((1, "success_rate", "route completion (success %)"),
                                  (2, "route_completion", "distance completion (RC %)")):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        top = 5.0  # percent: an all-zero figure still reads as "0 of 100", not as noise around 0
        for ax, split in zip(axes, EVAL_SPLITS):
            for key, run in runs.items():
                curve = run["eval"]["curve"]
                rs = sorted(curve)
                m = [curve[r]["summary"][split][metric]["mean"] for r in rs]
                s = [curve[r]["summary"][split][metric]["std"] for r in rs]
                # one colour per method; the mode is the line style (a BC row is one point: round 0)
                ls = "-" if run["mode"].startswith("finetune") else "--"
                colour = colours.setdefault(run["method"], f"C{len(colours)}")
                ax.errorbar(rs, m, yerr=s, ls=ls, color=colour, marker="s" if BC_LABEL in run["mode"] else "o",
                            capsize=3, label=f"{run['method']} ({run['mode']})")
                final = _all_route_finals(run)
                for r, res in sorted(final.items()):  # the best and last rounds on all routes: hollow, beside
                    d = res["summary"][split][metric]
                    ax.errorbar([int(r) + 0.06], [d["mean"]], yerr=[d["std"]], color=colour, marker="D", ms=6,
                                mfc="none", ls="none", capsize=2)
                top = max(top, *(v + e for v, e in zip(m, s)),
                          *(f["summary"][split][metric]["mean"] for f in final.values()))
            ax.set_title(SPLIT_TITLE[split])
            ax.set_xlabel("DAgger round")
            ax.set_xticks(range(preset.rounds + 1))
            ax.grid(alpha=0.3)
        axes[0].set_ylabel(label)
        axes[0].set_ylim(0, top * 1.1)
        if any(_all_route_finals(r) for r in runs.values()):
            axes[0].errorbar([], [], color="grey", marker="D", mfc="none", ls="none", label="hollow: all routes x seeds")
        handles = [h for a in axes for h in zip(*a.get_legend_handles_labels())]
        axes[1].legend(*zip(*dict((lbl, (h, lbl)) for h, lbl in handles).values()), fontsize=7)
        fig.suptitle(f"Fig. {fig_no}: {label} per DAgger round ({preset.name})")
        fig.text(0.01, 0.01, command, fontsize=6, color="grey")  # the command that made it, on the figure itself
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        fname = f"study_{preset.name}_fig{fig_no}_{metric}.png"
        with atomic_path(out_dir / fname) as tmp:
            fig.savefig(tmp, dpi=110, metadata={"Description": command})
        plt.close(fig)
        names.append(fname)
    return names


def make_verdict(*, runs: Mapping[str, Any], preset: StudyPreset) -> List[str]:
    """Sentences computed from the results: the paper's ordering, the seed spread, a success step's worth."""
    out = []
    for mode in preset.modes:
        rs = {r["method"]: r for r in runs.values() if r["mode"] == mode}
        if not rs:
            continue
        for metric, label in (("success_rate", "best success %"), ("route_completion", "best RC %")):
            for split in EVAL_SPLITS:
                score = {m: best_over_rounds(r["eval"], split, metric) for m, r in rs.items()}
                order = sorted(score, key=lambda m: -score[m]["mean"])
                text = f"{order[0]} {score[order[0]]['mean']:.1f} +- {score[order[0]]['std']:.1f}"
                for prev, m in zip(order, order[1:]):
                    sign = ">" if score[prev]["mean"] > score[m]["mean"] else "="
                    text += f" {sign} {m} {score[m]['mean']:.1f} +- {score[m]['std']:.1f}"
                out.append(f"{mode}, {SPLIT_TITLE[split]}, {label}: {text}")
        if "random" in rs and len(rs) > 1:  # the control every pre-trained row is read against
            for split in EVAL_SPLITS:
                ctrl = best_over_rounds(rs["random"]["eval"], split, "route_completion")
                parts = []
                for m, r in rs.items():
                    if m == "random":
                        continue
                    b = best_over_rounds(r["eval"], split, "route_completion")
                    gap, spread = _gap(b, ctrl)
                    parts.append(f"{m} {gap:+.1f}" + (" (within the seed spread)" if abs(gap) <= spread else ""))
                out.append(f"{mode}, {SPLIT_TITLE[split]}: best RC against the random-encoder control ("
                           f"{ctrl['mean']:.1f}; a gap within the two rows' summed std is marked): " + ", ".join(parts))
        if not any(r["eval"]["every_round_final"] for r in rs.values()) and len(rs) > 1:
            # +- is over eval seeds of one trained agent: training noise is not in it. The change between one
            # method's own rounds (same encoder, a little more data) bounds what a between-method gap can mean.
            for split in EVAL_SPLITS:
                best = {m: best_over_rounds(r["eval"], split, "route_completion")["mean"] for m, r in rs.items()}
                own = {m: abs(best[m] - last_round_summary(r["eval"])[split]["route_completion"]["mean"])
                       for m, r in rs.items()}
                widest = max(own, key=own.get)
                out.append(f"{mode}, {SPLIT_TITLE[split]}: the methods' best RC spans {max(best.values()) - min(best.values()):.1f}"
                           f" points; one method's own best and last rounds differ by up to {own[widest]:.1f} ({widest}). "
                           "Each row is one trained agent per round, and +- is over eval seeds only, so a gap smaller "
                           "than the round-to-round change ranks nothing")
        if "dino" in rs and any(b in rs for b in ("supervised", "imagenet")):
            base = "imagenet" if "imagenet" in rs else "supervised"
            d = best_over_rounds(rs["dino"]["eval"], "test", "success_rate")
            b = best_over_rounds(rs[base]["eval"], "test", "success_rate")
            gap, spread = _gap(d, b)
            pd, pb = PAPER_TABLES["success"]["DINO"][1][0], PAPER_TABLES["success"]["ImageNet baseline"][1][0]
            if abs(gap) <= spread:  # a gap inside the seed spread (0 = 0 included) settles nothing either way
                answer = "is not resolved"
                why = (" (neither completes a route)" if d["mean"] == b["mean"] == 0
                       else f", within the seed spread (summed std) of {spread:.1f}")
            else:
                answer = "holds" if gap > 0 else "does not hold"
                why = f", against a seed spread (summed std) of {spread:.1f}"
            out.append(f"{mode}: the paper's headline (DINO above the supervised baseline in new towns & weathers: "
                       f"{pd} vs {pb}) {answer} here: dino - {base} = {gap:+.1f} points{why}")
    by = {(r["method"], r["mode"]): r for r in runs.values()}
    for (m, mode), r in by.items():
        if mode == "finetune" and (m, "frozen") in by:  # what fine-tuning adds to the same encoder
            parts = []
            for split in EVAL_SPLITS:
                a = best_over_rounds(r["eval"], split, "route_completion")
                b = best_over_rounds(by[(m, "frozen")]["eval"], split, "route_completion")
                parts.append(f"{SPLIT_TITLE[split]} {a['mean'] - b['mean']:+.1f}")
            out.append(f"{m}: best RC of finetune - frozen: " + ", ".join(parts))
        if mode.endswith(BC_LABEL) and (m, mode[: -len(BC_LABEL)]) in by:  # the loss, same network and data
            base = mode[: -len(BC_LABEL)]
            parts = []
            for split in EVAL_SPLITS:
                a = best_over_rounds(r["eval"], split, "route_completion")
                b = best_over_rounds(by[(m, base)]["eval"], split, "route_completion")
                parts.append(f"{SPLIT_TITLE[split]} {a['mean']:.1f} vs {b['mean']:.1f}")
            out.append(f"{m}, {base}: RC of imitation BC (log-likelihood, round 0) vs the paper's L1 loss (best over "
                       f"DAgger rounds): " + ", ".join(parts))
    r0 = next(iter(runs.values()), None)
    if r0:
        last = last_round_summary(r0["eval"])
        for split in EVAL_SPLITS:
            n_routes = int(last[split]["routes"]["mean"])
            n_seeds = len(last[split]["seeds"])
            out.append(f"{SPLIT_TITLE[split]}: {n_routes} routes x {n_seeds} seeds, so one route more completed in one "
                       f"seed moves the mean success by {100.0 / n_routes / n_seeds:.2f} points and in every seed by "
                       f"{100.0 / n_routes:.2f}")
        stds = [best_over_rounds(r["eval"], s, "success_rate")["std"] for r in runs.values() for s in EVAL_SPLITS]
        out.append(f"seed spread of the best success %: std {min(stds):.1f} to {max(stds):.1f} points over the rows")
    return out


# ------------------------------------------------------------------------------------------------ CLI

@dataclass(frozen=True)
class StudyOptions:
    """Options of python -m benchmarks.study."""

    preset: str = option("smoke", f"study scale: {' | '.join(PRESETS)} (benchmarks/study_presets.py)")
    out: str = option("", "run folder (empty: runs/study_<preset>, or its home preset's); rerun the same command "
                          "to resume")
    weights: str = option("", "METHOD=PATH[,METHOD=PATH]: encoder checkpoints instead of the shipped "
                              "agents/encoder_weights/<method>_<arch>.pth")
    report_dir: str = option("", "where the report goes (empty: results/study_<preset>)")
    dry_run: bool = option(False, "print each stage's estimated time from the measured rates and exit")
    measure_rates: bool = option(False, "measure the rates --dry-run uses (short probes, minutes) and exit")
    threads: int = option(1, "torch CPU threads (the machine is shared: keep 1)")
    set: tuple[str, ...] = option((), "KEY=VALUE: change one setting of the preset (repeatable; tuples comma-separated), "
                                      "e.g. --set modes=frozen,finetune --set train_precision=bf16; the preset is then "
                                      "named <preset>-custom (its own run folder and report)", repeat=True)

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}; valid: {list(PRESETS)}")


def apply_settings(preset: StudyPreset, settings: Sequence[str]) -> StudyPreset:
    """``preset`` with KEY=VALUE settings applied, each parsed by the type of the preset's current value."""
    if not settings:
        return preset
    kw: Dict[str, Any] = parse_settings(preset, settings)
    kw.setdefault("name", f"{preset.name}-custom")
    kw.setdefault("home", "")  # a custom preset gets its own run folder and archive
    return preset.with_overrides(**kw)


def main(argv: Optional[Sequence[str]] = None):
    from carlalite_env.cli import build_parser

    # carlalite_env/cli.py's parser from the options dataclass; --preset is a plain field here (it picks a
    # StudyPreset, not a set of flag values), so the flags given are applied directly
    args = vars(build_parser(StudyOptions, prog="python -m benchmarks.study", description=__doc__,
                             presets=None).parse_args(argv))
    o = StudyOptions(**{k: v for k, v in args.items() if v is not None})
    preset = apply_settings(PRESETS[o.preset], o.set)
    # a custom preset's sizes are its base preset's; a preset with a home shares that one's
    # on another device than the preset's own (e.g. full on a CPU) the rates are a file of their own
    home = PRESETS[o.preset].home_name
    rates_path = RESULTS / RATES_NAME.format(preset=home if preset.device == PRESETS[home].device
                                             else f"{home}-{preset.device}")
    command = "python -m benchmarks.study " + " ".join(argv if argv is not None else sys.argv[1:])
    if o.measure_rates:
        rates = {"command": command, **measure_rates(preset)}
        write_text(rates_path, json.dumps(rates, indent=1) + "\n")
        print(json.dumps(rates, indent=1))
        return rates
    if o.dry_run:
        return dry_run(preset, rates_path=rates_path)
    import torch

    torch.set_num_threads(o.threads)
    study = Study(preset=preset, out=o.out or f"runs/study_{preset.home_name}", weights=parse_weights(o.weights),
                  report_dir=o.report_dir or None, command=command)
    report = study.run()
    print("\n".join(report["verdict"]))
    return report


if __name__ == "__main__":
    main()
