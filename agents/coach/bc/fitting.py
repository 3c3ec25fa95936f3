"""``fit``: clone the demonstrations into a ``CoachPolicy``, resumably (``python -m agents.coach.bc fit``).

Each fit of the shipped coach starts from the last one's file (``--init-from``) and runs on all shards so far
(``agents/coach/checkpoints/README.md``). The loop writes OUT/bc_coach.zip (a safe coach file) and a row of
OUT/bc_log.csv after every epoch, and OUT/bc_state.pt (weights, Adam, the place in the epoch) every
``checkpoint_minutes``: a rerun with the same options resumes from it and ends with the weights of an
uninterrupted fit (the batch order and the augmentations are pure functions of seed, epoch and batch).
"""
from __future__ import annotations

import csv
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch as th
from gymnasium import spaces

from agents.coach.bc.augment import augment_layout
from agents.coach.bc.losses import bc_losses
from agents.coach.coach_file import save_coach_file
from agents.coach.demos import BRAKE_LABEL, START_LABEL, STOPPED_MPS, DemoDataset
from agents.coach.policy import CoachPolicy
from agents.encoders import atomic_torch_save
from carlalite_env.atomic import write_json
from carlalite_env.cli import option


@dataclass(frozen=True, kw_only=True)
class FitOptions:
    """Options of ``fit`` (``python -m agents.coach.bc fit --help``): those the shipped coach's nine fits were
    run with (``coach_provenance.json``)."""

    out: str = option("runs/coach_bc", "run folder with data/; writes bc_coach.zip (safe coach file) and bc_log.csv")
    epochs: int = option(4, "passes over the demonstrations")
    batch_size: int = option(256, "minibatch")
    learning_rate: float = option(3e-4, "Adam")
    mode_coef: float = option(1.0, "weight of MSE(Beta mode, label) next to the Beta NLL; the mode is what the coach drives with")
    brake_weight: float = option(1.0, "actor loss weight of moving frames whose label brakes (acc < -0.3; ~5 % of the demos, a cloned coach brakes too softly), 1 for the rest")
    standing_keep: int = option(0, "keep only the first and last N frames of each run of standing frames (speed < 0.5 m/s) for training; 0: keep all")
    standing_go_keep: int = option(0, "with standing_keep: also keep up to N (evenly spaced) of a run's middle frames whose label drives off (a stuck learner in DAgger data)")
    value_coef: float = option(0.5, "weight of the value regression on discounted returns (detached features; 0: skip)")
    val_fraction: float = option(0.05, "share of shards held out for the validation loss")
    max_grad_norm: float = option(0.5, "gradient clipping")
    seed: int = option(0, "torch init, shard split and batch order")
    threads: int = option(2, "torch threads (2 on idle cores; 1 when other jobs share the machine)")
    ignored_measurements: str = option("3,4", "measurement fields hidden from the coach, comma-separated (3,4 = last_acc, last_steer: against copycat); empty for none")
    max_minutes: float = option(0.0, "stop after this many minutes (0: no limit); the last finished epoch is kept")
    init_from: str = option("", "continue from this coach file (its architecture; e.g. after a DAgger round); empty: fresh weights")
    checkpoint_minutes: float = option(5.0, "write OUT/bc_state.pt (weights, Adam, position in the epoch) this often; a rerun resumes from it")
    resume: int = option(1, "1: continue from OUT/bc_state.pt when it exists and its options match; 0: start over")
    layout_mirror: float = option(0.0, "augmentation: share of training frames whose road and lane markings gain their mirror image about the road's centre line (a T-junction's missing arm, a 4-way crossing; route, agents, stop lines stay), so that a junction kind the train towns lack does not hold the coach; 0: off")
    layout_mix: float = option(0.0, "augmentation: share of training frames that gain, where they have no road, the road and lane markings of another frame of the batch (flipped left-right half of the time): junction kinds and links the train towns lack (Town05's X1); 0: off")

    def __post_init__(self):
        if self.brake_weight <= 0:
            raise ValueError(f"brake_weight must be > 0, got {self.brake_weight}")
        for name in ("layout_mix", "layout_mirror"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a share of frames in [0, 1], got {getattr(self, name)}")


# What a resumed fit must share with the one it continues (threads and time limits may differ).
NOT_COMPARED_ON_RESUME = ("threads", "max_minutes", "checkpoint_minutes", "resume")
LOG_FIELDS = ["epoch", "step", "frames", "wall_s", "split", "loss", "nll", "mode_mse", "value_mse"]


def new_bc_policy(observation_space: spaces.Dict, *, seed: int, ignored_measurements: Sequence[int] = (3, 4)) -> CoachPolicy:
    """A fresh PPO-compatible ``CoachPolicy`` (Roach's defaults, as ``train.new_model`` builds), hiding the
    previous action from the measurement MLP by default (see ``BevMeasurementsExtractor``)."""
    th.manual_seed(seed)
    return CoachPolicy(observation_space, spaces.Box(-1.0, 1.0, (2,), np.float32), lambda _: 0.0,
                       features_extractor_kwargs=dict(ignored_measurements=tuple(int(i) for i in ignored_measurements)))


def _critic_parameters(policy: CoachPolicy) -> List[th.nn.Parameter]:
    return list(policy.mlp_extractor.value_net.parameters()) + list(policy.value_net.parameters())


def evaluate(policy: CoachPolicy, data: DemoDataset, idx: np.ndarray, options: FitOptions) -> Dict[str, float]:
    """Mean loss terms over the frames ``idx`` (unweighted, no augmentation), in eval mode."""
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


def _split(data: DemoDataset, options: FitOptions, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """(train, val) frame indices: whole shards held out (rng's first draw, as tools/coach_brake_recall.py
    repeats), then the middles of standing runs left out of training when standing_keep is set."""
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
    return train_idx, val_idx


def _start_policy(options: FitOptions, data: DemoDataset) -> CoachPolicy:
    """The coach file of init_from (its own architecture), or fresh weights."""
    if options.init_from:
        from agents.coach.coach_file import load_coach_file

        return load_coach_file(options.init_from)
    ignored = [int(i) for i in options.ignored_measurements.split(",") if i.strip()]
    return new_bc_policy(data.observation_space(), seed=options.seed, ignored_measurements=ignored)


def fit(options: FitOptions, *, data: Optional[DemoDataset] = None, policy: Optional[CoachPolicy] = None,
        log_every: int = 50) -> CoachPolicy:
    """Clone the demonstrations into a ``CoachPolicy``; writes OUT/bc_coach.zip after every epoch."""
    out = Path(options.out)
    th.set_num_threads(options.threads)
    data = DemoDataset.from_folder(out / "data") if data is None else data
    rng = np.random.default_rng(options.seed)
    train_idx, val_idx = _split(data, options, rng)
    policy = _start_policy(options, data) if policy is None else policy
    if options.value_coef > 0 and not options.init_from:
        # Returns are ~tens (Roach's reward ~ +1 per step): start the critic at their mean, not at 0.
        with th.no_grad():
            policy.value_net.bias.fill_(float(np.mean(data.gather(train_idx[:: max(1, len(train_idx) // 4096)])["returns"])))
    critic = _critic_parameters(policy)
    critic_ids = {id(p) for p in critic}
    actor = [p for p in policy.parameters() if id(p) not in critic_ids]
    optimizer = th.optim.Adam(policy.parameters(), lr=options.learning_rate)
    state_path = out / "bc_state.pt"
    same = {k: v for k, v in dataclasses.asdict(options).items() if k not in NOT_COMPARED_ON_RESUME}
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
    write_json(out / "fit_options.json", dataclasses.asdict(options), indent=2)
    t0 = time.perf_counter()
    wall = lambda: wall_before + time.perf_counter() - t0  # noqa: E731  wall time of the whole fit, resumes included
    resumed = step > 0

    def checkpoint(epoch, sums, n):
        """The resumable state (n batches of epoch done, their running sums) and the coach file, both atomic."""
        atomic_torch_save(dict(policy=policy.state_dict(), optimizer=optimizer.state_dict(), epoch=epoch,
                               step=step, wall_s=wall(), sums=sums, n=n, options=same), state_path)
        save_coach_file(policy, out / "bc_coach.zip")

    with open(out / "bc_log.csv", "a" if resumed else "w", newline="") as f:
        log = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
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
        print(f"BC on {len(train_idx)} train frames, {len(val_idx)} val frames ({len(data.shards)} shards)", flush=True)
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
                    mirror=options.layout_mirror, mix=options.layout_mix))
                loss, terms = bc_losses(policy, batch, mode_coef=options.mode_coef, value_coef=options.value_coef,
                                        brake_weight=options.brake_weight)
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
