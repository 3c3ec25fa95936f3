"""DAgger for the CILRS agent, as the paper runs it (docs/reference.md §1, §3; paper §3.2):

    round 0      the expert drives the TRAIN split (train towns/routes, train weathers); every frame is kept
                 -> D_0; train agent_0 on D_0
    round r>=1   agent_{r-1} drives the same conditions (or, with probability beta_r per step, the expert
                 does); the expert labels every visited state; only the frames where agent and expert
                 disagree are kept, with the expert's label -> D_r; train agent_r on D_0 u ... u D_r
                 (from scratch by default: the paper retrains; ``retrain="finetune"`` starts from agent_{r-1})

Six agents for 5 rounds (agent_0 .. agent_5), each kept as OUT/agents/round_RR/agent.pt.

Disagreement (Roach's "critical" frames): |acc_agent - acc_expert| > acc_threshold (0.2, Roach), or
|steer_agent - steer_expert| > steer_threshold (0.1; our addition, since lateral mistakes are what make a
camera agent leave its lane; ``steer_threshold=None`` gives Roach's acc-only rule).

Experts: any object with ``label(env, obs) -> action`` (the env is passed so privileged experts can read its
state); if it also has ``distill_targets(obs) -> {"coach_alpha", "coach_beta", "coach_value"}`` those are
stored for later distillation; ``obs_keys`` lists the observation keys it reads. ``CoachExpert`` (the PPO
coach, from bev + measurements) and ``AutopilotExpert`` (privileged rule-based driver) are provided;
``make_expert("auto")`` takes the coach file when it exists, else the autopilot. The agent only ever sees
``camera``, ``speed`` and ``command``.

Beta mixing (Ross et al. 2011): a schedule is a callable round -> probability that the expert drives a step
(``ConstantBeta``, ``LinearBeta``); round 0 is always the expert's. Whoever drives, the kept frames are the
disagreement frames.

Layout and resume: OUT/options.json, OUT/data/round_RR/ep_EEEEE (see agents/cilrs/data.py),
OUT/agents/round_RR/{train_state.pt (until agent.pt is written), train_log.csv, agent.pt}, OUT/dagger_log.csv. A killed run re-run with
the same options skips every finished shard, round and epoch: a round's collection resumes at its first
unwritten episode (episode e of round r always uses the seed and route drawn from (seed, r, e)); training
resumes at its first unfinished epoch; a round whose agent.pt exists is done.
"""
from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Protocol, Sequence, Tuple, runtime_checkable

import numpy as np
import torch

from agents.cilrs.conditions import TrainConditionsGuard, check_training_conditions, check_training_shards
from agents.cilrs.data import (FrameDataset, FrameRecord, FrameSubset, clean_partial, list_shards, mark_round_complete,
                               read_shard_meta, round_dir, round_summary, shard_dir, write_shard)
from agents.cilrs.model import CILRS, OBS_KEYS as AGENT_OBS_KEYS, CILRSConfig, load_cilrs, resize_frames
from agents.cilrs.train import AGENT_NAME, TrainOptions, train_cilrs
from carlalite_env.atomic import atomic_path, write_json
from carlalite_env.config import DEFAULT_CONFIG

EXPERT_CHOICES = ("auto", "coach", "autopilot")
RETRAIN_CHOICES = ("scratch", "finetune")


# ------------------------------------------------------------------------------------------------ experts

@runtime_checkable
class Expert(Protocol):
    name: str
    obs_keys: Tuple[str, ...]

    def label(self, env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray: ...


class CoachExpert:
    """The Roach-like coach (``agents.load_coach``): deterministic Beta mode from bev + measurements."""

    name = "coach"
    obs_keys = ("bev", "measurements")

    def __init__(self, coach: Any):
        self.coach = coach

    def label(self, env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        return np.asarray(self.coach.predict(obs, deterministic=True)[0], np.float32)

    def label_batch(self, envs: Sequence[Any], obs_list: Sequence[Mapping[str, np.ndarray]]) -> np.ndarray:
        """(N, 2) labels of N episodes' observations in one forward (agents/cilrs/collect.py)."""
        batch = {k: np.stack([np.asarray(o[k]) for o in obs_list]) for k in self.obs_keys}
        return np.asarray(self.coach.predict(batch, deterministic=True)[0], np.float32).reshape(len(obs_list), 2)

    def distill_targets(self, obs: Mapping[str, np.ndarray]) -> Dict[str, np.ndarray]:
        dist = self.coach.action_distribution(obs)
        if "alpha" not in dist:  # a Gaussian coach has no Beta parameters to distil
            return {}
        return {"coach_alpha": dist["alpha"], "coach_beta": dist["beta"],
                "coach_value": np.float32(self.coach.value(obs))}


class AutopilotExpert:
    """The rule-based privileged autopilot (``agents.autopilot``); reads the world, not the observation."""

    name = "autopilot"
    obs_keys: Tuple[str, ...] = ()

    def __init__(self, **autopilot_kwargs: Any):
        self._kwargs = autopilot_kwargs
        self._by_env: Dict[int, Any] = {}

    def label(self, env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        from agents.autopilot import Autopilot

        pilot = self._by_env.get(id(env))
        if pilot is None or pilot.env is not env:
            pilot = self._by_env[id(env)] = Autopilot(env, **self._kwargs)
        return np.asarray(pilot.act(obs), np.float32)


def make_expert(kind: str = "auto", coach_path: Optional[str] = None, *, log: Callable[[str], None] = print) -> Expert:
    """``auto``: the coach file (``coach_path`` or agents/coach/checkpoints/coach.zip) if it exists, else the
    autopilot (with a note); ``coach``: that file, or FileNotFoundError; ``autopilot``: the autopilot."""
    if kind not in EXPERT_CHOICES:
        raise ValueError(f"expert={kind!r}; valid: {list(EXPERT_CHOICES)}")
    if kind == "autopilot":
        return AutopilotExpert()
    from agents.coach.coach import DEFAULT_COACH_PATH, load_coach

    path = Path(coach_path) if coach_path else DEFAULT_COACH_PATH
    if kind == "auto" and not path.is_file():
        log(f"note: no coach file at {path}; the autopilot is the DAgger expert instead")
        return AutopilotExpert()
    return CoachExpert(load_coach(path))


# ------------------------------------------------------------------------------------------ beta, disagree

@dataclass(frozen=True)
class ConstantBeta:
    """The expert drives each step of DAgger round r >= 1 with probability ``beta`` (0: the agent always drives)."""

    beta: float = 0.0

    def __call__(self, round_index: int) -> float:
        return 1.0 if round_index == 0 else float(self.beta)


@dataclass(frozen=True)
class LinearBeta:
    """beta_r = max(0, 1 - r / rampdown_rounds), as imitation's LinearBetaSchedule."""

    rampdown_rounds: int

    def __call__(self, round_index: int) -> float:
        if self.rampdown_rounds <= 0:
            return 1.0 if round_index == 0 else 0.0
        return float(min(1.0, max(0.0, 1.0 - round_index / self.rampdown_rounds)))


def disagreement_mask(agent_actions: np.ndarray, expert_actions: np.ndarray, *, acc_threshold: float = 0.2,
                      steer_threshold: Optional[float] = 0.1) -> np.ndarray:
    """True where the frame is "critical": |acc_a - acc_e| > acc_threshold or |steer_a - steer_e| > steer_threshold.

    Arrays (..., 2) = (acc, steer); returns (...) bool.
    """
    a, e = np.asarray(agent_actions, np.float64), np.asarray(expert_actions, np.float64)
    mask = np.abs(a[..., 0] - e[..., 0]) > acc_threshold
    if steer_threshold is not None:
        mask |= np.abs(a[..., 1] - e[..., 1]) > steer_threshold
    return mask


# ---------------------------------------------------------------------------------------------- options

@dataclass(frozen=True)
class DaggerOptions:
    """Data collection of the DAgger rounds (training is ``TrainOptions``, the network ``CILRSConfig``)."""

    rounds: int = 5  # DAgger rounds after the demonstrations (paper: 5, i.e. agents 0..5)
    demo_frames: int = 100_000  # round 0: frames the expert drives (all kept)
    dagger_steps: int = 100_000  # round r >= 1: steps the agent drives per round (only disagreements kept)
    max_episode_steps: Optional[int] = None  # cap per episode [steps at 10 Hz] (None: the route's end/timeout)
    acc_threshold: float = 0.2  # disagreement if |acc_agent - acc_expert| exceeds this (Roach)
    steer_threshold: Optional[float] = 0.1  # ... or if |steer_agent - steer_expert| exceeds this (None: acc only)
    retrain: str = "scratch"  # scratch: each round trains a fresh agent (paper); finetune: from the last agent
    traffic: str = DEFAULT_CONFIG["traffic"]  # traffic density of the collection episodes (the benchmark's)
    env_mode: str = "eval"  # eval: Leaderboard terminations; train: Roach's (collision, red light, deviation end it)
    store_size: Optional[Tuple[int, int]] = None  # (h, w) [px] frames are stored at (None: full camera size)
    seed: int = 0  # episode e of round r draws its route and reset seed from default_rng([seed, r, e])

    def __post_init__(self):
        if self.retrain not in RETRAIN_CHOICES:
            raise ValueError(f"retrain={self.retrain!r}; valid: {list(RETRAIN_CHOICES)}")
        if self.rounds < 0 or self.demo_frames < 1 or self.dagger_steps < 1:
            raise ValueError("rounds >= 0, demo_frames >= 1 and dagger_steps >= 1 are required")
        if self.store_size is not None:
            object.__setattr__(self, "store_size", tuple(int(v) for v in self.store_size))


def default_env_fn(options: DaggerOptions, obs_keys: Sequence[str]) -> Callable[[], Any]:
    """LeaderboardLite-v0 on the TRAIN split (train towns, routes and weathers) with the keys agent + expert read."""

    def make():
        import gymnasium as gym

        import carlalite_env  # noqa: F401  (registers the id)

        return gym.make("LeaderboardLite-v0", split="train", traffic=options.traffic, mode=options.env_mode,
                        obs_keys=list(obs_keys))

    return make


# ------------------------------------------------------------------------------------------------ trainer

class DaggerTrainer:
    """Runs (and resumes) rounds 0..options.rounds in ``out_dir``. Keyword-only, composed from its parts:

    model_config: the CILRS network of every round's agent; train_options: its supervised training;
    options: collection; expert: see module docstring; beta_schedule: round -> P(expert drives a step);
    env_fn: () -> env (default: LeaderboardLite-v0, train split); routes: route ids to draw from (default:
    every train route); log: where progress lines go.
    demos: a data folder whose complete round_00 is this run's round 0 instead of collecting one (the study
    shares one set of demonstrations between methods: a controlled comparison). frame_cap: at most this many
    of a round r >= 1's kept frames enter training, a subsample drawn from default_rng([seed, r]) (Roach adds
    about 20 % of the initial data per round); dagger_log.csv records frames_kept and frames_used.
    check_conditions: refuse test routes/towns/weathers (agents/cilrs/conditions.py) at construction, at every
    collection reset and before fitting.
    """

    def __init__(self, *, out_dir: str | os.PathLike, model_config: CILRSConfig, train_options: TrainOptions,
                 options: DaggerOptions, expert: Expert, beta_schedule: Callable[[int], float] = ConstantBeta(0.0),
                 env_fn: Optional[Callable[[], Any]] = None, routes: Optional[Sequence[str]] = None,
                 demos: Optional[str | os.PathLike] = None, frame_cap: Optional[int] = None,
                 check_conditions: bool = False, log: Callable[[str], None] = print):
        if frame_cap is not None and frame_cap < 1:
            raise ValueError(f"frame_cap must be >= 1 (or None: no cap), got {frame_cap}")
        self.demos = Path(demos) if demos is not None else None
        self.frame_cap = frame_cap
        self.out = Path(out_dir)
        self.model_config, self.train_options, self.options = model_config, train_options, options
        self.expert, self.beta_schedule, self.log = expert, beta_schedule, log
        self.obs_keys = tuple(dict.fromkeys((*AGENT_OBS_KEYS, *getattr(expert, "obs_keys", ()))))
        self.env_fn = env_fn or default_env_fn(options, self.obs_keys)
        if routes is None:
            import carlalite_env

            routes = carlalite_env.list_routes("train")
        self.routes = list(routes)
        self.check_conditions = check_conditions
        if check_conditions:  # agents/cilrs/conditions.py: refuse test towns/routes/weathers before driving
            check_training_conditions(stage="DAgger collection", routes=self.routes)
        self._env = None
        self.data_dir = self.out / "data"

    # -------------------------------------------------------------------------------------------- paths
    def agent_path(self, round_index: int) -> Path:
        return self.out / "agents" / f"round_{round_index:02d}" / AGENT_NAME

    @property
    def env(self):
        if self._env is None:
            self._env = self.env_fn()
            if self.check_conditions:
                self._env = TrainConditionsGuard(self._env, stage="DAgger collection")
        return self._env

    # ---------------------------------------------------------------------------------------------- run
    def run(self) -> List[Path]:
        """All rounds; returns the agent files of rounds 0..rounds."""
        self._check_options()
        paths = []
        try:
            for r in range(self.options.rounds + 1):
                paths.append(self.run_round(r))
        finally:
            if self._env is not None:
                self._env.close()
                self._env = None
        return paths

    def round_data_dir(self, r: int) -> Path:
        """The data folder holding round r (round 0 of shared demonstrations lives in ``demos``)."""
        return self.demos if (r == 0 and self.demos is not None) else self.data_dir

    def round_shards(self, r: int) -> List[Path]:
        return list_shards(round_dir(self.round_data_dir(r), r))

    def training_selection(self, r: int) -> Tuple[List[Path], np.ndarray, List[int]]:
        """Shards of rounds 0..r, the frame indices (into FrameDataset(shards)) that train agent_r, and the
        frames used per round (all of round 0; at most ``frame_cap`` of each later round)."""
        shards, index, used, offset = [], [], [], 0
        for k in range(r + 1):
            ks = self.round_shards(k)
            n = sum(int(read_shard_meta(s)["frames"]) for s in ks)
            take = np.arange(n)
            if k > 0 and self.frame_cap is not None and n > self.frame_cap:
                take = np.sort(np.random.default_rng([self.options.seed, k]).choice(n, self.frame_cap, replace=False))
            shards += ks
            index.append(offset + take)
            used.append(len(take))
            offset += n
        return shards, np.concatenate(index).astype(np.int64), used

    def train_round(self, r: int, *, shards: List[Path], index: np.ndarray, agent_file: Path,
                    meta: Dict[str, Any]) -> List[Dict[str, float]]:
        """Fit agent_r on the selected frames (a subclass may fit otherwise: agents/cilrs/frozen.py)."""
        if self.check_conditions:
            check_training_shards(shards, stage="fit")
        dataset = FrameSubset(FrameDataset(shards), index)
        if self.options.retrain == "finetune" and r > 0:
            model = load_cilrs(self.agent_path(r - 1))
        else:
            model = CILRS(self.model_config)
        return train_cilrs(model=model, dataset=dataset, options=self.train_options, out_dir=agent_file.parent,
                           log=self.log, keep_state=False, meta=meta)

    def run_round(self, r: int) -> Path:
        agent_file = self.agent_path(r)
        summary = round_summary(self.round_data_dir(r), r)
        if agent_file.is_file() and summary is not None:
            self.log(f"round {r}: done already ({summary['frames_kept']} frames kept) -> {agent_file}")
            return agent_file
        beta = 1.0 if r == 0 else float(self.beta_schedule(r))
        t0 = time.time()
        if summary is None:
            if r == 0 and self.demos is not None:
                raise FileNotFoundError(f"the shared demonstrations {round_dir(self.demos, 0)} are not complete "
                                        f"(no {round_dir(self.demos, 0) / 'COMPLETE.json'}); collect them first")
            summary = self.collect_round(r, beta=beta)
        collect_s = time.time() - t0
        t1 = time.time()
        shards, index, used = self.training_selection(r)
        self.log(f"round {r}: training on {len(index)} frames (rounds 0..{r}: {used})")
        torch.manual_seed(self.train_options.seed + 1000 * r)
        history = self.train_round(r, shards=shards, index=index, agent_file=agent_file,
                                   meta={"round": r, "frames": len(index), "frames_per_round": used,
                                         "expert": self.expert.name, "collection": summary})
        last = history[-1]
        self._append_log({"round": r, "beta": beta, "episodes": summary["episodes"],
                          "visited_steps": summary["visited_steps"], "frames_kept": summary["frames_kept"],
                          "frames_used": used[-1],
                          "expert_steps": summary["expert_steps"], "train_frames": len(index),
                          "loss": round(last["loss"], 5), "action_l1": round(last["action_l1"], 5),
                          "speed_l1": round(last["speed_l1"], 5), "collect_s": round(collect_s, 1),
                          "train_s": round(time.time() - t1, 1)})
        self.log(f"round {r}: agent -> {agent_file}")
        return agent_file

    # ------------------------------------------------------------------------------------------ collect
    def collect_round(self, r: int, *, beta: float) -> Dict[str, Any]:
        """Drive round r's episodes until its step budget is met; one shard per episode; mark it complete."""
        opts = self.options
        budget = opts.demo_frames if r == 0 else opts.dagger_steps
        agent = None if r == 0 else load_cilrs(self.agent_path(r - 1))
        clean_partial(round_dir(self.data_dir, r))
        done = {p.name: read_shard_meta(p) for p in list_shards(round_dir(self.data_dir, r))}
        visited = kept = expert_steps = episodes = 0
        t0 = time.time()
        ep = 0
        while visited < budget:
            shard = shard_dir(self.data_dir, r, ep)
            if shard.name in done:
                meta = done[shard.name]
            else:
                cap = budget - visited
                if opts.max_episode_steps is not None:
                    cap = min(cap, opts.max_episode_steps)
                meta = self._episode(r, ep, agent=agent, beta=beta, max_steps=cap, shard=shard)
                self.log(f"round {r} ep {ep}: {meta['route']} {meta['weather']}: {meta['visited_steps']} steps, "
                         f"kept {meta['frames']} ({meta['termination']}, RC {meta['route_completion']:.1f}), "
                         f"{meta['steps_per_s']:.0f} steps/s")
            visited += meta["visited_steps"]
            kept += meta["frames"]
            expert_steps += meta["expert_steps"]
            episodes += 1
            ep += 1
        summary = {"round": r, "beta": beta, "episodes": episodes, "visited_steps": visited, "frames_kept": kept,
                   "expert_steps": expert_steps, "expert": self.expert.name, "seconds": round(time.time() - t0, 1)}
        mark_round_complete(self.data_dir, r, summary)
        self.log(f"round {r}: collected {visited} steps in {episodes} episodes, kept {kept} frames "
                 f"({100.0 * kept / max(visited, 1):.1f} %), beta {beta:.2f}")
        return summary

    def _episode(self, r: int, ep: int, *, agent: Optional[CILRS], beta: float, max_steps: int,
                 shard: Path) -> Dict[str, Any]:
        opts = self.options
        rng = np.random.default_rng([opts.seed, r, ep])
        route = self.routes[int(rng.integers(len(self.routes)))]
        reset_seed = int(rng.integers(2**31 - 1))
        env = self.env
        obs, info = env.reset(seed=reset_seed, options={"route": route})
        distill = getattr(self.expert, "distill_targets", None)
        frames: List[Dict[str, Any]] = []
        steps = expert_steps = noisy_steps = 0
        t0 = time.perf_counter()
        term = trunc = False
        while steps < max_steps:
            expert_action = np.asarray(self.expert.label(env, obs), np.float32)
            if agent is None:
                agent_action, keep, drive = np.full(2, np.nan, np.float32), True, expert_action
                expert_steps += 1
            else:
                agent_action = agent.predict({k: obs[k] for k in AGENT_OBS_KEYS})[0]
                keep = bool(disagreement_mask(agent_action, expert_action, acc_threshold=opts.acc_threshold,
                                              steer_threshold=opts.steer_threshold))
                expert_drives = beta > 0 and rng.random() < beta
                expert_steps += int(expert_drives)
                drive = expert_action if expert_drives else agent_action
            if keep:
                frame = {"camera": self._store_camera(obs["camera"]), "speed": float(np.asarray(obs["speed"]).reshape(-1)[0]),
                         "command": int(obs["command"]), "action": np.clip(expert_action, -1.0, 1.0),
                         "agent_action": agent_action}
                if distill is not None:
                    frame.update(distill(obs))
                frames.append(frame)
            obs, _, term, trunc, info = env.step(drive)
            noisy_steps += int(bool(info.get("recovery_noise", False)))  # agents/cilrs/recovery.py perturbed it
            steps += 1
            if term or trunc:
                break
        camera_shape = opts.store_size + (3,) if opts.store_size else tuple(np.asarray(obs["camera"]).shape)
        record = FrameRecord.from_frames(frames, camera_shape)
        m = info.get("metrics", {})
        meta = {"round": r, "episode": ep, "route": route, "weather": info.get("weather"), "reset_seed": reset_seed,
                "visited_steps": steps, "expert_steps": expert_steps, "noisy_steps": noisy_steps, "beta": beta,
                "termination": info.get("termination") if (term or trunc) else "step_budget",
                "route_completion": float(m.get("route_completion", float("nan"))),
                "steps_per_s": steps / max(time.perf_counter() - t0, 1e-9)}
        write_shard(record, shard, meta=meta)
        return {**meta, "frames": len(record)}

    def _store_camera(self, camera: np.ndarray) -> np.ndarray:
        if self.options.store_size is None:
            return np.array(camera, np.uint8, copy=True)
        x = resize_frames(torch.as_tensor(np.ascontiguousarray(camera))[None], self.options.store_size)
        return (x[0].permute(1, 2, 0) * 255.0).round().clamp(0, 255).to(torch.uint8).numpy()

    # ------------------------------------------------------------------------------------------ options
    def _check_options(self) -> None:
        """options.json is written by the first run; a resume must use the same options (``rounds`` may grow)."""
        current = {"dagger": asdict(self.options), "train": asdict(self.train_options),
                   "model": asdict(self.model_config), "expert": self.expert.name}
        current = json.loads(json.dumps(current))  # tuples -> lists, as read back
        path = self.out / "options.json"
        if path.is_file():
            saved = json.loads(path.read_text())
            # a field added to an options class since that run started counts as its default value then
            for section, cls in (("dagger", DaggerOptions), ("train", TrainOptions), ("model", CILRSConfig)):
                saved[section] = {**json.loads(json.dumps(asdict(cls()))), **saved.get(section, {})}
            a = {**saved, "dagger": {**saved["dagger"], "rounds": None}}
            b = {**current, "dagger": {**current["dagger"], "rounds": None}}
            if a != b:
                diff = _diff(a, b)
                raise ValueError(f"{self.out} was started with other options ({diff}); resume with the same "
                                 f"options or use another out folder")
            if saved["dagger"]["rounds"] != current["dagger"]["rounds"]:
                write_json(path, current)
        else:
            write_json(path, current)

    def _append_log(self, row: Dict[str, Any]) -> None:
        path = self.out / "dagger_log.csv"
        rows = []
        if path.is_file():
            with open(path, newline="") as f:
                rows = [x for x in csv.DictReader(f) if int(x["round"]) != row["round"]]
        rows.append(row)
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            w.writeheader()
            w.writerows(rows)


def _diff(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> str:
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, Mapping) and isinstance(y, Mapping):
            d = _diff(x, y, f"{prefix}{k}.")
            if d:
                out.append(d)
        elif x != y:
            out.append(f"{prefix}{k}: {x!r} then, {y!r} now")
    return "; ".join(out)
