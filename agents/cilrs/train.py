"""Supervised training of the CILRS agent on aggregated DAgger data (paper eqs. 5-7, §4.1).

    L = L_A + lambda_S * L_S,   L_A = || a_hat(X, u) - a ||_1 (summed over (acc, steer), mean over the batch),
                                 L_S = | s_hat - s |           (speed / speed_scale, mean over the batch)

Adam, lr 1e-4, x0.1 from the 15th of 20 epochs, batch 256 (the paper's); lambda_S 0.05 (Roach's IL agent;
the paper does not give its value).

A plain torch loop, not imitation's ``BC``: BC minimises the negative log-likelihood of an SB3
``ActorCriticPolicy``'s action distribution (plus entropy and L2 terms) and has no hook for an auxiliary
target. CILRS is a deterministic regressor whose loss needs the command to select a branch and the measured
speed for L_S, neither of which BC's ``(obs, acts)`` batches and loss can express without re-writing its
``loss_calculator``; a 40-line loop is clearer and checkpoints per epoch exactly as we need.

Checkpoint and resume: after every epoch ``OUT/train_state.pt`` holds the model, the optimiser and the
per-epoch log (atomic write, ``weights_only`` read); a killed run restarts at the first unfinished epoch.
The epoch's minibatch order is a pure function of (seed, epoch), so a resumed run sees the same batches.
"""
from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F

from agents.cilrs.data import INPUT_KINDS, LabelledFrames, input_kind
from agents.cilrs.model import CILRS, save_cilrs
from agents.encoders import atomic_torch_save
from carlalite_env.atomic import atomic_path
from carlalite_env.progress import progress_bar

STATE_FORMAT = "leaderboardlite.cilrs-train/1"
STATE_NAME = "train_state.pt"
AGENT_NAME = "agent.pt"
LOG_NAME = "train_log.csv"
STANDING_SPEED = 0.5  # [m/s] a frame below this stands (restart_share)


@dataclass(frozen=True)
class TrainOptions:
    """Supervised training of one DAgger round (defaults: the paper's, docs/reference.md §1)."""

    epochs: int = 20  # passes over the aggregated data
    batch_size: int = 256  # frames per Adam step
    lr: float = 1e-4  # Adam's initial learning rate
    lr_step_epoch: int = 15  # from this (1-based) epoch on, lr is multiplied by lr_gamma
    lr_gamma: float = 0.1  # the step's factor
    lambda_speed: float = 0.05  # lambda_S, weight of the L1 speed-prediction regulariser (Roach: 0.05)
    weight_decay: float = 0.0  # Adam's L2 penalty (the paper names none)
    grad_clip: Optional[float] = None  # max gradient norm (None: no clipping, as the paper)
    seed: int = 0  # minibatch order of epoch e is drawn from default_rng([seed, e])
    device: str = "cpu"  # cpu | cuda: where the model trains (the saved agent is on the CPU either way)
    speed_dropout: float = 0.0  # P(a frame's speed INPUT is zeroed) in training; the speed head's target stays the
    # measured speed. Against the inertia problem: an agent that copies "slow now -> stay slow" (Codevilla et al. 2019)
    balance_commands: float = 0.0  # an epoch draws its frames with P(frame) ~ count(its command)^-this, with
    # replacement (0: every frame once, in a shuffled order; 1: an equal share per command, CILRS's BALANCE_DATA):
    # the lane-change commands are ~1 % of the frames, so their branches see few of them otherwise
    restart_share: float = 0.0  # > 0: an epoch draws its standing frames (speed < STANDING_SPEED) so that this share
    # of them carry a go label (acc > 0), with replacement (0: as stored, ~31 % in the coach's demonstrations). Against
    # the inertia problem at a stop: L1 fits the median, so an agent unsure whether the light is green stays put
    amp: bool = False  # mixed precision: bf16 autocast of the forward (no loss scaling needed for bf16); on CUDA, or a
    # CPU with bf16 units (AMX / AVX512-BF16: ~1.9x the fp32 frames/s of resnet18 at 64x114 on an Intel Xeon with AMX, results/study_rates_lite.json)

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("epochs >= 1, batch_size >= 1 and lr > 0 are required")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device={self.device!r}; valid: ['cpu', 'cuda']")
        if not 0.0 <= self.balance_commands <= 1.0:
            raise ValueError(f"balance_commands must lie in [0, 1], got {self.balance_commands}")
        if not 0.0 <= self.restart_share < 1.0:
            raise ValueError(f"restart_share must lie in [0, 1) (0: off), got {self.restart_share}")
        if not 0.0 <= self.speed_dropout <= 1.0:
            raise ValueError(f"speed_dropout must lie in [0, 1], got {self.speed_dropout}")


def lr_at(epoch: int, *, lr: float, step_epoch: int, gamma: float) -> float:
    """The step schedule as a pure function of the 0-based epoch: lr until the (1-based) step_epoch, then lr*gamma."""
    return lr * (gamma if epoch + 1 >= step_epoch else 1.0)


def epoch_order(dataset, options: TrainOptions, epoch: int) -> np.ndarray:
    """The frames of an epoch, a pure function of (seed, epoch): a permutation, or with ``balance_commands`` or
    ``restart_share`` n draws weighted by ``frame_weights``."""
    n = len(dataset)
    rng = np.random.default_rng([options.seed, epoch])
    weights = frame_weights(dataset, options)
    if weights is None:
        return rng.permutation(n)
    return rng.choice(n, size=n, replace=True, p=weights / weights.sum())


def frame_weights(dataset, options: TrainOptions) -> Optional[np.ndarray]:
    """Every frame's draw weight (None: each frame once). ``balance_commands``: ~ count(its command)^-b.
    ``restart_share``: the standing frames keep their total weight, split so that go-labelled ones get this share."""
    if options.balance_commands <= 0 and options.restart_share <= 0:
        return None
    weights = np.ones(len(dataset))
    if options.balance_commands > 0:
        commands = np.asarray(dataset.labels("command"))
        counts = np.bincount(commands, minlength=int(commands.max()) + 1).astype(np.float64)
        weights = counts[commands] ** -options.balance_commands
    if options.restart_share > 0:
        standing = np.asarray(dataset.labels("speed")) < STANDING_SPEED
        go = standing & (np.asarray(dataset.labels("action"))[:, 0] > 0)
        stay = standing & ~go
        if go.any() and stay.any():
            mass = weights[standing].sum()
            weights[go] *= options.restart_share * mass / weights[go].sum()
            weights[stay] *= (1.0 - options.restart_share) * mass / weights[stay].sum()
    return weights


def cilrs_loss(*, pred_action: torch.Tensor, target_action: torch.Tensor, pred_speed: torch.Tensor,
               target_speed: torch.Tensor, lambda_speed: float) -> Dict[str, torch.Tensor]:
    """Paper eq. 5-7. pred_action/target_action (B, 2); pred_speed/target_speed (B,) in the same units."""
    action_l1 = (pred_action.float() - target_action).abs().sum(dim=-1).mean()  # float32 sums under bf16 autocast
    speed_l1 = F.l1_loss(pred_speed.reshape(-1).float(), target_speed.reshape(-1))
    return {"loss": action_l1 + lambda_speed * speed_l1, "action_l1": action_l1, "speed_l1": speed_l1}


def batch_loss(model: CILRS, batch: Dict[str, np.ndarray], lambda_speed: float,
               speed_input: Optional[torch.Tensor] = None, *, inputs: str = "camera") -> Dict[str, torch.Tensor]:
    """The loss of one batch whose ``inputs`` (its dataset's declared kind, agents/cilrs/data.py) are frames
    (``camera``: the whole network) or the cached output of f_E's fixed part (``feature``: ``CILRS.from_frozen``
    runs the rest: the head of a frozen f_E, or f_E's trained stages and the head).
    ``speed_input``: what f_M reads instead of the measured speed (speed dropout); the target stays measured."""
    if inputs not in INPUT_KINDS:
        raise ValueError(f"inputs={inputs!r}; valid: {list(INPUT_KINDS)}")
    device = next(model.parameters()).device
    speed = torch.as_tensor(batch["speed"], device=device).float()
    command = torch.as_tensor(batch["command"], device=device)
    given = speed if speed_input is None else speed_input.to(device)
    if inputs == "feature":
        out = model.from_frozen(torch.as_tensor(batch["feature"], device=device).float(), given, command)
    else:
        out = model(torch.as_tensor(batch["camera"], device=device), given, command)
    return cilrs_loss(pred_action=out["action"], target_action=torch.as_tensor(batch["action"], device=device),
                      pred_speed=out["speed"], target_speed=speed / model.config.speed_scale, lambda_speed=lambda_speed)


def train_cilrs(*, model: CILRS, dataset: LabelledFrames, options: TrainOptions, out_dir: Union[str, Path],
                meta: Optional[Dict[str, Any]] = None, keep_state: bool = True,
                log: Callable[[str], None] = print) -> List[Dict[str, float]]:
    """Train ``model`` in place on ``dataset``; checkpoint per epoch in ``out_dir``; resume from it.

    Writes OUT/train_state.pt (per epoch), OUT/train_log.csv, and OUT/agent.pt (the final agent) at the end.
    ``keep_state=False`` deletes train_state.pt once agent.pt is written (it holds Adam's moments: ~3x the
    agent's size; DAgger treats a round with an agent.pt as done and never needs it again).
    Returns the per-epoch history (dicts with epoch, lr, loss, action_l1, speed_l1, frames, seconds).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    inputs = input_kind(dataset)
    if len(dataset) == 0:
        raise ValueError("no frames to train on (did the collection keep any?)")
    model.to(options.device)
    opt = torch.optim.Adam(model.parameters(), lr=options.lr, weight_decay=options.weight_decay)
    history: List[Dict[str, float]] = []
    state_path = out / STATE_NAME
    if state_path.is_file():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        if not (isinstance(state, dict) and state.get("format") == STATE_FORMAT):
            raise ValueError(f"{state_path} is not a CILRS training state ({STATE_FORMAT}); delete it to restart")
        if {**asdict(TrainOptions()), **json.loads(state["options"])} != asdict(options):  # new fields: defaults
            raise ValueError(f"{state_path} was written with other options {state['options']}; "
                             f"delete {out} to retrain with {asdict(options)}")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        history = json.loads(state["history"])
        log(f"  resumed training from {state_path} after epoch {len(history)}/{options.epochs}")

    n = len(dataset)
    for epoch in range(len(history), options.epochs):
        lr = lr_at(epoch, lr=options.lr, step_epoch=options.lr_step_epoch, gamma=options.lr_gamma)
        for g in opt.param_groups:
            g["lr"] = lr
        model.train()
        perm = epoch_order(dataset, options, epoch)
        sums = {"loss": 0.0, "action_l1": 0.0, "speed_l1": 0.0}
        t0 = time.perf_counter()
        starts = range(0, n, options.batch_size)
        for start in _progress(starts, desc=f"epoch {epoch + 1}/{options.epochs}"):
            idx = perm[start:start + options.batch_size]
            batch = dataset.gather(idx)
            speed_input = None
            if options.speed_dropout > 0:  # drawn from (seed, epoch, start): a resumed epoch sees the same masks
                keep = np.random.default_rng([options.seed, epoch, start, 1]).random(len(idx)) >= options.speed_dropout
                speed_input = torch.as_tensor(np.where(keep, batch["speed"], 0.0), dtype=torch.float32)
            with torch.autocast(device_type=options.device, dtype=torch.bfloat16, enabled=options.amp):
                losses = batch_loss(model, batch, options.lambda_speed, speed_input, inputs=inputs)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            if options.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
            opt.step()
            for k in sums:
                sums[k] += float(losses[k].detach()) * len(idx)
        row = {"epoch": epoch + 1, "lr": lr, **{k: v / n for k, v in sums.items()}, "frames": n,
               "seconds": round(time.perf_counter() - t0, 2)}
        history.append(row)
        atomic_torch_save({"format": STATE_FORMAT, "options": json.dumps(asdict(options)),
                           "model": model.state_dict(), "optimizer": opt.state_dict(),
                           "history": json.dumps(history)}, state_path)
        _write_log(out / LOG_NAME, history)
        log(f"  epoch {epoch + 1}/{options.epochs}: loss {row['loss']:.4f} (action L1 {row['action_l1']:.4f}, "
            f"speed L1 {row['speed_l1']:.4f}) lr {lr:.1e}, {n} frames, {row['seconds']:.1f} s")
    model.eval().to("cpu")
    save_cilrs(model, out / AGENT_NAME, meta={**(meta or {}), "train_options": asdict(options),
                                             "final": history[-1] if history else None})
    if not keep_state:
        state_path.unlink(missing_ok=True)
    return history


def _write_log(path: Path, history: List[Dict[str, float]]) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)


def _progress(it, desc: str):
    return progress_bar(it, desc=desc, leave=False, disable=not sys.stderr.isatty())
