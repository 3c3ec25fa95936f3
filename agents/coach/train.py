"""Train the coach: SB3 PPO + ``CoachPolicy`` on LeaderboardLite's TRAIN split (docs/reference.md §3).

Roach's PPO settings, and what changes on a 2-core CPU (measured on one: a 256-sample XtMaCNN
update step at 96 px takes ~0.27 s on idle cores and 0.5 s on one thread under load, so Roach's
12288-step x 20-epoch update would cost 4-8 min of gradient steps alone; Roach trained 10M steps,
the budget here is ~1M):
- rollout per update: ``n_envs x n_steps`` = 2 x 1024 = 2048 (Roach 12288): more, smaller updates
  from far fewer env steps.
- ``n_epochs`` 10 (Roach 20): halves the gradient cost per env step; an update (80 gradient steps) still takes
  ~25-60 s, against ~7-16 s to collect its 2048 env steps (LeaderboardLite, 2 envs: 130-285 steps/s).
  The update dominates; cut epochs further before adding envs.
- ``learning_rate`` 1e-4 (Roach 1e-5): 10x fewer env steps and half the epochs. Untuned; target_kl
  caps each update (SB3 stops the epochs once approx_kl > 1.5 target_kl), so a too-large rate shows
  as early-stopped updates in TensorBoard (train/approx_kl, train/n_updates) - lower it then.
- unchanged: batch 256, gamma 0.99, GAE 0.9, clip 0.2, entropy 0.01, value 0.5, grad norm 0.5,
  target KL 0.01.

Fine-tuning a cloned coach (``init_from``; docs/coach.md "Fine-tuning the cloned coach with PPO"): ``CoachPPO`` adds
a critic warm-up with the actor frozen (``critic_warmup_steps``), a decaying KL anchor to the starting policy
(``anchor_coef``, ``anchor_decay_steps``) and Roach's exploration term (``explore_coef``, ``explore_steps``); each is
off by default, and with all off the update is SB3's own. ``eval_every`` draws the learning curve
(agents/coach/curve.py: OUT/curve.csv, OUT/curve.png).

Throughput (docs/coach.md; results/ppo_speed.md measures each lever against these defaults in one run):
``vec_env="lockstep"`` steps many envs per process with one batched policy forward a step
(agents/coach/vec_env.py); ``precision="auto"`` autocasts the BEV CNN to bfloat16 where the CPU has bf16 units
and ``channels_last`` lays it out NHWC (agents/coach/precision.py); the update's cost per env step is
``n_epochs`` gradient passes.

Checkpoints are SB3 ``PPO.save`` zips (trusted, our own) written atomically to ``OUT/checkpoints``
between updates, where weights, optimiser and ``num_timesteps`` agree; ``--resume`` continues from
the newest with ``reset_num_timesteps=False``, so step counts and TensorBoard curves carry on.
``--export`` writes the safe coach file that ``agents.coach.load_coach`` reads.
"""
from __future__ import annotations

import dataclasses
import importlib
import json
import re
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import gymnasium as gym
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv
from tqdm import tqdm

from agents.coach.coach_file import check_state_dict, load_coach_file, save_coach_file
from agents.coach.curve import EVAL_ROUTES, LearningCurve
from agents.coach.policy import DIST_TYPES, CoachPolicy
# re-exported: checkpoints pickle the rollout buffer class as agents.coach.train.IndexedDictRolloutBuffer
from agents.coach.ppo import (ANCHOR_FILE, EXPLORE_SUGGEST, EXPLORE_TARGETS, FINE_TUNE_FIELDS,  # noqa: F401
                              CoachPPO, IndexedDictRolloutBuffer, PPOWithBC, load_anchor, save_anchor)
from agents.coach.precision import set_compute
from agents.coach.vec_env import LockstepVecEnv
from agents.hardware import PRECISION_CHOICES, check_precision
from carlalite_env.atomic import atomic_path, write_json
from carlalite_env.cli import option, parse_config
from carlalite_env.config import DEFAULT_CONFIG

# The coach only ever trains on the train towns/routes/weathers (docs/reference.md §1); test conditions stay unseen.
TRAIN_ENV_KWARGS = dict(split="train", traffic=DEFAULT_CONFIG["traffic"], obs_keys=["bev", "measurements", "speed", "command"],
                        mode="train")
# The learning curve drives train routes under the Leaderboard's rules (mode "eval"), as benchmarks/leaderboard.py.
EVAL_ENV_KWARGS = dict(TRAIN_ENV_KWARGS, mode="eval")
VEC_ENVS = ("subproc", "dummy", "lockstep")
CHECKPOINT_RE = re.compile(r"^step_(\d+)\.zip$")


@dataclass
class CoachTrainOptions:
    """Options of ``train``; every field is also a ``--flag`` of examples/train_coach.py."""

    total_steps: int = option(1_000_000, "env steps in all, counted across envs (Roach: 10M); resume keeps counting")
    n_envs: int = option(2, "parallel envs; one per core is the sweet spot, more only helps if the env waits")
    out: str = option("runs/coach", "run directory: checkpoints/, tensorboard/, options.json")
    resume: bool = option(False, "continue from the newest checkpoint in OUT (start fresh if there is none)")
    seed: int = option(0, "seeds PPO and the envs (env i gets seed + i)")
    n_steps: int = option(1024, "env steps per env per update (rollout = n_envs x n_steps; Roach 12288 total)")
    batch_size: int = option(256, "PPO minibatch (Roach 256)")
    n_epochs: int = option(10, "passes over each rollout (Roach 20; halved for CPU)")
    learning_rate: float = option(1e-4, "Adam (Roach 1e-5; raised for ~10x fewer steps, see the module doc)")
    gamma: float = option(0.99, "discount (Roach)")
    gae_lambda: float = option(0.9, "GAE lambda (Roach)")
    clip_range: float = option(0.2, "PPO ratio clip (Roach)")
    ent_coef: float = option(0.01, "entropy bonus (Roach); raise if the Beta collapses early")
    vf_coef: float = option(0.5, "value loss weight (Roach)")
    max_grad_norm: float = option(0.5, "gradient clipping (Roach)")
    target_kl: float = option(0.01, "stop an update's epochs once approx_kl > 1.5 x this (Roach); 0 turns it off")
    dist_type: str = option("beta", '"beta" (Roach) or "gaussian" (SB3 diagonal Gaussian, for '
                                    'comparison)', choices=DIST_TYPES)
    checkpoint_every: int = option(10_000, "env steps between checkpoints (taken at the next update boundary)")
    keep_checkpoints: int = option(3, "newest checkpoints kept on disk (~26 MB each)")
    vec_env: str = option("subproc", '"subproc" (SB3: one process per env), "dummy" (SB3: in-process) or "lockstep" '
                                     '(agents/coach/vec_env.py: n_envs over --workers processes, observations in '
                                     'shared memory; use 8-16 envs)', choices=VEC_ENVS)
    workers: int = option(0, "lockstep only: processes holding the envs (0: all in the training process; 2 spreads "
                             "env stepping over 2 cores when they are idle)")
    env_id: str = option("LeaderboardLite-v0", "gymnasium id, made with the train-split kwargs above")
    device: str = option("cpu", 'torch device for PPO ("cpu", "cuda", "auto")')
    precision: str = option("auto", '"fp32", "bf16" (autocast of the BEV extractor) or "auto": bf16 where the CPU has '
                                    'bf16 units (cpuinfo amx_bf16/avx512_bf16), else fp32 (emulated bf16 is many '
                                    'times slower); agents/coach/precision.py', choices=PRECISION_CHOICES)
    channels_last: bool = option(True, "NHWC layout for the BEV CNN (same weights; faster oneDNN convolutions, "
                                       "results/ppo_speed.md)")
    export: str = option("", "if set, write the safe coach file here when training ends")
    progress: bool = option(True, "tqdm progress bar")
    train_threads: int = option(1, "torch threads for the PPO update (collection always uses 1); 2 helps only on idle "
                                   "cores")
    from_stage: str = option("", "fresh run folders only: go on from this stage (agents/coach/stage.py: a committed "
                                 "policy, step count, options and curve; Adam restarts); the other options must be "
                                 "the stage's")
    init_from: str = option("", "fresh runs only: start from these weights (a coach file, e.g. agents/coach/bc's, "
                                "or a state-dict .pth)")
    bc_data: str = option("", "demonstrations folder (agents/coach/bc's OUT/data): after each PPO update, clone "
                              "them for bc_steps steps")
    bc_steps: int = option(8, "with bc_data: behaviour-cloning steps (minibatches of batch_size) after each PPO update")
    bc_standing: str = option("10,200", "with bc_data: agents.coach.bc fit's --standing-keep, --standing-go-keep for the frames "
                                        "cloned")
    bc_layout_mirror: float = option(0.0, "with bc_data: agents.coach.bc fit's --layout-mirror for the frames cloned (share of "
                                          "frames whose road gains its mirror image)")
    bc_layout_mix: float = option(0.0, "with bc_data: agents.coach.bc fit's --layout-mix for the frames cloned (share of frames "
                                       "that gain another frame's road off their own)")
    critic_warmup_steps: int = option(0, "env steps whose updates train the value head only (its MLP and output; the "
                                         "shared BEV extractor and the actor stay frozen, nor do bc_data steps run): "
                                         "every update whose rollout starts before this; 0: none")
    anchor_coef: float = option(0.0, "weight of KL(pi_start || pi) to the policy the run started from (init_from), "
                                     "on the rollout's observations; 0: off")
    anchor_from: str = option("", "fresh runs only: anchor to these weights (a coach file or state-dict .pth) instead "
                                  "of the starting policy, e.g. the cloned coach while init_from is a PPO stage")
    infraction_weight: float = option(0.0, "weight of the reward's r_infraction (carlalite_env/reward.py: the share of DS "
                                           "the Leaderboard takes for each infraction, e.g. -0.4 a vehicle collision); "
                                           "0: Roach's reward")
    anchor_decay_steps: int = option(0, "the anchor's weight falls linearly to 0 over this many env steps after "
                                        "the critic warm-up; 0: it stays anchor_coef")
    explore_coef: float = option(0.0, "Roach's exploration term: KL(pi || a fixed Beta) on the last explore_steps "
                                      "steps before an infraction ended an episode (Roach 0.05); 0: off")
    explore_steps: int = option(100, "with explore_coef: steps before such an episode end that get the term (Roach 100)")
    eval_every: int = option(0, "env steps between learning-curve points (at an update boundary; also at the start "
                                "and end): OUT/curve.csv and OUT/curve.png; 0: off")
    eval_routes: Tuple[str, ...] = option(EVAL_ROUTES, "train routes of the learning curve, one deterministic "
                                                       "episode each (agents/coach/curve.py EVAL_ROUTES: every "
                                                       "junction kind but straight without control)")
    curve_policies: bool = option(True, "with eval_every: keep each curve point's policy, OUT/curve_policies/step_N.zip "
                                        "(a coach file, ~9 MB), so the best point can be scored, not only the last")
    eval_seed: int = option(0, "route j of the curve resets with seed eval_seed + j, the same at every point")

    def __post_init__(self):
        if self.dist_type not in DIST_TYPES:
            raise ValueError(f"dist_type must be one of {DIST_TYPES}, got {self.dist_type!r}")
        if self.vec_env not in VEC_ENVS:
            raise ValueError(f"vec_env must be one of {VEC_ENVS}, got {self.vec_env!r}")
        check_precision(self.precision)
        if not 0 <= self.workers <= self.n_envs:
            raise ValueError(f"workers must be in 0..n_envs={self.n_envs} (0: every env in the training process), "
                             f"got {self.workers}")
        if self.workers and self.vec_env != "lockstep":
            raise ValueError(f"workers applies to vec_env='lockstep' only, got vec_env={self.vec_env!r}")
        if self.target_kl < 0:
            raise ValueError(f"target_kl must be > 0, or 0 to turn it off, got {self.target_kl}")
        for name in ("total_steps", "n_envs", "n_steps", "batch_size", "n_epochs", "checkpoint_every", "keep_checkpoints",
                     "train_threads", "bc_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("bc_layout_mirror", "bc_layout_mix"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a share of frames in [0, 1], got {getattr(self, name)}")
        if not self.learning_rate >= 0:
            raise ValueError(f"learning_rate must be >= 0 (0: the update leaves the weights), got {self.learning_rate}")
        for name in ("critic_warmup_steps", "anchor_decay_steps", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0: off), got {getattr(self, name)}")
        if self.anchor_from and not Path(self.anchor_from).is_file():
            raise FileNotFoundError(f"anchor_from {self.anchor_from} is not a file (a coach file or state-dict .pth)")
        for name in ("anchor_coef", "explore_coef", "infraction_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 (0: off), got {getattr(self, name)}")
        if self.explore_steps < 1:
            raise ValueError(f"explore_steps must be >= 1, got {self.explore_steps}")
        if self.explore_coef and self.dist_type != "beta":
            raise ValueError(f"explore_coef needs dist_type='beta' (Roach's targets are Betas), got {self.dist_type!r}")
        self.eval_routes = tuple(self.eval_routes)
        if self.eval_every:
            if not self.eval_routes:
                raise ValueError("eval_every needs eval_routes (train route ids, e.g. "
                                 f"{','.join(EVAL_ROUTES)})")
            if self.env_id == "LeaderboardLite-v0":
                from carlalite_env import list_routes

                valid = list_routes("train")
                bad = [r for r in self.eval_routes if r not in valid]
                if bad:
                    raise ValueError(f"eval_routes {bad} are not train routes; valid: {', '.join(valid)}")


def make_env_fn(env_id: str, *, seed: int, env_kwargs: Dict) -> Callable[[], gym.Env]:
    def make() -> gym.Env:
        if env_id not in gym.registry:
            importlib.import_module("carlalite_env")  # registers LeaderboardLite-v0 (in each subprocess too)
        env = Monitor(gym.make(env_id, **env_kwargs))
        env.action_space.seed(seed)  # reset seeds come from PPO's seed via VecEnv.seed (env i: seed + i)
        return env

    return make


def train_env_kwargs(options: CoachTrainOptions) -> Dict:
    """TRAIN_ENV_KWARGS with the run's reward: Roach's, plus r_infraction when infraction_weight > 0."""
    if not options.infraction_weight:
        return dict(TRAIN_ENV_KWARGS)
    return dict(TRAIN_ENV_KWARGS, reward={"w_infraction": options.infraction_weight})


def make_train_venv(options: CoachTrainOptions) -> VecEnv:
    kwargs = train_env_kwargs(options)
    fns = [make_env_fn(options.env_id, seed=options.seed + i, env_kwargs=kwargs) for i in range(options.n_envs)]
    if options.vec_env == "lockstep":
        return LockstepVecEnv(fns, workers=options.workers)
    return SubprocVecEnv(fns) if options.vec_env == "subproc" else DummyVecEnv(fns)


def atomic_save(model: PPO, path: Path) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        model.save(f)


def list_checkpoints(out: Path) -> List[Path]:
    """Checkpoints in ``out/checkpoints``, oldest first (by the step in their name)."""
    folder = out / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*.zip") if (m := CHECKPOINT_RE.match(p.name))]
    return [p for _, p in sorted(found)]


class CheckpointAtUpdate(BaseCallback):
    """Saves at rollout start, i.e. right after an update: weights, optimiser and num_timesteps agree."""

    def __init__(self, *, out: Path, every: int, keep: int):
        super().__init__()
        self.out, self.every, self.keep = out, every, keep
        self.last_saved: Optional[int] = None

    def _on_training_start(self) -> None:
        self.last_saved = self.model.num_timesteps

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps - self.last_saved >= self.every:
            self.save()

    def _on_step(self) -> bool:
        return True

    def save(self) -> Path:
        path = self.out / "checkpoints" / f"step_{self.model.num_timesteps:09d}.zip"
        atomic_save(self.model, path)
        self.last_saved = self.model.num_timesteps
        for old in list_checkpoints(self.out)[: -self.keep]:
            old.unlink()
        return path


class TorchThreads(BaseCallback):
    """One torch thread while collecting, ``train_threads`` while updating.

    Collection runs the policy on n_envs observations while the env processes hold the cores; a second
    OpenMP thread then only spins (measured under load: forward 39 ms with 2 threads vs 4.6 ms with 1;
    a 256-sample update step 2.0 s vs 0.5 s). On otherwise idle cores 2 update threads are faster.
    """

    def __init__(self, *, train_threads: int):
        super().__init__()
        self.train_threads = train_threads
        self.initial = th.get_num_threads()

    def _on_rollout_start(self) -> None:
        th.set_num_threads(1)

    def _on_rollout_end(self) -> None:
        th.set_num_threads(self.train_threads)

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        th.set_num_threads(self.initial)


def training_clock(model) -> float:
    """Wall seconds so far, less those the learning curve spent evaluating (``model.eval_seconds``), so that the
    rates count training only."""
    return time.perf_counter() - getattr(model, "eval_seconds", (0.0, 0.0))[0]


class ProgressAndSpeed(BaseCallback):
    """tqdm bar over env steps; logs env steps/s during collection and overall (learning-curve evaluations not
    counted), and Roach's reward terms."""

    def __init__(self, *, total_steps: int, show_bar: bool):
        super().__init__()
        self.total_steps, self.show_bar = total_steps, show_bar
        self.bar: Optional[tqdm] = None
        self.t_rollout = self.t_start = 0.0
        self.steps_rollout = self.steps_start = 0
        self.collect_sps = self.overall_sps = float("nan")

    def _on_training_start(self) -> None:
        self.t_start, self.steps_start = training_clock(self.model), self.model.num_timesteps
        self.bar = tqdm(total=self.total_steps, initial=self.model.num_timesteps, unit="step",
                        disable=not self.show_bar, dynamic_ncols=True)

    def _on_rollout_start(self) -> None:
        self.t_rollout, self.steps_rollout = training_clock(self.model), self.model.num_timesteps

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        for info in self.locals.get("infos", []):
            for name, value in info.get("reward_terms", {}).items():
                self.logger.record_mean(f"reward_terms/{name}", float(value))
            if "episode" in info and "route_completion" in info.get("metrics", {}):  # an episode ended (Monitor)
                self.logger.record_mean("rollout/route_completion", float(info["metrics"]["route_completion"]))
        return True

    def _on_rollout_end(self) -> None:
        now = training_clock(self.model)
        self.collect_sps = (self.model.num_timesteps - self.steps_rollout) / max(now - self.t_rollout, 1e-9)
        self.overall_sps = (self.model.num_timesteps - self.steps_start) / max(now - self.t_start, 1e-9)
        self.logger.record("time/collect_steps_per_s", self.collect_sps)
        self.logger.record("time/overall_steps_per_s", self.overall_sps)
        self.bar.set_postfix(collect_sps=f"{self.collect_sps:.0f}", overall_sps=f"{self.overall_sps:.0f}")

    def _on_training_end(self) -> None:
        self.bar.close()


class PhaseTimes(BaseCallback):
    """Per PPO iteration: env steps, seconds of collection and of the update (wall clock and ``cpu_clock``), epochs
    run (target_kl may stop them early) and the update's train/approx_kl. ``rows`` holds one dict an iteration.

    :param cpu_clock: CPU seconds so far; the default counts this process only (the update and in-process envs),
        benchmarks/ppo_speed.py's adds the env processes. On shared cores, CPU seconds measure the work and wall
        seconds the wait as well.
    """

    def __init__(self, *, cpu_clock: Callable[[], float] = time.process_time):
        super().__init__()
        self.cpu_clock = cpu_clock
        self.rows: List[Dict[str, float]] = []
        self._t = self._cpu = 0.0
        self._steps = self._n_updates = 0

    def _now(self):
        cpu = getattr(self.model, "eval_seconds", (0.0, 0.0))[1]  # learning-curve evaluations: not training
        return training_clock(self.model), self.cpu_clock() - cpu

    def _on_rollout_start(self) -> None:
        self._close_update()
        (self._t, self._cpu), self._steps = self._now(), self.model.num_timesteps

    def _on_rollout_end(self) -> None:
        t, cpu = self._now()
        self.rows.append({"env_steps": self.model.num_timesteps - self._steps, "collect_s": t - self._t,
                          "collect_cpu_s": cpu - self._cpu})
        self._t, self._cpu, self._n_updates = t, cpu, self.model._n_updates

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self._close_update()

    def _close_update(self) -> None:
        # The update ran between the last rollout's end and now (SB3's learn: collect, log, train, repeat).
        if self.rows and "update_s" not in self.rows[-1]:
            t, cpu = self._now()
            logged = self.model.logger.name_to_value
            self.rows[-1].update(update_s=t - self._t, update_cpu_s=cpu - self._cpu,
                                 epochs=self.model._n_updates - self._n_updates,
                                 approx_kl=float(logged.get("train/approx_kl", float("nan"))))

    def rates(self, skip: int = 0) -> Dict[str, float]:
        """Env steps per second of collection, of updating and overall, per wall second and per CPU second
        (``*_per_cpu_s``), over the iterations after the first ``skip``."""
        rows = [r for r in self.rows[skip:] if "update_s" in r]
        out: Dict[str, float] = {"env_steps": sum(r["env_steps"] for r in rows)}
        for suffix in ("s", "cpu_s"):
            collect, update = (sum(r[f"{phase}_{suffix}"] for r in rows) for phase in ("collect", "update"))
            out[f"collect_{suffix}"], out[f"update_{suffix}"] = collect, update
            for name, seconds in (("collect", collect), ("update", update), ("overall", collect + update)):
                out[f"{name}_steps_per_{suffix}"] = out["env_steps"] / max(seconds, 1e-9)
        return out


def policy_from(policy, source: str):
    """A copy of ``policy`` with the weights of ``source`` (a coach file or state-dict .pth)."""
    import copy

    other = copy.deepcopy(policy)
    load_policy_weights(other, source)
    return other


def rebuild_anchor(policy, out: Path) -> Optional[Path]:
    """Write OUT/anchor_policy.pth again from the first run's ``anchor_from`` or else ``init_from``
    (OUT/options.json), which is what the fresh run saved there; None when that file is not here either
    (``load_anchor`` then says what is missing)."""
    first = json.loads((out / "options.json").read_text()) if (out / "options.json").is_file() else {}
    source = first.get("anchor_from") or first.get("init_from") or ""
    if not source or not Path(source).is_file():
        return None
    print(f"{out / ANCHOR_FILE} was missing: rebuilt from the first run's {source}")
    return save_anchor(policy_from(policy, source), out / ANCHOR_FILE)


def new_model(options: CoachTrainOptions, venv: VecEnv, out: Path) -> PPO:
    return CoachPPO(
        CoachPolicy,
        venv,
        learning_rate=options.learning_rate,
        n_steps=options.n_steps,
        batch_size=options.batch_size,
        n_epochs=options.n_epochs,
        gamma=options.gamma,
        gae_lambda=options.gae_lambda,
        clip_range=options.clip_range,
        ent_coef=options.ent_coef,
        vf_coef=options.vf_coef,
        max_grad_norm=options.max_grad_norm,
        target_kl=options.target_kl or None,
        policy_kwargs=dict(dist_type=options.dist_type, **init_policy_kwargs(options.init_from)),
        tensorboard_log=str(out / "tensorboard"),
        seed=options.seed,
        device=options.device,
        verbose=0,
        **{name: getattr(options, name) for name in FINE_TUNE_FIELDS},
    )


def train(options: CoachTrainOptions, *, venv: Optional[VecEnv] = None, callbacks: Sequence[BaseCallback] = ()) -> PPO:
    """Train (or resume) the coach to ``options.total_steps`` env steps; returns the PPO model.

    :param venv: a ready VecEnv to train on instead of ``make_train_venv(options)`` (tests, custom envs).
    :param callbacks: more SB3 callbacks for ``learn`` (e.g. a ``PhaseTimes`` to read the timings from).
    """
    out = Path(options.out)
    checkpoints = list_checkpoints(out)
    if checkpoints and not options.resume:
        raise FileExistsError(f"{out} already holds checkpoints ({checkpoints[-1].name}); pass --resume or another --out")
    venv = make_train_venv(options) if venv is None else venv
    try:
        if checkpoints:
            # Our own checkpoint: PPO.load unpickles, which is acceptable here and only here.
            model = CoachPPO.load(checkpoints[-1], env=venv, device=options.device, tensorboard_log=str(out / "tensorboard"))
            # New env seeds, so a resumed run does not replay the episodes it started with.
            model.set_random_seed(options.seed + model.num_timesteps)
            print(f"resuming from {checkpoints[-1]} at {model.num_timesteps} env steps "
                  f"(PPO hyper-parameters come from the checkpoint; {out / 'options.json'} keeps the first run's)")
            if options.from_stage:
                print(f"note: {out} holds checkpoints, so the newest goes on and --from-stage is not read")
            differ = {f: getattr(model, f) for f in FINE_TUNE_FIELDS if getattr(model, f) != getattr(options, f)}
            if differ:
                print(f"note: the checkpoint's {differ} hold, not the options' values")
        else:
            if options.resume:
                print(f"no checkpoint in {out / 'checkpoints'}; starting fresh")
            model = new_model(options, venv, out)
            if options.from_stage:  # agents/coach/stage.py: the run goes on where its committed stage ends
                from agents.coach.stage import check_stage_options, start_from_stage

                check_stage_options(options.from_stage, options)
                steps = start_from_stage(model, options.from_stage, out)
                model.set_random_seed(options.seed + steps)
                print(f"going on from the stage {options.from_stage} at {steps} env steps (Adam's moments restart)")
            else:
                if options.init_from:
                    load_policy_weights(model.policy, options.init_from)
                    print(f"policy initialised from {options.init_from}")
                if model.anchor_coef > 0:  # the starting policy (or anchor_from), before any update: what every
                    anchor = policy_from(model.policy, options.anchor_from) if options.anchor_from else model.policy
                    save_anchor(anchor, out / ANCHOR_FILE)  # resume anchors to
                write_json(out / "options.json", dataclasses.asdict(options), indent=2)
        if model.anchor_coef > 0:
            if not (out / ANCHOR_FILE).is_file():  # e.g. a fresh clone given only a checkpoint: the first run's init_from
                rebuild_anchor(model.policy, out)  # is the starting policy, bit for bit
            model.set_anchor(load_anchor(out / ANCHOR_FILE, model.device))  # fresh or resumed: the same weights
            ends = (f"falling linearly to 0 from {model.critic_warmup_steps + model.anchor_decay_steps} env steps on"
                    if model.anchor_decay_steps > 0 else "constant")  # w(t) of agents/coach/ppo.py
            print(f"anchored to {out / ANCHOR_FILE}: weight {model.anchor_weight(0):g}, {ends}; "
                  f"{model.anchor_weight(model.num_timesteps):g} now at {model.num_timesteps} env steps")
        precision = set_compute(model.policy, precision=options.precision, channels_last=options.channels_last)
        if model.anchor_policy is not None:
            set_compute(model.anchor_policy, precision=options.precision, channels_last=options.channels_last)
        print(f"policy computes in {precision}{', channels-last' if options.channels_last else ''} "
              f"(precision={options.precision!r})")
        if options.bc_data:
            model.attach_demonstrations(options.bc_data, steps=options.bc_steps, standing=options.bc_standing,
                                        seed=options.seed + model.num_timesteps, layout_mirror=options.bc_layout_mirror,
                                        layout_mix=options.bc_layout_mix)
        checkpoint = CheckpointAtUpdate(out=out, every=options.checkpoint_every, keep=options.keep_checkpoints)
        progress = ProgressAndSpeed(total_steps=options.total_steps, show_bar=options.progress)
        remaining = options.total_steps - model.num_timesteps
        if remaining > 0:
            t0, s0 = time.perf_counter(), model.num_timesteps
            phases = PhaseTimes()
            every = [checkpoint, progress, TorchThreads(train_threads=options.train_threads), phases, *callbacks]
            if options.eval_every:  # last: it dumps the logger, after the others have read the update's values
                every.append(LearningCurve(out=out, every=options.eval_every, routes=options.eval_routes,
                                           seed=options.eval_seed, save_policies=options.curve_policies,
                                           make_env=make_env_fn(options.env_id, seed=options.eval_seed,
                                                                env_kwargs=EVAL_ENV_KWARGS)))
            # reset_num_timesteps=False also on a fresh run, so resumed runs log into the same TensorBoard folder.
            model.learn(total_timesteps=remaining, callback=CallbackList(every), reset_num_timesteps=False,
                        tb_log_name="ppo")
            checkpoint.save()
            eval_s = getattr(model, "eval_seconds", (0.0, 0.0))[0]
            elapsed, rates = time.perf_counter() - t0 - eval_s, phases.rates()
            print(f"trained {model.num_timesteps - s0} env steps in {elapsed:.1f} s"
                  f"{f' (and {eval_s:.1f} s of learning-curve evaluation)' if eval_s else ''}: "
                  f"{(model.num_timesteps - s0) / elapsed:.1f} env steps/s overall; collection "
                  f"{rates['collect_steps_per_s']:.1f}, update {rates['update_steps_per_s']:.1f} env steps/s")
        else:
            print(f"already at {model.num_timesteps} >= total_steps {options.total_steps}; nothing to train")
        # The returned model computes as its checkpoints and coach file load anywhere: fp32, contiguous.
        set_compute(model.policy, precision="fp32", channels_last=False)
        if options.export:
            print(f"coach exported to {save_coach_file(model.policy, options.export)}")
        return model
    finally:
        venv.close()


def init_policy_kwargs(path: str) -> Dict:
    """The architecture keywords of the coach file ``--init-from`` names (e.g. the BC coach's hidden
    measurement fields), so the fresh PPO policy is built as the one whose weights it loads; {} otherwise."""
    if not path or not zipfile.is_zipfile(path):
        return {}
    with zipfile.ZipFile(path) as archive:
        if "config.json" not in archive.namelist():
            return {}
        kwargs = json.loads(archive.read("config.json"))["policy_kwargs"]
    return {k: kwargs[k] for k in ("min_concentration", "features_extractor_kwargs") if k in kwargs}


def load_policy_weights(policy: CoachPolicy, path: str) -> None:
    """Load a coach file's (or a plain state-dict file's) weights into ``policy``; shapes must match exactly.

    The warm start of PPO fine-tuning (``--init-from``): e.g. the behaviour-cloned coach of ``agents/coach/bc``.
    Only weights are read (no optimiser state, no hyper-parameters): those come from ``CoachTrainOptions``.
    """
    path = Path(path)
    if zipfile.is_zipfile(path) and "config.json" in zipfile.ZipFile(path).namelist():  # torch.save writes zips too
        source = load_coach_file(path)
        if source.dist_type != policy.dist_type:
            raise ValueError(f"{path} holds a {source.dist_type} coach, this run trains dist_type={policy.dist_type!r}")
        state = source.state_dict()
    else:
        state = th.load(path, map_location="cpu", weights_only=True)
    check_state_dict(policy, state, path)
    policy.load_state_dict(state)


def export_checkpoint(checkpoint: str, path: str) -> Path:
    """Write the safe coach file for a (trusted, our own) PPO checkpoint, e.g. the newest of a run."""
    return save_coach_file(PPO.load(checkpoint, device="cpu").policy, path)


def main(argv: Optional[Sequence[str]] = None, *, prog: str = "python -m agents.coach.train") -> PPO:
    return train(parse_config(CoachTrainOptions, prog=prog, description=__doc__, argv=argv))


if __name__ == "__main__":
    main()
