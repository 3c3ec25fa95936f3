"""Behaviour cloning of the coach from the privileged autopilot (DART-style demonstrations), and DAgger rounds.

A departure from Roach, which is RL-only (10M PPO steps, ~3.4 GPU-days): on a shared 2-core CPU, plain PPO
from scratch runs at ~30-40 env steps/s, i.e. ~100-150k steps/hour, far too few to learn to drive. So the
coach is cloned from ``agents/autopilot.py`` (the rule-based privileged expert) and improved by DAgger rounds
in which the coach drives and the autopilot labels. The shipped ``agents/coach/checkpoints/coach.zip`` is such
a clone and holds no PPO update: PPO fine-tunes of clones (``agents/coach/train.py --init-from``) lowered the
driving score or brought back waiting (``docs/history/coach.md`` §2; the recipe: ``agents/coach/checkpoints/README.md``).

    python -m agents.coach.bc collect --out runs/coach_bc        # demos on the TRAIN split, 2 workers
    python -m agents.coach.bc fit --out runs/coach_bc            # -> runs/coach_bc/bc_coach.zip + bc_log.csv
    # DAgger round: the coach drives, the autopilot labels; then continue the fit on all shards
    python -m agents.coach.bc collect --out runs/coach_bc --seed 9000 --driver runs/coach_bc/bc_coach.zip
    python -m agents.coach.bc fit --out runs/coach_bc --init-from runs/coach_bc/bc_coach.zip

Demonstrations (DART, Laskey et al. 2017): the env executes the autopilot's action plus Gaussian noise, the
label is the clean autopilot action at the visited state, so the data holds the expert's recoveries from the
small drifts the noise causes. Each episode is one shard in ``OUT/data/`` (the format and its reader:
``agents/coach/demos.py``); ``collect`` skips shards already there (resumable).

Fit: the policy's actor maximises the Beta log-likelihood of the label (clipped to [-0.98, 0.98], where the
unimodal Beta's density stays finite) plus ``mode_coef`` x MSE between the Beta mode (the deterministic
action) and the label; the value head is regressed on the discounted returns from *detached* features, so
the critic PPO starts with is sensible without its large regression gradients reshaping the actor's features.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch as th
from gymnasium import spaces

from agents.coach.coach_file import save_coach_file
from agents.coach.demos import BRAKE_LABEL, START_LABEL, STOPPED_MPS, DemoDataset, Demonstration, write_shard
from agents.coach.policy import BEV_KEY, MEASUREMENTS_KEY, CoachPolicy
from carlalite_env.config import DEFAULT_CONFIG
from carlalite_env.sensors import bev as bev_channels

DEMO_ENV_KWARGS = dict(split="train", traffic="busy", mode="eval", obs_keys=["bev", "measurements", "speed", "command"])
# Hazard frames (bc_losses' hazard_weight): a walker or vehicle of BEV channel 7 / 3 (now) on the route (channel 1)
# within HAZARD_AHEAD_M ahead of the ego, while moving. ~3 % of the autopilot's frames; a cloned coach drives on
# through most of them (it brakes in 24 % of the frames where a walker stands on its route and the label brakes).
HAZARD_AHEAD_M = 15.0
HAZARD_CHANNELS = {"vehicles": bev_channels.VEHICLES.start, "walkers": bev_channels.WALKERS.start}  # age 0 (now)
LABEL_CLIP = 0.98  # Beta targets inside (-1, 1): its log-density is -inf at the box's ends


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma G_{t+1}, G_T = 0 (a route's end is terminal; a rare timeout is treated alike)."""
    out = np.zeros(len(rewards), np.float64)
    g = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out.astype(np.float32)


# --------------------------------------------------------------------------------------------- collect

@dataclass
class CollectOptions:
    """Options of ``collect`` (``python -m agents.coach.bc collect --help``)."""

    out: str = "runs/coach_bc"  # run folder; shards go to OUT/data/
    episodes_per_route: int = 1  # demo episodes per train route (50 routes, ~1600 frames each at busy traffic)
    max_frames: int = 90_000  # stop scheduling episodes once this many frames are expected (~138 KB each)
    noise_std: float = 0.1  # DART: std of the Gaussian noise added to the executed (acc, steer); labels stay clean
    noise_corr: float = 0.0  # AR(1) coefficient of that noise per 0.1 s step (0: i.i.d.; 0.9: ~1 s drifts that need recovering)
    gamma: float = 0.99  # discount of the stored returns (PPO's)
    seed: int = 0  # episode i of route r is reset with seed + 1000 * i + route index
    workers: int = 2  # parallel episode processes (one per core)
    driver: str = ""  # DAgger: a coach file that drives (labels still come from the autopilot); "": the autopilot drives
    expert_share: float = 0.5  # DAgger's beta: with a driver, share of steps where the autopilot's action is executed instead
    shuffle_routes: int = 0  # 1: draw the routes in a seeded random order before max_frames cuts the list (0: split order)
    random_routes: int = 0  # N > 0: drive N fresh random train-town routes (the env's route "random") instead of the 50 benchmark routes


def _collect_episode(job) -> Dict:
    route, seed, noise_std, noise_corr, gamma, out_dir, driver, expert_share = job
    shard = Path(out_dir) / f"{route}_seed{seed}{'_dagger' if driver else ''}"
    if shard.is_dir():
        return {"shard": shard.name, "frames": len(np.load(shard / "actions.npy", mmap_mode="r")), "skipped": True}
    from agents.autopilot import Autopilot
    from carlalite_env.env import LeaderboardLiteEnv

    env = LeaderboardLiteEnv(**DEMO_ENV_KWARGS)
    expert = Autopilot(env)
    coach = None
    if driver:
        from agents.coach.coach import load_coach

        th.set_num_threads(1)
        coach = load_coach(driver)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed, options={"route": route})
    bev, meas, actions, rewards = [], [], [], []
    t0 = time.perf_counter()
    noise = rng.normal(0.0, noise_std, 2)
    while True:
        label = expert.act(obs)
        # AR(1) keeps the stationary std at noise_std whatever the correlation
        noise = noise_corr * noise + np.sqrt(1.0 - noise_corr ** 2) * rng.normal(0.0, noise_std, 2)
        # DAgger (Ross et al. 2011): visit the learner's states, label them with the expert
        action = label if coach is None or rng.random() < expert_share else coach.predict(obs)[0]
        executed = np.clip(action + noise, -1.0, 1.0) if noise_std > 0 else action
        bev.append(obs["bev"])
        meas.append(obs["measurements"])
        actions.append(label)
        obs, reward, term, trunc, info = env.step(executed)
        rewards.append(reward)
        if term or trunc:
            break
    demo = Demonstration(bev=np.stack(bev), measurements=np.stack(meas).astype(np.float32),
                         actions=np.stack(actions).astype(np.float32),
                         returns=discounted_returns(np.asarray(rewards), gamma))
    write_shard(demo, shard)
    m = info["metrics"]
    return {"shard": shard.name, "frames": len(demo.actions), "route_completion": m["route_completion"],
            "driving_score": m["driving_score"], "termination": info["termination"], "return": float(np.sum(rewards)),
            "steps_per_s": len(demo.actions) / (time.perf_counter() - t0), "skipped": False}


def collect(options: CollectOptions) -> List[Dict]:
    """Drive every TRAIN route with the noisy autopilot; one shard per episode in OUT/data/."""
    import carlalite_env

    data = Path(options.out) / "data"
    routes = carlalite_env.list_routes("train")
    if options.random_routes:  # the reset seed draws each route (carlalite_env.world.routes.random_route)
        routes = ["random"] * options.random_routes
    jobs = [(r, options.seed + 1000 * i + j, options.noise_std, options.noise_corr, options.gamma, str(data),
             options.driver, options.expert_share)
            for i in range(options.episodes_per_route) for j, r in enumerate(routes)]
    if options.shuffle_routes:
        jobs = [jobs[i] for i in np.random.default_rng(options.seed).permutation(len(jobs))]
    jobs = jobs[: max(1, int(np.ceil(options.max_frames / 1600)))]  # ~1600 frames per busy train route
    _write_json(Path(options.out) / f"collect_options_seed{options.seed}.json", dataclasses.asdict(options))
    rows, frames, t0 = [], 0, time.time()
    with mp.get_context("spawn").Pool(options.workers) as pool:
        for i, row in enumerate(pool.imap_unordered(_collect_episode, jobs)):
            rows.append(row)
            frames += row["frames"]
            extra = "" if row["skipped"] else (f" RC {row['route_completion']:.1f} DS {row['driving_score']:.1f} "
                                               f"{row['termination']} {row['steps_per_s']:.0f} steps/s")
            print(f"[{i + 1}/{len(jobs)}] {row['shard']}: {row['frames']} frames{extra} "
                  f"(total {frames}, {time.time() - t0:.0f} s)", flush=True)
    wall = time.time() - t0
    print(f"collected {frames} frames in {len(rows)} shards in {wall:.0f} s -> {data}")
    _write_json(Path(options.out) / f"collect_summary_seed{options.seed}.json", {"frames": frames, "shards": len(rows), "wall_s": round(wall, 1),
                                                             "episodes": rows})
    return rows


# -------------------------------------------------------------------------------------------------- fit

@dataclass
class FitOptions:
    """Options of ``fit`` (``python -m agents.coach.bc fit --help``)."""

    out: str = "runs/coach_bc"  # run folder with data/; writes bc_coach.zip (safe coach file) and bc_log.csv
    epochs: int = 4  # passes over the demonstrations
    batch_size: int = 256  # minibatch
    learning_rate: float = 3e-4  # Adam
    mode_coef: float = 1.0  # weight of MSE(Beta mode, label) next to the Beta NLL; the mode is what the coach drives with
    brake_weight: float = 1.0  # actor loss weight of moving frames whose label brakes (acc < -0.3; ~5 % of the demos, a cloned coach brakes too softly), 1 for the rest
    standing_keep: int = 0  # keep only the first and last N frames of each run of standing frames (speed < 0.5 m/s) for training; 0: keep all
    standing_go_keep: int = 0  # with standing_keep: also keep up to N (evenly spaced) of a run's middle frames whose label drives off (a stuck learner in DAgger data)
    start_weight: float = 1.0  # actor loss weight of standing frames whose label drives off (acc > 0.1; ~1 per start against ~80 that wait, so a cloned coach stays stopped)
    hazard_weight: float = 1.0  # actor loss weight (times brake_weight where that applies) of moving frames with a walker or vehicle on the route within 15 m ahead, whatever the label (~4 % of the demos, walkers alone ~0.4 %; a cloned coach drives on through most of the walkers ahead)
    hazard_actors: str = "vehicles,walkers"  # which actors on the route make a hazard frame for hazard_weight, comma-separated: vehicles, walkers
    value_coef: float = 0.5  # weight of the value regression on discounted returns (detached features; 0: skip)
    val_fraction: float = 0.05  # share of shards held out for the validation loss
    max_grad_norm: float = 0.5  # gradient clipping
    seed: int = 0  # torch init, shard split and batch order
    threads: int = 2  # torch threads (2 on idle cores; 1 when other jobs share the machine)
    ignored_measurements: str = "3,4"  # measurement fields hidden from the coach, comma-separated (3,4 = last_acc, last_steer: against copycat); "" for none
    max_minutes: float = 0.0  # stop after this many minutes (0: no limit); the last finished epoch is kept
    init_from: str = ""  # continue from this coach file (its architecture; e.g. after a DAgger round); "": fresh weights
    checkpoint_minutes: float = 5.0  # write OUT/bc_state.pt (weights, Adam, position in the epoch) this often; a rerun resumes from it
    resume: int = 1  # 1: continue from OUT/bc_state.pt when it exists and its options match; 0: start over
    layout_shift_px: int = 0  # augmentation: shift the road and lane-marking channels of each training frame by a random whole number of rows in [-N, N] (route, agents, stop lines stay), so the coach stops at stop lines, not at a junction's outline; 0: off
    layout_mix: float = 0.0  # augmentation: share of training frames that gain, where they have no road, the road and lane markings of another frame of the batch (flipped left-right half of the time): junction kinds and links the train towns lack (Town05's X1); 0: off
    layout_mirror: float = 0.0  # augmentation: share of training frames whose road and lane markings gain their mirror image about the road's centre line (a T-junction's missing arm, a 4-way crossing; route, agents, stop lines stay), so that a junction kind the train towns lack does not hold the coach; 0: off

    def __post_init__(self):
        for name in ("brake_weight", "start_weight", "hazard_weight"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        hazard_actors(self.hazard_actors)
        for name in ("layout_mix", "layout_mirror"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a share of frames in [0, 1], got {getattr(self, name)}")
        if self.layout_shift_px < 0:
            raise ValueError(f"layout_shift_px must be >= 0, got {self.layout_shift_px}")


def hazard_actors(names: str) -> List[int]:
    """The BEV channels of a comma-separated list of HAZARD_CHANNELS names."""
    chosen = [n.strip() for n in names.split(",") if n.strip()]
    bad = [n for n in chosen if n not in HAZARD_CHANNELS]
    if bad or not chosen:
        raise ValueError(f"hazard_actors {names!r}: give one or more of {sorted(HAZARD_CHANNELS)}, comma-separated")
    return [HAZARD_CHANNELS[n] for n in chosen]


def hazard_frames(bev: np.ndarray, speed: np.ndarray, bev_cfg: Optional[dict] = None,
                  actors: str = "vehicles,walkers") -> np.ndarray:
    """(N,) bool: moving frames (speed >= STOPPED_MPS) with one of ``actors`` (now) on the route within
    HAZARD_AHEAD_M ahead of the ego (the BEV rows between the ego and that distance)."""
    cfg = DEFAULT_CONFIG["bev"] if bev_cfg is None else bev_cfg
    ego_row = int(cfg["size"]) - int(cfg["ego_from_bottom"])
    rows = slice(max(ego_row - int(round(HAZARD_AHEAD_M * float(cfg["pixels_per_m"]))), 0), ego_row)
    route = bev[:, bev_channels.ROUTE, rows] > 0
    actors = (bev[:, hazard_actors(actors), rows] > 0).any(axis=1)
    return (np.asarray(speed) >= STOPPED_MPS) & (route & actors).any(axis=(1, 2))


def bc_losses(policy: CoachPolicy, batch: Dict[str, np.ndarray], *, mode_coef: float, value_coef: float,
              brake_weight: float = 1.0, start_weight: float = 1.0,
              hazard_weight: float = 1.0, hazard_actors: str = "vehicles,walkers") -> Tuple[th.Tensor, Dict[str, float]]:
    """(total loss, named terms) of one batch: Beta NLL + mode MSE (actor), value MSE on detached features.

    The rare frames that decide safety and progress can count more in the actor terms (weights normalised to
    mean 1 in the batch; the reported nll / mode_mse stay unweighted means): brake_weight for a moving car whose
    label brakes (speed >= STOPPED_MPS, acc < BRAKE_LABEL: ~5 % of the autopilot's frames, which a cloned coach
    brakes for too softly), start_weight for a standing car whose label drives off (speed < STOPPED_MPS,
    acc > START_LABEL: about one frame per start against ~80 standing frames that brake, so a cloned coach
    learns to stay stopped); hazard_weight (a factor on top) for a moving car with a walker or vehicle on its
    route close ahead (``hazard_frames``), braking or not, so that it learns which of them it must brake for."""
    obs, _ = policy.obs_to_tensor({BEV_KEY: batch["bev"], MEASUREMENTS_KEY: batch["measurements"]})
    target = th.as_tensor(np.clip(batch["actions"], -LABEL_CLIP, LABEL_CLIP), dtype=th.float32)
    features = policy.extract_features(obs)
    if not policy.share_features_extractor:
        features = features[0]
    latent_pi = policy.mlp_extractor.forward_actor(features)
    dist = policy._get_action_dist_from_latent(latent_pi)
    nll_i = -dist.log_prob(target)
    mse_i = ((dist.mode() - target) ** 2).sum(dim=1)
    nll, mode_mse = nll_i.mean(), mse_i.mean()
    if brake_weight != 1.0 or start_weight != 1.0 or hazard_weight != 1.0:
        speed = th.as_tensor(batch["measurements"][:, 0], dtype=th.float32)
        w = th.ones(len(target))
        w = th.where((speed >= STOPPED_MPS) & (target[:, 0] < BRAKE_LABEL), float(brake_weight), w)
        w = th.where((speed < STOPPED_MPS) & (target[:, 0] > START_LABEL), float(start_weight), w)
        if hazard_weight != 1.0:
            hazard = th.as_tensor(hazard_frames(batch["bev"], batch["measurements"][:, 0], actors=hazard_actors))
            w = th.where(hazard, w * float(hazard_weight), w)
        w = w / w.mean()
        loss = (w * nll_i).mean() + mode_coef * (w * mse_i).mean()
    else:
        loss = nll + mode_coef * mode_mse
    terms = {"nll": nll.item(), "mode_mse": mode_mse.item()}
    if value_coef > 0:
        values = policy.value_net(policy.mlp_extractor.forward_critic(features.detach())).flatten()
        value_mse = ((values - th.as_tensor(batch["returns"], dtype=th.float32)) ** 2).mean()
        loss = loss + value_coef * value_mse
        terms["value_mse"] = value_mse.item()
    terms["loss"] = loss.item()
    return loss, terms


def shift_layout(bev: np.ndarray, max_rows: int, rng: np.random.Generator) -> np.ndarray:
    """Copy of a (B, C, S, S) BEV batch whose static layout (road, lane markings: channels 0 and 2) is moved
    along the heading by a random whole number of rows in [-max_rows, max_rows] per frame, edge rows repeated.

    The label depends on the stop lines, agents and route, which stay where they are; a coach that cloned the
    junction's outline as its cue to stop (and then stood 8-10 m short of the stop line at the test towns'
    junction kinds: tools/coach_stops.py) sees that outline at the wrong distance often enough to stop using it."""
    out = bev.copy()
    S = bev.shape[2]
    shifts = rng.integers(-max_rows, max_rows + 1, len(bev))
    for i in np.flatnonzero(shifts):
        rows = np.clip(np.arange(S) - shifts[i], 0, S - 1)  # > 0: the layout moves down, towards the ego
        out[i, [0, 2]] = bev[i, [0, 2]][:, rows]
    return out


LANE_PX = 3.5 * DEFAULT_CONFIG["bev"]["pixels_per_m"]  # [px] a lane of every town (3.5 m) in the default BEV


def mirror_layout(bev: np.ndarray, share: float, rng: np.random.Generator, lane_px: float = LANE_PX) -> np.ndarray:
    """Copy of a (B, C, S, S) BEV batch in which a random `share` of the frames has its static layout (road,
    lane markings: channels 0 and 2) overlaid with its own mirror image about the centre line of a one-lane-each-
    way road (half a lane left of the ego, who is centred in column S/2): a T-junction's bar gains its missing
    arm, a road a phantom lane beside it.

    Why: the cloned coach keys on a junction's outline; at the test towns' junction kinds that no train town has
    (Town02's one-lane 4-way crossing S) it stands at a green light (tools/coach_stops.py), and the same overlay
    on a Town01 T-junction turns its drive-off (+0.3 to +0.7) into a brake (0.0 to -1.0). The label stays right:
    it depends on the route, agents and stop lines, which stay as they are, and no agent is on a phantom arm."""
    out = bev.copy()
    S = bev.shape[2]
    axis = S / 2 - lane_px / 2  # continuous pixel coordinate; pixel j's centre is j + 0.5
    cols = np.clip(np.round(2 * axis - np.arange(S) - 1).astype(np.int64), 0, S - 1)
    sel = np.flatnonzero(rng.random(len(bev)) < share)
    layout = bev[np.ix_(sel, [0, 2])]
    out[np.ix_(sel, [0, 2])] = np.maximum(layout, layout[..., cols])
    return out


def mix_layout(bev: np.ndarray, share: float, rng: np.random.Generator) -> np.ndarray:
    """Copy of a (B, C, S, S) BEV batch in which a random `share` of the frames gains, off its own road, the road
    and lane markings (channels 0 and 2) of another frame of the batch (a random one, flipped left-right half
    of the time): phantom roads, junction arms and links of other places, where the frame has no road.

    Why: the mirror overlay (`mirror_layout`) taught the coach to cross S, a junction kind the train towns lack;
    the test towns have more (Town05's X1, a wide curved link onto the expressway, holds the coach 24 m short of
    it with nothing but the road in view: tools/coach_stops.py). The frame's own road, its markings, the route,
    agents and stop lines stay as they are, so the label (the autopilot's, which reads none of the layout off
    the route) stays right."""
    out = bev.copy()
    sel = np.flatnonzero(rng.random(len(bev)) < share)
    if len(bev) < 2 or not len(sel):
        return out
    other = (sel + rng.integers(1, len(bev), len(sel))) % len(bev)  # never the frame itself
    layout = bev[np.ix_(other, [0, 2])]
    flip = rng.random(len(sel)) < 0.5
    layout[flip] = layout[flip][..., ::-1]
    off_road = bev[sel, 0] == 0  # (n, S, S): where the frame itself has no road
    for c, k in ((0, 0), (2, 1)):
        out[sel, c] = np.where(off_road, np.maximum(bev[sel, c], layout[:, k]), bev[sel, c])
    return out


def augment_layout(bev: np.ndarray, rng_for, *, shift_px: int = 0, mirror: float = 0.0, mix: float = 0.0) -> np.ndarray:
    """The layout augmentations that are on, in their fixed order (shift, mirror, mix), for fit and for PPO's
    cloning steps alike. rng_for(tag) gives each one's generator (tags 7, 11, 13): fit seeds them per batch, so a
    resumed fit replays them."""
    if shift_px:
        bev = shift_layout(bev, shift_px, rng_for(7))
    if mirror:
        bev = mirror_layout(bev, mirror, rng_for(11))
    if mix:
        bev = mix_layout(bev, mix, rng_for(13))
    return bev


def new_bc_policy(observation_space: spaces.Dict, *, seed: int, ignored_measurements: Sequence[int] = (3, 4)) -> CoachPolicy:
    """A fresh PPO-compatible ``CoachPolicy`` (Roach's defaults, as ``train.new_model`` builds), hiding the
    previous action from the measurement MLP by default (see ``BevMeasurementsExtractor``)."""
    th.manual_seed(seed)
    return CoachPolicy(observation_space, spaces.Box(-1.0, 1.0, (2,), np.float32), lambda _: 0.0,
                       features_extractor_kwargs=dict(ignored_measurements=tuple(int(i) for i in ignored_measurements)))


def _critic_parameters(policy: CoachPolicy) -> List[th.nn.Parameter]:
    return list(policy.mlp_extractor.value_net.parameters()) + list(policy.value_net.parameters())


def evaluate(policy: CoachPolicy, data: DemoDataset, idx: np.ndarray, options: FitOptions) -> Dict[str, float]:
    sums: Dict[str, float] = {}
    n = 0
    policy.set_training_mode(False)
    with th.no_grad():
        for batch in data.batches(idx, options.batch_size, np.random.default_rng(0)):
            _, terms = bc_losses(policy, batch, mode_coef=options.mode_coef, value_coef=options.value_coef)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            n += 1
    return {k: v / max(n, 1) for k, v in sums.items()}


def fit(options: FitOptions, *, data: Optional[DemoDataset] = None, policy: Optional[CoachPolicy] = None,
        log_every: int = 50) -> CoachPolicy:
    """Clone the demonstrations into a ``CoachPolicy``; writes OUT/bc_coach.zip after every epoch."""
    out = Path(options.out)
    th.set_num_threads(options.threads)
    data = DemoDataset.from_folder(out / "data") if data is None else data
    rng = np.random.default_rng(options.seed)
    n_shards = len(data.shards)
    n_val = int(round(options.val_fraction * n_shards)) if n_shards > 1 else 0
    val_shards = rng.choice(n_shards, n_val, replace=False) if n_val else np.array([], int)
    is_val = np.isin(data.shard_of, val_shards)
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    if options.standing_keep:
        before = len(train_idx)
        train_idx = train_idx[data.standing_mask(options.standing_keep, options.standing_go_keep)[train_idx]]
        print(f"standing_keep={options.standing_keep}: {before - len(train_idx)} of {before} train frames dropped "
              f"(the middles of standing runs)", flush=True)
    speed, acc = data.column("measurements", 0)[train_idx], data.column("actions", 0)[train_idx]
    still = speed < STOPPED_MPS  # what the coach learns where it stands, and how often a moving car brakes
    print(f"train frames: {int(still.sum())} standing ({int((still & (acc > START_LABEL)).sum())} labelled drive off, "
          f"{int((still & (acc < BRAKE_LABEL)).sum())} brake), {int((~still & (acc < BRAKE_LABEL)).sum())} moving and "
          f"labelled brake", flush=True)
    if policy is None and options.init_from:
        from agents.coach.coach_file import load_coach_file

        policy = load_coach_file(options.init_from)
    if policy is None:
        ignored = [int(i) for i in options.ignored_measurements.split(",") if i.strip()]
        policy = new_bc_policy(data.observation_space(), seed=options.seed, ignored_measurements=ignored)
    critic = _critic_parameters(policy)
    critic_ids = {id(p) for p in critic}
    actor = [p for p in policy.parameters() if id(p) not in critic_ids]
    if options.value_coef > 0 and not options.init_from:
        # Returns are ~tens (Roach's reward ~ +1 per step): start the critic at their mean, not at 0.
        with th.no_grad():
            policy.value_net.bias.fill_(float(np.mean(data.gather(train_idx[:: max(1, len(train_idx) // 4096)])["returns"])))
    optimizer = th.optim.Adam(policy.parameters(), lr=options.learning_rate)
    state_path = out / "bc_state.pt"
    # what a resumed run must share with the one it continues (threads, time limits may differ)
    same = {k: v for k, v in dataclasses.asdict(options).items()
            if k not in ("threads", "max_minutes", "checkpoint_minutes", "resume")}
    start_epoch, skip, step, wall_before, sums0 = 1, 0, 0, 0.0, ({}, 0)
    if options.resume and state_path.exists():
        st = th.load(state_path, weights_only=True)
        if st["options"] != same:
            raise ValueError(f"{state_path} was written by a fit with other options {st['options']}; "
                             f"rerun with the same options, or --resume 0 to start over")
        policy.load_state_dict(st["policy"])
        optimizer.load_state_dict(st["optimizer"])
        start_epoch, skip, step, wall_before = st["epoch"], st["n"], st["step"], st["wall_s"]
        sums0 = (dict(st["sums"]), st["n"])  # n: batches done in start_epoch
        print(f"resuming from {state_path}: epoch {start_epoch}, batch {skip}, step {step}", flush=True)
    _write_json(out / "fit_options.json", dataclasses.asdict(options))
    log_path = out / "bc_log.csv"
    fields = ["epoch", "step", "frames", "wall_s", "split", "loss", "nll", "mode_mse", "value_mse"]
    t0 = time.perf_counter()
    wall = lambda: wall_before + time.perf_counter() - t0  # noqa: E731  wall time of the whole fit, resumes included
    resumed = step > 0

    def checkpoint(epoch, sums, n):
        """The resumable state (n batches of epoch done, their running sums) and the coach file, both atomic."""
        tmp = state_path.with_name(state_path.name + ".tmp")
        th.save(dict(policy=policy.state_dict(), optimizer=optimizer.state_dict(), epoch=epoch,
                     step=step, wall_s=wall(), sums=sums, n=n, options=same), tmp)
        os.replace(tmp, state_path)
        save_coach_file(policy, out / "bc_coach.zip")

    with open(log_path, "a" if resumed else "w", newline="") as f:
        log = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        if not resumed:
            log.writeheader()

        def record(epoch, split, terms):
            row = dict(epoch=epoch, step=step, frames=step * options.batch_size, wall_s=round(wall(), 1),
                       split=split, **{k: round(v, 5) for k, v in terms.items()})
            log.writerow(row)
            f.flush()
            print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)

        if not resumed:
            record(0, "train", evaluate(policy, data, train_idx[rng.permutation(len(train_idx))[:2048]], options))
            if len(val_idx):
                record(0, "val", evaluate(policy, data, val_idx, options))
        print(f"BC on {len(train_idx)} train frames, {len(val_idx)} val frames ({n_shards} shards)", flush=True)
        last_save = time.perf_counter()
        stopped = False
        for epoch in range(start_epoch, options.epochs + 1):
            policy.set_training_mode(True)
            sums, n = sums0 if epoch == start_epoch else ({}, 0)
            first = skip if epoch == start_epoch else 0
            # the epoch's batch order is a pure function of (seed, epoch): a resumed epoch skips what was done
            for batch in data.batches(train_idx, options.batch_size, np.random.default_rng([options.seed, epoch]),
                                      skip=first):
                # seeded by the batch's place in the epoch, so a resumed fit replays the same augmentations
                batch = dict(batch, bev=augment_layout(
                    batch["bev"], lambda tag: np.random.default_rng([options.seed, epoch, n, tag]),
                    shift_px=options.layout_shift_px, mirror=options.layout_mirror, mix=options.layout_mix))
                loss, terms = bc_losses(policy, batch, mode_coef=options.mode_coef, value_coef=options.value_coef,
                                        brake_weight=options.brake_weight, start_weight=options.start_weight,
                                        hazard_weight=options.hazard_weight, hazard_actors=options.hazard_actors)
                optimizer.zero_grad()
                loss.backward()
                # Clipped apart: the return regression's large gradients must not shrink the actor's step.
                th.nn.utils.clip_grad_norm_(actor, options.max_grad_norm)
                th.nn.utils.clip_grad_norm_(critic, options.max_grad_norm)
                optimizer.step()
                step += 1
                n += 1
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + v
                if step % log_every == 0:  # running means over the epoch so far
                    print(f"epoch {epoch} step {step} " + " ".join(f"{k}={v / n:.4f}" for k, v in sums.items())
                          + f" ({wall():.0f} s)", flush=True)
                if options.checkpoint_minutes and time.perf_counter() - last_save > 60 * options.checkpoint_minutes:
                    checkpoint(epoch, sums, n)
                    last_save = time.perf_counter()
                if options.max_minutes and time.perf_counter() - t0 > 60 * options.max_minutes:
                    stopped = True
                    break
            if stopped:  # mid-epoch: keep the place, so a rerun finishes this epoch
                checkpoint(epoch, sums, n)
                print(f"time limit of {options.max_minutes} min reached in epoch {epoch}; rerun to resume", flush=True)
                break
            record(epoch, "train", {k: v / max(n, 1) for k, v in sums.items()})
            if len(val_idx):
                record(epoch, "val", evaluate(policy, data, val_idx, options))
            checkpoint(epoch + 1, {}, 0)
            last_save = time.perf_counter()
    print(f"BC done: {step} steps in {wall():.0f} s -> {out / 'bc_coach.zip'}")
    return policy


# ------------------------------------------------------------------------------------------------- CLI

def _write_json(path: Path, data: Dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _add_options(parser: argparse.ArgumentParser, cls) -> None:
    import inspect
    import re

    docs = {m.group(1): m.group(2) for line in inspect.getsource(cls).splitlines()
            if (m := re.match(r"\s+(\w+): \w+ = .*?  # (.*)$", line))}
    for field in dataclasses.fields(cls):
        kind = {"int": int, "float": float, "str": str}[field.type]
        parser.add_argument("--" + field.name.replace("_", "-"), type=kind, default=field.default,
                            help=docs.get(field.name, "").replace("%", "%%") + " (default: %(default)s)")  # argparse %-formats help


def main(argv: Optional[Sequence[str]] = None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_options(sub.add_parser("collect", help="drive the train routes with the noisy autopilot"), CollectOptions)
    _add_options(sub.add_parser("fit", help="clone the demonstrations into a coach file"), FitOptions)
    args = vars(parser.parse_args(argv))
    command = args.pop("command")
    return collect(CollectOptions(**args)) if command == "collect" else fit(FitOptions(**args))


if __name__ == "__main__":
    main()
