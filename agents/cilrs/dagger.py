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

Experts (agents/cilrs/experts.py): any object with ``label(env, obs) -> action``; ``make_expert("auto")`` takes
the coach file when it exists, else the autopilot; a coach's ``distill_targets`` are stored with every kept
frame. The agent only ever sees ``camera``, ``speed`` and ``command``.

Collection (agents/cilrs/collect.py): each round is one ``collect`` call on the round's jobs (episode e draws its
route and reset seed from (seed, r, e)) until the round's step budget is driven; beta mixing (Ross et al. 2011: a
schedule is a callable round -> probability that the expert drives a step, ``ConstantBeta``, ``LinearBeta``;
round 0 is always the expert's) and the disagreement rule live there. ``n_envs`` episodes run in lockstep (1: one
at a time). ``collect_round`` and ``collect_demonstrations`` are public: the study collects its shared
demonstrations through them.

Layout and resume: OUT/options.json, OUT/data/round_RR/ep_EEEEE (see agents/cilrs/data.py),
OUT/agents/round_RR/{train_state.pt (until agent.pt is written), train_log.csv, agent.pt}, OUT/dagger_log.csv. A killed run re-run with
the same options skips every finished shard, round and epoch: a round's collection resumes at its first
unwritten episode (episode e of round r always uses the seed and route drawn from (seed, r, e)); training
resumes at its first unfinished epoch; a round whose agent.pt exists is done.
"""
from __future__ import annotations

import csv
import functools
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from agents.cilrs.collect import ConstantBeta, LinearBeta, collect, disagreement_mask, iter_jobs
from agents.cilrs.conditions import TrainConditionsGuard, check_training_conditions, check_training_shards
from agents.cilrs.data import FrameDataset, FrameSubset, list_shards, mark_round_complete, read_shard_meta, round_dir, round_summary
from agents.cilrs.experts import EXPERT_CHOICES, AutopilotExpert, CoachExpert, Expert, make_expert
from agents.cilrs.model import CILRS, OBS_KEYS as AGENT_OBS_KEYS, CILRSConfig, image_size_for, load_cilrs
from agents.cilrs.train import AGENT_NAME, TrainOptions, train_cilrs
from carlalite_env.atomic import atomic_path, write_json
from carlalite_env.config import DEFAULT_CONFIG

# the experts, beta schedules and disagreement rule live with the experts and the collector; importable from here
__all__ = ["DaggerOptions", "DaggerTrainer", "default_env_fn", "RETRAIN_CHOICES", "EXPERT_CHOICES", "Expert",
           "CoachExpert", "AutopilotExpert", "make_expert", "ConstantBeta", "LinearBeta", "disagreement_mask"]

RETRAIN_CHOICES = ("scratch", "finetune")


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
    store_size: Optional[Tuple[int, int]] = None  # (h, w) [px] frames are stored at, or an int shorter side
    # (image_size_for of the env's default camera); None: the full camera size
    seed: int = 0  # episode e of round r draws its route and reset seed from default_rng([seed, r, e])
    demo_cover: bool = False  # round 0: episode e drives train route e % n, the whole route (max_episode_steps
    # applies to rounds >= 1 only); False: routes drawn at random, capped as every round
    random_share: float = 0.0  # every round: about this share of the episodes drive a fresh route of the train
    # towns (route "random", collect.iter_jobs) instead of a benchmark route; the rest as demo_cover says
    demo_noise: bool = False  # round 0: recovery noise in the executed steering, clean labels (agents/cilrs/recovery.py,
    # RecoveryNoise's defaults: CIL's triangular bursts on ~17 % of the steps)
    dagger_noise_peak: Optional[Tuple[float, float]] = None  # rounds >= 1: recovery noise bursts with this peak
    # |steer offset| on the AGENT's executed steering (None: none). A frame is kept and labelled by the agent's and the
    # expert's clean actions, so the round holds states further off the agent's own path with the expert's way back
    # (docs/cilrs.md, "Noise in the agent's rounds")

    def __post_init__(self):
        if self.retrain not in RETRAIN_CHOICES:
            raise ValueError(f"retrain={self.retrain!r}; valid: {list(RETRAIN_CHOICES)}")
        if self.rounds < 0 or self.demo_frames < 1 or self.dagger_steps < 1:
            raise ValueError("rounds >= 0, demo_frames >= 1 and dagger_steps >= 1 are required")
        if not 0.0 <= self.random_share <= 1.0:
            raise ValueError(f"random_share={self.random_share}; valid: a share in [0, 1]")
        if self.store_size is not None:
            object.__setattr__(self, "store_size", image_size_for(self.store_size))
        if self.dagger_noise_peak is not None:  # checked by RecoveryNoise; kept a tuple
            object.__setattr__(self, "dagger_noise_peak", self.recovery_noise(1).steer_peak)

    def recovery_noise(self, round_index: int):
        """The recovery noise of round ``round_index``'s episodes (agents/cilrs/recovery.py), or None: round 0's is
        RecoveryNoise's defaults when demo_noise, a later round's has the peak dagger_noise_peak."""
        from agents.cilrs.recovery import RecoveryNoise

        if round_index == 0:
            return RecoveryNoise(seed=self.seed) if self.demo_noise else None
        if self.dagger_noise_peak is None:
            return None
        return RecoveryNoise(steer_peak=tuple(self.dagger_noise_peak), seed=self.seed)


def default_env_fn(options: DaggerOptions, obs_keys: Sequence[str], *, round_index: int = 1) -> Callable[[], Any]:
    """LeaderboardLite-v0 on the TRAIN split (train towns, routes and weathers) with the keys agent + expert read,
    wrapped in the round's recovery noise when it has one (``DaggerOptions.recovery_noise``)."""
    noise = options.recovery_noise(round_index)

    def make():
        import gymnasium as gym

        import carlalite_env  # noqa: F401  (registers the id)

        env = gym.make("LeaderboardLite-v0", split="train", traffic=options.traffic, mode=options.env_mode,
                       obs_keys=list(obs_keys))
        if noise is not None:
            from agents.cilrs.recovery import RecoveryNoiseWrapper

            env = RecoveryNoiseWrapper(env, noise=noise)
        return env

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
    brake_share: at most this share (0 < brake_share < 1) of a round r >= 1's frames that train carry a braking
    label (acc < 0); the braking frames beyond it are left out, a subsample from default_rng([seed, r, 1]), before
    frame_cap applies. An agent's own drive is mostly "it goes where the expert brakes": without the limit those
    frames teach a retrained agent to brake where it should go (docs/cilrs.md, "DAgger rounds").
    finetune_options: the training of a round r >= 1 when ``options.retrain == "finetune"`` (it starts from
    agent_{r-1}: fewer epochs at a lower learning rate than from scratch); default ``train_options``.
    check_conditions: refuse test routes/towns/weathers (agents/cilrs/conditions.py) at construction, at every
    collection reset and before fitting. n_envs: collection episodes stepped in lockstep (1: one at a time, the
    episodes a sequential loop drives; more: faster, and the round's last episodes end at other lengths).
    """

    def __init__(self, *, out_dir: str | os.PathLike, model_config: CILRSConfig, train_options: TrainOptions,
                 options: DaggerOptions, expert: Expert, beta_schedule: Callable[[int], float] = ConstantBeta(0.0),
                 env_fn: Optional[Callable[[], Any]] = None, routes: Optional[Sequence[str]] = None,
                 demos: Optional[str | os.PathLike] = None, frame_cap: Optional[int] = None,
                 brake_share: Optional[float] = None, finetune_options: Optional[TrainOptions] = None,
                 check_conditions: bool = False, n_envs: int = 1, log: Callable[[str], None] = print):
        if frame_cap is not None and frame_cap < 1:
            raise ValueError(f"frame_cap must be >= 1 (or None: no cap), got {frame_cap}")
        if brake_share is not None and not 0.0 < brake_share < 1.0:
            raise ValueError(f"brake_share must lie in (0, 1) (or None: no limit), got {brake_share}")
        self.brake_share = brake_share
        self.finetune_options = finetune_options or train_options
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        self.n_envs = n_envs
        self.demos = Path(demos) if demos is not None else None
        self.frame_cap = frame_cap
        self.out = Path(out_dir)
        self.model_config, self.train_options, self.options = model_config, train_options, options
        self.expert, self.beta_schedule, self.log = expert, beta_schedule, log
        self.obs_keys = tuple(dict.fromkeys((*AGENT_OBS_KEYS, *getattr(expert, "obs_keys", ()))))
        # each with its round's recovery noise, if any (a given env_fn is used as it is)
        self.env_fn = env_fn or default_env_fn(options, self.obs_keys, round_index=1)
        self.demo_env_fn = env_fn or default_env_fn(options, self.obs_keys, round_index=0)
        if routes is None:
            import carlalite_env

            routes = carlalite_env.list_routes("train")
        self.routes = list(routes)
        self.check_conditions = check_conditions
        if check_conditions:  # agents/cilrs/conditions.py: refuse test towns/routes/weathers before driving
            check_training_conditions(stage="DAgger collection", routes=self.routes)
        self.data_dir = self.out / "data"

    # -------------------------------------------------------------------------------------------- paths
    def agent_path(self, round_index: int) -> Path:
        return self.out / "agents" / f"round_{round_index:02d}" / AGENT_NAME

    def make_env(self, round_index: int = 1):
        """One collection env of round ``round_index`` (``env_fn``'s; round 0: ``demo_env_fn``'s), guarded against
        test conditions when ``check_conditions``."""
        env = (self.demo_env_fn if round_index == 0 else self.env_fn)()
        return TrainConditionsGuard(env, stage="DAgger collection") if self.check_conditions else env

    # ---------------------------------------------------------------------------------------------- run
    def run(self) -> List[Path]:
        """All rounds; returns the agent files of rounds 0..rounds."""
        self.check_options()
        return [self.run_round(r) for r in range(self.options.rounds + 1)]

    def round_data_dir(self, r: int) -> Path:
        """The data folder holding round r (round 0 of shared demonstrations lives in ``demos``)."""
        return self.demos if (r == 0 and self.demos is not None) else self.data_dir

    def round_shards(self, r: int) -> List[Path]:
        return list_shards(round_dir(self.round_data_dir(r), r))

    def training_selection(self, r: int) -> Tuple[List[Path], np.ndarray, List[int]]:
        """Shards of rounds 0..r, the frame indices (into FrameDataset(shards)) that train agent_r, and the
        frames used per round (all of round 0; of each later round, at most ``brake_share`` braking, then at most
        ``frame_cap``)."""
        shards, index, used, offset = [], [], [], 0
        for k in range(r + 1):
            ks = self.round_shards(k)
            n = sum(int(read_shard_meta(s)["frames"]) for s in ks)
            take = np.arange(n)
            if k > 0 and self.brake_share is not None:
                take = self.limit_braking(ks, take, k)
            if k > 0 and self.frame_cap is not None and len(take) > self.frame_cap:
                take = np.sort(np.random.default_rng([self.options.seed, k]).choice(take, self.frame_cap,
                                                                                    replace=False))
            shards += ks
            index.append(offset + take)
            used.append(len(take))
            offset += n
        return shards, np.concatenate(index).astype(np.int64), used

    def limit_braking(self, shards: Sequence[Path], take: np.ndarray, k: int) -> np.ndarray:
        """``take`` (frame indices into round k's ``shards``) with its braking frames (label acc < 0) cut down to
        ``brake_share`` of the result; every other frame stays."""
        acc = np.concatenate([np.load(Path(s) / "action.npy", mmap_mode="r")[:, 0] for s in shards]
                             or [np.zeros(0, np.float32)])
        braking = acc[take] < 0
        go, brake = take[~braking], take[braking]
        most = int(self.brake_share / (1.0 - self.brake_share) * len(go))  # brake / (brake + go) <= brake_share
        if len(brake) > most:
            brake = np.random.default_rng([self.options.seed, k, 1]).choice(brake, most, replace=False)
        return np.sort(np.concatenate([go, brake]))

    def training_options(self, r: int) -> TrainOptions:
        """The supervised training of agent_r: ``finetune_options`` when it starts from agent_{r-1}."""
        return self.finetune_options if (self.options.retrain == "finetune" and r > 0) else self.train_options

    def start_model(self, r: int) -> CILRS:
        """What agent_r's training starts from: agent_{r-1} when fine-tuning a round r >= 1, else a fresh CILRS."""
        if self.options.retrain == "finetune" and r > 0:
            return load_cilrs(self.agent_path(r - 1))
        return CILRS(self.model_config)

    def train_round(self, r: int, *, shards: List[Path], index: np.ndarray, agent_file: Path,
                    meta: Dict[str, Any]) -> List[Dict[str, float]]:
        """Fit agent_r on the selected frames (a subclass may fit otherwise: agents/cilrs/frozen.py)."""
        if self.check_conditions:
            check_training_shards(shards, stage="fit")
        dataset = FrameSubset(FrameDataset(shards), index)
        return train_cilrs(model=self.start_model(r), dataset=dataset, options=self.training_options(r), out_dir=agent_file.parent,
                           log=self.log, keep_state=False, meta=meta)

    def run_round(self, r: int) -> Path:
        agent_file = self.agent_path(r)
        summary = round_summary(self.round_data_dir(r), r)
        if agent_file.is_file() and summary is not None:
            self.log(f"round {r}: done already ({summary['frames_kept']} frames kept) -> {agent_file}")
            return agent_file
        beta = self.beta(r)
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
        torch.manual_seed(self.training_options(r).seed + 1000 * r)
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
    def beta(self, r: int) -> float:
        """P(the expert drives a step) in round r: 1 in round 0, the schedule's after."""
        return 1.0 if r == 0 else float(self.beta_schedule(r))

    def collect_round(self, r: int, *, beta: Optional[float] = None, agent: Any = None) -> Dict[str, Any]:
        """Drive round r's episodes (agents/cilrs/collect.py) until its step budget (``demo_frames`` in round 0,
        ``dagger_steps`` after) is met, one shard per episode, skipping the shards written before; mark the round
        complete and return its summary. ``beta``: default the schedule's; ``agent``: the driver of a round r >= 1
        (default: agent_{r-1}, read from its file)."""
        opts = self.options
        beta = self.beta(r) if beta is None else float(beta)
        if r > 0 and agent is None:
            agent = load_cilrs(self.agent_path(r - 1))
        t0 = time.time()
        cover = r == 0 and opts.demo_cover
        jobs = iter_jobs(self.routes, seed=opts.seed, round_index=r, max_steps=None if cover else opts.max_episode_steps,
                         cover=cover, random_share=opts.random_share)
        metas = collect(jobs, data_dir=self.data_dir, round_index=r, expert=self.expert,
                        env_fn=functools.partial(self.make_env, r),
                        agent=None if r == 0 else agent, beta=beta, keep="all" if r == 0 else "disagree",
                        acc_threshold=opts.acc_threshold, steer_threshold=opts.steer_threshold, n_envs=self.n_envs,
                        store_size=opts.store_size, log=self.log, distill=True,
                        step_budget=opts.demo_frames if r == 0 else opts.dagger_steps)
        visited = sum(int(m["visited_steps"]) for m in metas)
        kept = sum(int(m["frames"]) for m in metas)
        summary = {"round": r, "beta": beta, "episodes": len(metas), "visited_steps": visited, "frames_kept": kept,
                   "expert_steps": sum(int(m["expert_steps"]) for m in metas), "expert": self.expert.name,
                   "seconds": round(time.time() - t0, 1)}
        mark_round_complete(self.data_dir, r, summary)
        self.log(f"round {r}: collected {visited} steps in {len(metas)} episodes, kept {kept} frames "
                 f"({100.0 * kept / max(visited, 1):.1f} %), beta {beta:.2f}")
        return summary

    def collect_demonstrations(self) -> Dict[str, Any]:
        """Round 0 alone (the expert drives, every frame kept), as a set of demonstrations other runs share
        (``demos``): checks options.json, collects unless the round is complete; returns its summary."""
        self.check_options()
        return round_summary(self.data_dir, 0) or self.collect_round(0)

    # ------------------------------------------------------------------------------------------ options
    def check_options(self) -> None:
        """options.json is written by the first run; a resume must use the same options (``rounds`` may grow)."""
        current = {"dagger": asdict(self.options), "train": asdict(self.train_options),
                   "model": asdict(self.model_config), "expert": self.expert.name,
                   "selection": {"frame_cap": self.frame_cap, "brake_share": self.brake_share},
                   "finetune": asdict(self.finetune_options) if self.options.retrain == "finetune" else None}
        current = json.loads(json.dumps(current))  # tuples -> lists, as read back
        path = self.out / "options.json"
        if path.is_file():
            saved = json.loads(path.read_text())
            for section in ("selection", "finetune"):  # not recorded by runs started before these existed
                saved.setdefault(section, current[section])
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
