"""The study's pipeline: ``Study`` runs its stages on the stage engine (benchmarks/study_engine.py), in order:
encoders -> shared demonstrations -> DAgger per method and mode -> per-round curves -> final evaluations ->
ceilings -> report (benchmarks/study_report.py). benchmarks/study.py describes the stages and is the CLI.
"""
from __future__ import annotations

import itertools
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np

from agents.hardware import bf16_units, default_threads, resolve_precision
from benchmarks.results_io import RESULTS
from benchmarks.study_engine import StageEngine, config_hash, portable
from benchmarks.study_presets import EVAL_SPLITS, MODES, StudyPreset
from benchmarks.study_report import BC_LABEL, BC_SUFFIX, write_curves_report, write_report
from carlalite_env.atomic import write_text
from carlalite_env.digest import file_sha256
from carlalite_env.progress import progress_bar

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE_ROOT = RESULTS / "study_archive"  # <preset>/: the stages' small files, committed
ARCHIVE_EVERY = 12  # [episodes] an evaluation copies its rows to the archive this often


# Settings added to CILRSConfig and TrainOptions after the lite run was archived (results/study_archive/lite): at
# these values they change nothing, so a stage key leaves them out and the archived stages resume. A setting added
# later joins this list with its default, or every stage key that holds its dataclass changes.
KEY_NEUTRAL = {"model": {"pool": "avg", "neck_channels": 64, "neck_dim": 512, "standstill_rule": False, "map_stride": 32,
                         "fixed_bn": False, "overspeed_margin": None, "overspeed_brake": 0.5,
                         "max_speed": None, "restart_after_s": None},
               "train": {"balance_commands": 0.0, "speed_dropout": 0.0, "restart_share": 0.0},
               "dagger": {"demo_cover": False, "demo_noise": False, "dagger_noise_peak": None, "random_share": 0.0}}


def key_fields(settings: Any, part: str) -> Dict[str, Any]:
    """A dataclass's fields for a stage key: machine paths out (``portable``), KEY_NEUTRAL[part]'s values out."""
    neutral = KEY_NEUTRAL[part]
    return {k: v for k, v in portable(asdict(settings)).items() if not (k in neutral and v == neutral[k])}


def _repo_path(path: Path) -> str:
    """``path`` as the repository-relative name a report cites (``results/leaderboard_autopilot.json``)."""
    return path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else str(path)


class Study(StageEngine):
    """Runs (and resumes) the stages of one preset in ``out``; ``expert``/``env_fn`` override the coach and
    the env (tests). ``command`` heads every report file. ``threads``: torch threads of the stages that train or
    collect in this process (None: agents.hardware.default_threads(), every core it may use)."""

    def __init__(self, *, preset: StudyPreset, out: str | os.PathLike, weights: Optional[Mapping[str, str]] = None,
                 report_dir: Optional[str | os.PathLike] = None, expert: Any = None,
                 env_fn: Optional[Callable[[], Any]] = None, command: Optional[str] = None,
                 archive_dir: Optional[str | os.PathLike] = None, threads: Optional[int] = None,
                 log: Callable[[str], None] = print):
        super().__init__(out=out, archive_dir=archive_dir or ARCHIVE_ROOT / preset.home_name,
                         archiving=preset.archive, log=log)
        self.preset = preset
        self.weights = dict(weights or {})
        self.report_dir = Path(report_dir) if report_dir else RESULTS / f"study_{preset.name}"
        self._expert, self.env_fn = expert, env_fn
        self.command = command or "python -m benchmarks.study " + " ".join(sys.argv[1:])
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1 (or None: every core), got {threads}")
        self.threads = default_threads() if threads is None else int(threads)

    # -------------------------------------------------------------------------------------------- arithmetic
    def train_precision(self) -> str:
        """What fine-tuning runs in on the CPU: the preset's train_precision, "auto" resolved from the CPU's flags
        (agents/hardware.py). Read when a stage's config is built, so the resolved value is in its record."""
        return resolve_precision(self.preset.train_precision, device=self.preset.device, name="train_precision")

    def eval_precision(self) -> str:
        """f_E's arithmetic when evaluating (benchmarks.evaluation.CILRSPolicy), resolved as ``train_precision``."""
        return resolve_precision(self.preset.eval_precision, device=self.preset.device, name="eval_precision")

    def use_threads(self) -> int:
        """Set torch's threads to ``threads`` at a stage's start (an in-process evaluation leaves one thread) and
        return that number for the stage's record."""
        import torch

        torch.set_num_threads(self.threads)
        return self.threads

    def arithmetic_note(self) -> str:
        """One line on what the run's stages compute in, with a warning where bf16 is asked of a CPU that emulates it."""
        p, units = self.preset, bf16_units()
        line = (f"[study] fine-tuning in {self.train_precision()} (train_precision={p.train_precision}), evaluation "
                f"in {self.eval_precision()} (eval_precision={p.eval_precision}), {self.threads} torch threads; "
                f"bf16 units: {', '.join(units) or 'none'}")
        asked = [k for k in ("train_precision", "eval_precision") if getattr(p, k) == "bf16"]
        if asked and not units and p.device == "cpu":
            line += (f". {' and '.join(asked)}=bf16 on a CPU without bf16 units runs emulated, many times slower than "
                     "fp32 (auto would pick fp32)")
        return line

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

            self._expert = make_expert("coach", str(self.preset.coach_path))
        return self._expert

    def expert_id(self) -> Dict[str, Any]:
        """The labeller in every stage's key: a coach by its file's hash (so a stage made with another coach file
        is not reused), another expert by name."""
        path = self.preset.coach_path
        if getattr(self.expert, "name", "") == "coach" and path.is_file():
            return {"name": "coach", "sha256": file_sha256(path)}
        return {"name": getattr(self.expert, "name", type(self.expert).__name__)}

    def run(self) -> Dict[str, Any]:
        """Every stage in order, then the report; returns the report's payload."""
        p = self.preset
        self.log(self.arithmetic_note())
        if p.archive:
            self.restore()
        methods = self.methods()
        n_stages = 3 + 2 * (len(methods) * len(p.train_seeds) + len(p.bc_baseline)) * len(p.modes)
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
        curves: Dict[str, Any] = {}  # run key -> (method, mode, training seed, DAgger record, curves record)
        for m in methods:
            for mode in p.modes:
                for seed in p.train_seeds:
                    dag = self.stage_dagger(m, mode, enc, demos, seed)
                    step(f"dagger {self.run_tag(m, mode, seed)}")
                    curves[run_key(m, mode, seed, p.seed)] = (m, mode, seed, dag, self.stage_curves(m, mode, dag, seed))
        for m in p.bc_baseline:  # the "imitation BC (log-likelihood)" rows: round 0 only, BC's own loss
            for mode in p.modes:
                bc = self.stage_bc_baseline(m, mode, enc, demos)
                step(f"bc {m} {mode}")
                curves[f"{m}/{mode}{BC_SUFFIX}"] = (m, mode + BC_SUFFIX, p.seed, bc,
                                                    self.stage_curves(m, mode + BC_SUFFIX, bc))
        write_curves_report(preset=p, curves={k: (m, mode, s, d["result"], c["result"])
                                              for k, (m, mode, s, d, c) in curves.items()},
                            out_dir=self.report_dir, command=self.command)
        runs: Dict[str, Dict[str, Any]] = {}
        for key, (m, mode, seed, dag, cur) in curves.items():
            ev = self.stage_finals(m, mode, dag, cur, seed)
            mode = mode.replace(BC_SUFFIX, BC_LABEL)
            step(f"eval {key}")
            runs[key] = {"method": m, "mode": mode, "train_seed": seed, "dagger": dag["result"], "eval": ev["result"],
                         "dagger_folder": dag["folder"], "eval_folder": ev["folder"], "arithmetic": arithmetic(dag, cur)}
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

    def dagger_options(self, *, rounds: int, seed: Optional[int] = None):
        """Collection options; ``seed``: a training seed's DAgger episodes (None: the preset's, as the demos)."""
        from agents.cilrs.dagger import DaggerOptions
        from agents.cilrs.model import image_size_for

        p = self.preset
        return DaggerOptions(rounds=rounds, demo_frames=p.demo_frames, dagger_steps=p.dagger_steps,
                             max_episode_steps=p.collect_max_episode_steps, traffic=p.traffic,
                             store_size=image_size_for(p.image_size), seed=p.seed if seed is None else seed,
                             demo_cover=p.demo_cover, retrain=p.retrain)

    def collect_key(self) -> Dict[str, Any]:
        """Stage-key entries of lockstep collection, only where it is on (stages made without it keep their keys)."""
        return {"collect_envs": self.preset.collect_envs} if self.preset.collect_envs != 1 else {}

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
        config = {"expert": self.expert_id(), "routes": routes, "options": key_fields(self.dagger_options(rounds=0), "dagger"),
                  "noise": asdict(noise), **self.collect_key()}

        def fn(d: Path):
            from agents.cilrs.dagger import DaggerTrainer
            from agents.cilrs.data import read_shard_meta
            from agents.cilrs.model import OBS_KEYS, CILRSConfig
            from agents.cilrs.train import TrainOptions

            self.use_threads()
            opts = self.dagger_options(rounds=0)
            obs_keys = tuple(dict.fromkeys((*OBS_KEYS, *getattr(self.expert, "obs_keys", ()))))
            trainer = DaggerTrainer(out_dir=d, model_config=CILRSConfig(method="random", arch=p.arch, seed=p.seed),
                                    train_options=TrainOptions(), options=opts, expert=self.expert,
                                    env_fn=self.make_env_fn(opts, obs_keys, noise=noise), routes=routes,
                                    check_conditions=True, n_envs=p.collect_envs, log=self.log)
            summary = trainer.collect_demonstrations()
            metas = [read_shard_meta(s) for s in trainer.round_shards(0)]
            steps = sum(m["visited_steps"] for m in metas)
            return {"data": str((d / "data").relative_to(self.out)), "frames": summary["frames_kept"],
                    "episodes": summary["episodes"], "noisy_steps": sum(m.get("noisy_steps", 0) for m in metas),
                    "visited_steps": steps, "seconds": summary["seconds"],
                    "steps_per_s": round(float(np.mean([m["steps_per_s"] for m in metas])), 2) if metas else None}

        return self.run_stage("demos", config, fn)

    # ------------------------------------------------------------------------------------- c. DAgger
    def model_config(self, method: str, mode: str, enc: Mapping[str, Any], seed: Optional[int] = None):
        from agents.cilrs.model import CILRSConfig, image_size_for

        p = self.preset
        e = enc[method]
        return CILRSConfig(method=method, arch=p.arch, weights=e.get("weights"), image_size=image_size_for(p.image_size),
                           freeze="all" if mode == "frozen" else p.finetune_freeze, pool=p.pool,
                           standstill_rule=p.standstill_rule,
                           seed=(p.seed if seed is None else seed) if method == "random" else None)

    def finetune_options(self, mode: str, seed: Optional[int] = None):
        """The training of a round r >= 1 when the preset fine-tunes (retrain="finetune"): from agent r-1, a few
        epochs at a constant small lr, a stop's frames drawn half go (docs/cilrs.md); None when it retrains."""
        from dataclasses import replace

        p = self.preset
        if p.retrain != "finetune":
            return None
        return replace(self.train_options(mode, seed), epochs=p.finetune_epochs, lr=p.finetune_lr, lr_gamma=1.0,
                       restart_share=p.restart_share)

    def train_options(self, mode: str, seed: Optional[int] = None):
        from agents.cilrs.train import TrainOptions

        p = self.preset
        seed = p.seed if seed is None else seed
        # bf16 mixed precision: the full preset's CUDA path, and CPU fine-tuning where train_precision resolves to bf16
        dev = {"device": p.device, "amp": p.device == "cuda" or (mode == "finetune" and self.train_precision() == "bf16")}
        if mode == "frozen":
            return TrainOptions(epochs=p.head_epochs, batch_size=p.head_batch_size, lr=p.head_lr,
                                lr_step_epoch=p.head_lr_step_epoch, seed=seed, **dev)
        return TrainOptions(epochs=p.epochs, batch_size=p.batch_size, lr=p.lr, lr_step_epoch=p.lr_step_epoch,
                            seed=seed, **dev)

    def run_tag(self, method: str, mode: str, seed: Optional[int] = None) -> str:
        """A run's stage-name part: "<method>-<mode>", plus "-s<seed>" for a training seed other than the preset's."""
        return f"{method}-{mode}" + ("" if seed is None or seed == self.preset.seed else f"-s{seed}")

    def stage_dagger(self, method: str, mode: str, enc: Mapping[str, Any], demos: Mapping[str, Any],
                     seed: Optional[int] = None) -> Dict[str, Any]:
        """One training run (``seed``: a training seed, None: the preset's) of ``method`` in ``mode``."""
        if mode not in MODES:
            raise ValueError(f"mode={mode!r}; valid: {list(MODES)}")
        p = self.preset
        routes = self.train_routes()
        from agents.cilrs.conditions import check_training_conditions

        check_training_conditions(stage="DAgger collection", routes=routes)
        model = self.model_config(method, mode, enc, seed)
        finetune = self.finetune_options(mode, seed)
        config = {"demos": demos["hash"], "encoder": portable(enc[method]), "mode": mode, "model": key_fields(model, "model"),
                  "train": key_fields(self.train_options(mode, seed), "train"),
                  "options": key_fields(self.dagger_options(rounds=p.rounds, seed=seed), "dagger"),
                  "frame_cap": p.frame_cap, "routes": routes, "expert": self.expert_id(), "device": p.device,
                  **self.collect_key()}
        # set only where the preset uses them, so the stages made before they existed keep their keys
        if finetune is not None:
            config["finetune"] = key_fields(finetune, "train")
        if p.brake_share is not None:
            config["brake_share"] = p.brake_share

        def fn(d: Path):
            from agents.cilrs.dagger import DaggerTrainer
            from agents.cilrs.frozen import FrozenDaggerTrainer
            from agents.cilrs.model import OBS_KEYS

            self.ensure_demos(demos)
            threads = self.use_threads()
            opts = self.dagger_options(rounds=p.rounds, seed=seed)
            obs_keys = tuple(dict.fromkeys((*OBS_KEYS, *getattr(self.expert, "obs_keys", ()))))
            kw: Dict[str, Any] = {}
            if mode == "frozen" and len(p.train_seeds) > 1:  # the seeds' runs encode the shared demos once
                kw["shared_features"] = self.out / "features" / config_hash(
                    {"demos": demos["hash"], "encoder": portable(enc[method]), "model": key_fields(model, "model")})
            cls = FrozenDaggerTrainer if mode == "frozen" else DaggerTrainer
            trainer = cls(out_dir=d, model_config=model, train_options=self.train_options(mode, seed), options=opts,
                          expert=self.expert, env_fn=self.make_env_fn(opts, obs_keys), routes=routes,
                          demos=self.out / demos["result"]["data"], frame_cap=p.frame_cap, check_conditions=True,
                          finetune_options=finetune, brake_share=p.brake_share, n_envs=p.collect_envs,
                          log=self.log, **kw)
            agents = trainer.run()
            if mode == "frozen":  # the agents evaluated (and archived) are head files: f_E is the shipped one
                from agents.cilrs.model import load_cilrs, save_cilrs_head

                agents = [save_cilrs_head(load_cilrs(a), Path(a).with_name("head.pt")) for a in agents]
            import csv

            with open(d / "dagger_log.csv", newline="") as f:
                rows = list(csv.DictReader(f))
            return {"agents": [str(Path(a).relative_to(self.out)) for a in agents], "log": rows,
                    "precision": "bf16" if config["train"]["amp"] else "fp32", "threads": threads}

        return self.run_stage(f"dagger-{self.run_tag(method, mode, seed)}", config, fn)

    def stage_bc_baseline(self, method: str, mode: str, enc: Mapping[str, Any], demos: Mapping[str, Any]) -> Dict[str, Any]:
        """imitation's BC with its own loss (Gaussian log-likelihood; agents/cilrs/imitation_data.py) on the round-0
        demonstrations: the same CILRS network and encoder as ``method``'s ``mode`` row, another loss, no DAgger.
        Returns a record shaped like ``stage_dagger``'s (one agent)."""
        if method not in self.methods():
            raise ValueError(f"bc_baseline method {method!r} is not among this study's methods {self.methods()}")
        p = self.preset
        model = self.model_config(method, mode, enc)
        config = {"demos": demos["hash"], "encoder": portable(enc[method]), "mode": mode, "model": key_fields(model, "model"),
                  "loss": "imitation BC log-likelihood", "epochs": p.bc_epochs, "batch_size": p.bc_batch_size,
                  "lr": p.bc_lr, "seed": p.seed, "amp": self.train_options(mode).amp, "expert": self.expert_id()}

        def fn(d: Path):
            import torch

            from agents.cilrs.conditions import check_training_shards
            from agents.cilrs.data import list_shards, round_dir
            from agents.cilrs.imitation_data import train_bc_baseline
            from agents.cilrs.model import CILRS, save_cilrs, save_cilrs_head

            self.ensure_demos(demos)
            threads = self.use_threads()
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
            return {"agents": [str(Path(agent).relative_to(self.out))], "log": [row], "bc": res["epochs"],
                    "precision": "bf16" if config["amp"] else "fp32", "threads": threads}

        return self.run_stage(f"bc-{method}-{mode}", config, fn)

    # ------------------------------------------------------------------------------------- d. evaluation
    def _stage_of(self, agent: str) -> Optional[str]:
        """The stage folder a ``cilrs:PATH`` agent file lives in when it is this study's (None otherwise)."""
        kind, _, path = agent.partition(":")
        return Path(path).relative_to(self.out).parts[0] if kind == "cilrs" and Path(path).is_relative_to(self.out) else None

    def _set_aside_stale_rows(self, log_path: Path, *, name: str, agent: str) -> None:
        """Rows scored by an agent file that this process trained again are set aside (``*.stale-*.jsonl.old``),
        never mixed with the new file's."""
        if self._stage_of(agent) in self._rebuilt and log_path.is_file():
            stale = log_path.with_name(f"{name}.stale-{int(time.time())}.jsonl.old")
            log_path.rename(stale)
            self.log(f"[study] {name}: its rows came from the agent before it was trained again; kept as "
                     f"{stale.name}, starting over")

    def leaderboard(self, *, agent: str, routes: Optional[int], name: str, out: Path,
                    splits: Sequence[str] = EVAL_SPLITS, seeds: Optional[Sequence[int]] = None) -> Dict[str, Any]:
        """benchmarks.leaderboard's run (``run_leaderboard``) in ``out``: the preset's ``eval_routes``, else
        ``routes`` town-stratified routes of each split (all when None), its seeds, traffic and batched lockstep
        workers, f_E at ``eval_precision``; rows appended and resumed. A study agent file that is missing is
        trained again first (rebuild_stage). Returns {"summary", "routes_note", "file"}."""
        from benchmarks.leaderboard import LeaderboardOptions, run_leaderboard

        p = self.preset
        stage = self._stage_of(agent)
        if stage and not Path(agent.partition(":")[2]).is_file():
            self.rebuild_stage(stage)
        self._set_aside_stale_rows(out / f"{name}.episodes.jsonl", name=name, agent=agent)
        rules = self.scoring_rules()
        if rules and agent.startswith("cilrs:"):  # a copy that acts with them, same weights
            from agents.cilrs.rules import with_acting_rules

            agent = "cilrs:" + str(with_acting_rules(agent.partition(":")[2], out_dir=out / "acting_rules", **rules))
        opts = LeaderboardOptions(agent=agent, splits=tuple(splits), seeds=tuple(seeds or p.eval_seeds),
                                  traffic=p.traffic, routes=None if p.eval_routes else routes,
                                  route_ids=p.eval_routes or None, workers=p.workers,
                                  episodes_per_worker=p.episodes_per_worker, max_episode_steps=p.eval_max_episode_steps,
                                  precision=self.eval_precision(), device=p.device, name=name, out=str(out))
        count = itertools.count(1)

        def on_episode(row: Mapping[str, Any]) -> None:
            if p.archive and next(count) % ARCHIVE_EVERY == 0:
                self.archive()

        payload = run_leaderboard(opts, log=self.log, on_episode=on_episode)
        return {"summary": payload["summary"], "routes_note": payload["routes_note"], "file": f"{name}.json"}

    def scoring_rules(self) -> Dict[str, Any]:
        """The acting rules the preset's agents are scored with beyond those they drive their rounds with
        (agents/cilrs/rules.py): only those it sets."""
        from agents.cilrs.rules import rules_on

        return rules_on(overspeed_margin=self.preset.overspeed_margin, restart_after_s=self.preset.restart_after_s)

    def _eval_base(self, dag: Mapping[str, Any]) -> Dict[str, Any]:
        p = self.preset
        base = {"dagger": dag["hash"], "seeds": p.eval_seeds, "traffic": p.traffic, "eval_routes": p.eval_routes,
                "max_episode_steps": p.eval_max_episode_steps, "precision": self.eval_precision(),
                **self.scoring_rules()}  # set only where used: the stages made before a rule keep their keys
        return base if p.device == "cpu" else {**base, "device": p.device}  # CPU stages keep their hashes

    def stage_curves(self, method: str, mode: str, dag: Mapping[str, Any], seed: Optional[int] = None) -> Dict[str, Any]:
        """Every round's agent on ``curve_routes`` routes x ``curve_seeds`` (one stage): Figs 1-2 and the choice
        of the best round."""
        p = self.preset
        agents = dag["result"]["agents"]
        curve_seeds = p.curve_seeds or p.eval_seeds

        def curves(d: Path):
            return {r: self.leaderboard(agent=f"cilrs:{self.out / a}", routes=p.curve_routes, seeds=curve_seeds,
                                        name=f"round_{r:02d}_curve", out=d) for r, a in enumerate(agents)}

        return self.run_stage(f"eval-{self.run_tag(method, mode, seed)}", {**self._eval_base(dag), "routes": p.curve_routes,
                                                        "seeds": curve_seeds}, curves)

    def stage_finals(self, method: str, mode: str, dag: Mapping[str, Any], rec: Mapping[str, Any],
                     seed: Optional[int] = None) -> Dict[str, Any]:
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
                return self.run_stage(f"final-{self.run_tag(method, mode, seed)}-r{r:02d}", {**base, "routes": p.final_routes, "round": r},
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


def run_key(method: str, mode: str, seed: int, preset_seed: int) -> str:
    """"<method>/<mode>", plus "/s<seed>" for a training seed other than the preset's (the report's run keys)."""
    return f"{method}/{mode}" + ("" if seed == preset_seed else f"/s{seed}")


def arithmetic(dag: Mapping[str, Any], curves: Mapping[str, Any]) -> Dict[str, Any]:
    """What a row trained and was evaluated in, read from its stage records: a training stage's config says
    whether it autocast to bf16 (``amp``), an evaluation's config its f_E precision; threads where recorded."""
    cfg = dag.get("config", {})
    amp = cfg.get("train", cfg).get("amp")
    return {"training": dag["result"].get("precision") or ("-" if amp is None else "bf16" if amp else "fp32"),
            "threads": dag["result"].get("threads"), "evaluation": curves.get("config", {}).get("precision", "-")}
