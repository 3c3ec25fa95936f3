"""The run scaffolding the pre-trainers share (DINO, VPR, supervised): what DINO's official ``main_dino.py``
does in ``train_dino`` around its ``train_one_epoch``.

A trainer makes a :class:`TrainingRun` from its options (seed, device, output folder), builds its models, calls
:meth:`TrainingRun.resume` with the objects its checkpoint holds, trains by its own ``train_one_epoch``
(calling :meth:`TrainingRun.save` when a checkpoint is due) and ends with :meth:`TrainingRun.finish`. Every
trainer's output folder then holds the same files::

    checkpoint.pth   the objects given to resume() (their state_dict), "step", the trainer's extra fields,
                     "torch_rng" and "config": rerun the same command to resume after a kill
    log.csv          the trainer's rows; on resume, rows past the checkpoint's step are dropped
    encoder.pth      the trained backbone, agents.encoders checkpoint format
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence

import torch
from torch import nn
from tqdm import tqdm

from agents.encoders import save_encoder_checkpoint
from pretraining import common


class Stateful(Protocol):
    def state_dict(self) -> Mapping[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> Any: ...


class TrainingRun:
    """One run of a pre-trainer: its options, output folder, device, step counter, checkpoint and log.

    Making one creates the output folder and seeds torch from ``cfg.seed``; ``cfg`` is a trainer's options
    dataclass with at least ``out``, ``device``, ``amp`` and ``seed``.
    """

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = common.resolve_device(cfg.device)
        self.use_amp = cfg.amp and self.device.type == "cuda"  # float16 autocast + GradScaler only on CUDA
        torch.manual_seed(cfg.seed)
        self.checkpoint_path = self.out / "checkpoint.pth"
        self.step = 0  # optimiser steps done; the trainer's train_one_epoch advances it
        self.resumed = False
        self.log: common.CSVLog | None = None
        self._state: dict[str, Stateful] = {}

    def resume(self, *, log_fields: Sequence[str], **state: Stateful) -> dict | None:
        """Load the last checkpoint, if there is one, into ``state`` (name -> object with state_dict), restore
        the step and torch's RNG, and open log.csv with ``log_fields`` (cut back to the checkpoint's step).

        ``state`` is what every later :meth:`save` writes. Returns the checkpoint, for the trainer's own
        fields, or None on a fresh run.
        """
        self._state = dict(state)
        ckpt = common.load_checkpoint(self.checkpoint_path)  # weights_only
        if ckpt is not None:
            for name, obj in self._state.items():
                obj.load_state_dict(ckpt[name])
            self.step = int(ckpt["step"])
            torch.set_rng_state(ckpt["torch_rng"])  # the transforms draw from it: a resumed run repeats the same crops
            self.resumed = True
        self.log = common.CSVLog(self.out / "log.csv", fields=log_fields, resume_step=self.step if self.resumed else None)
        return ckpt

    def save(self, **extra: Any) -> None:
        """Write checkpoint.pth atomically: the resume() objects' states, the step, ``extra``, the RNG, the options."""
        common.save_checkpoint({
            **{name: obj.state_dict() for name, obj in self._state.items()}, "step": self.step, **extra,
            "torch_rng": torch.get_rng_state(), "config": common.config_dict(self.cfg),
        }, self.checkpoint_path)

    def progress_bar(self, *, total: int, desc: str, enabled: bool) -> tqdm:
        return tqdm(total=total, initial=self.step, desc=desc, disable=not enabled, dynamic_ncols=True)

    def finish(self, rows: list[dict], *, encoder: nn.Module, method: str, meta: Mapping[str, Any],
               summary: Mapping[str, Any]) -> dict:
        """Export ``encoder`` to encoder.pth (``meta`` after the options and the step) and return the run's
        summary: steps, first and last logged loss, ``summary``'s entries, the encoder's path and the folder."""
        path = save_encoder_checkpoint(self.out / "encoder.pth", encoder=encoder.cpu(), method=method,
                                       meta={"config": common.config_dict(self.cfg), "step": self.step, **meta})
        encoder.to(self.device)
        losses = [float(r["loss"]) for r in rows if r["loss"]]
        return {"steps": self.step, "first_loss": losses[0] if losses else None,
                "last_loss": losses[-1] if losses else None, **summary, "encoder": str(path), "out": str(self.out)}


def preset_config(cls: type, presets: Mapping[str, Mapping[str, Any]], name: str, **overrides: Any) -> Any:
    """``cls`` with the preset ``name``'s values (its ``_doc`` left out), then ``overrides``."""
    if name not in presets:
        raise ValueError(f"preset {name!r} is not valid; choose one of {sorted(presets)}")
    return cls(**{**{k: v for k, v in presets[name].items() if not k.startswith("_")}, **overrides})


def last_step(*, total_steps: int, max_steps: int | None) -> int:
    """Where a run stops: after all its epochs' steps, or ``max_steps`` if that comes first."""
    return min(total_steps, max_steps) if max_steps is not None else total_steps


def mean_stats(rows: list[Mapping[str, float]]) -> dict[str, float]:
    """{"steps": number of rows, column: mean}: what an epoch returns of the per-step numbers it logged."""
    out: dict[str, float] = {"steps": len(rows)}
    for key in (rows[0] if rows else ()):
        out[key] = sum(float(r[key]) for r in rows) / len(rows)
    return out
