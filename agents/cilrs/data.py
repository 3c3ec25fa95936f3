"""On-disk DAgger data: one folder per round, one shard per episode, memory-mapped ``.npy`` arrays.

    DATA/round_00/ep_00000/camera.npy   (T, H, W, 3) uint8 front camera (full size, or ``store_size``)
                           speed.npy    (T,) float32 [m/s]
                           command.npy  (T,) int64 in 0..5 (carlalite_env.COMMAND_NAMES)
                           action.npy   (T, 2) float32 the expert's label (acc, steer) in [-1, 1]
                           agent_action.npy  (T, 2) float32 what the agent did/would do (NaN in round 0)
                           coach_alpha.npy, coach_beta.npy (T, 2), coach_value.npy (T,)   optional: the coach's
                                        Beta parameters and value, for later distillation (Roach's IL agent)
                           meta.json    route, weather, seed, visited steps, frames kept, driver counts
    DATA/round_00/COMPLETE.json         written once the round's collection is finished

Training reads any ``LabelledFrames`` (``FrameDataset`` and ``FrameSubset`` here, ``FeatureDataset`` in
agents/cilrs/frozen.py): a length, ``gather(idx)``, ``labels(key)`` and the declared kind of its inputs.

A shard is written into a temporary folder and renamed (``os.replace``), so a killed run leaves only whole
shards; an episode that kept no frame still writes an empty shard, so resuming never re-drives it. Rounds are
only ever appended: round r's shards are never touched by later rounds.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Protocol, Sequence, Union, runtime_checkable

import numpy as np
import torch
from torch.utils.data import Dataset

from carlalite_env.atomic import atomic_path, is_temporary, write_json

REQUIRED = ("camera", "speed", "command", "action", "agent_action")
OPTIONAL = ("coach_alpha", "coach_beta", "coach_value")  # present only when the expert is the coach
LABEL_KEYS = ("speed", "command", "action")  # what LabelledFrames.labels serves whole
COMPLETE_NAME = "COMPLETE.json"
INPUT_KINDS = ("camera", "feature")  # what a training batch holds in f_E's place (LabelledFrames.inputs)
PathLike = Union[str, os.PathLike]


@dataclass(frozen=True)
class FrameRecord:
    """The frames one episode keeps, validated on construction (all arrays share the leading length T).

    camera: (T, H, W, 3) uint8 front RGB.
    speed: (T,) float32 ego speed [m/s].
    command: (T,) int64 high-level command in 0..5.
    action: (T, 2) float32 expert label (acc, steer) in [-1, 1] (the training target).
    agent_action: (T, 2) float32 the agent's own action at that state (NaN where no agent ran, round 0).
    coach_alpha, coach_beta: (T, 2) float32 > 0, the coach's Beta parameters, or None.
    coach_value: (T,) float32 the coach's state value, or None.
    """

    camera: np.ndarray
    speed: np.ndarray
    command: np.ndarray
    action: np.ndarray
    agent_action: np.ndarray
    coach_alpha: Optional[np.ndarray] = None
    coach_beta: Optional[np.ndarray] = None
    coach_value: Optional[np.ndarray] = None

    def __post_init__(self):
        cast = {"camera": np.uint8, "speed": np.float32, "command": np.int64, "action": np.float32,
                "agent_action": np.float32, "coach_alpha": np.float32, "coach_beta": np.float32,
                "coach_value": np.float32}
        for name, dtype in cast.items():
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, np.asarray(v, dtype=dtype))
        n = len(self.camera)
        if self.camera.ndim != 4 or self.camera.shape[-1] != 3:
            raise ValueError(f"camera must be (T, H, W, 3) uint8, got {self.camera.shape}")
        shapes = {"speed": (n,), "command": (n,), "action": (n, 2), "agent_action": (n, 2),
                  "coach_alpha": (n, 2), "coach_beta": (n, 2), "coach_value": (n,)}
        for name, shape in shapes.items():
            v = getattr(self, name)
            if v is not None and v.shape != shape:
                raise ValueError(f"{name} must have shape {shape} (T={n}), got {v.shape}")
        given = [getattr(self, k) is not None for k in OPTIONAL]
        if any(given) and not all(given):
            raise ValueError(f"give all of {OPTIONAL} or none")
        if n and (not np.all(np.isfinite(self.action)) or np.abs(self.action).max() > 1.0):
            raise ValueError("action labels must be finite and lie in [-1, 1]")
        if n and (self.command.min() < 0 or self.command.max() > 5):
            raise ValueError("command must lie in 0..5")

    def __len__(self) -> int:
        return len(self.camera)

    @property
    def has_coach_targets(self) -> bool:
        return self.coach_alpha is not None

    @classmethod
    def from_frames(cls, frames: Sequence[Mapping[str, Any]], camera_shape: Sequence[int]) -> "FrameRecord":
        """Stack per-frame dicts (keys as the fields; optional ones all present or all absent)."""
        def stack(key, shape, dtype):
            return np.stack([f[key] for f in frames]).astype(dtype) if frames else np.zeros((0, *shape), dtype)

        opt = bool(frames) and all(f.get("coach_alpha") is not None for f in frames)
        return cls(camera=stack("camera", camera_shape, np.uint8), speed=stack("speed", (), np.float32),
                   command=stack("command", (), np.int64), action=stack("action", (2,), np.float32),
                   agent_action=stack("agent_action", (2,), np.float32),
                   coach_alpha=stack("coach_alpha", (2,), np.float32) if opt else None,
                   coach_beta=stack("coach_beta", (2,), np.float32) if opt else None,
                   coach_value=stack("coach_value", (), np.float32) if opt else None)


# ------------------------------------------------------------------------------------------------ files

def round_dir(data_dir: PathLike, round_index: int) -> Path:
    return Path(data_dir) / f"round_{round_index:02d}"


def shard_dir(data_dir: PathLike, round_index: int, episode: int) -> Path:
    return round_dir(data_dir, round_index) / f"ep_{episode:05d}"


def write_shard(record: FrameRecord, path: PathLike, *, meta: Optional[Mapping[str, Any]] = None) -> Path:
    """Write ``record`` (+ meta.json) as the shard folder ``path``, atomically (temporary folder + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        raise FileExistsError(f"shard {path} exists; rounds are append-only")
    with atomic_path(path) as tmp:
        tmp.mkdir()
        for f in fields(record):
            arr = getattr(record, f.name)
            if arr is None:
                continue
            mm = np.lib.format.open_memmap(tmp / f"{f.name}.npy", mode="w+", dtype=arr.dtype, shape=arr.shape)
            mm[...] = arr
            mm.flush()
            del mm
        (tmp / "meta.json").write_text(json.dumps({"frames": len(record), **dict(meta or {})}, indent=1, default=str))
    return path


def read_shard_meta(path: PathLike) -> Dict[str, Any]:
    return json.loads((Path(path) / "meta.json").read_text())


def list_shards(round_path: PathLike) -> List[Path]:
    """Whole shards of a round folder (temporary folders of a killed writer are skipped)."""
    p = Path(round_path)
    if not p.is_dir():
        return []
    return sorted(s for s in p.iterdir() if s.is_dir() and s.name.startswith("ep_") and not is_temporary(s))


def mark_round_complete(data_dir: PathLike, round_index: int, summary: Mapping[str, Any]) -> Path:
    path = round_dir(data_dir, round_index) / COMPLETE_NAME
    return write_json(path, dict(summary), default=str)


def round_summary(data_dir: PathLike, round_index: int) -> Optional[Dict[str, Any]]:
    """The round's COMPLETE.json, or None while its collection is unfinished."""
    path = round_dir(data_dir, round_index) / COMPLETE_NAME
    return json.loads(path.read_text()) if path.is_file() else None


def clean_partial(round_path: PathLike) -> None:
    """Remove temporary shard folders a killed writer left behind."""
    p = Path(round_path)
    if p.is_dir():
        for s in p.iterdir():
            if s.is_dir() and is_temporary(s):
                shutil.rmtree(s, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- dataset

@runtime_checkable
class LabelledFrames(Protocol):
    """What training reads of a set of labelled frames (agents/cilrs/train.py's ``train_cilrs``).

    inputs: what ``gather`` gives in f_E's place, one of INPUT_KINDS: "camera", uint8 (B, H, W, 3) frames that the
        whole network reads; "feature", f_E's cached output (B, D) that only the head reads (a frozen encoder).
    gather(idx): frames ``idx`` in that order, numpy arrays keyed ``inputs``, "speed" (B,) [m/s], "command" (B,)
        and "action" (B, 2) (the expert's label).
    labels(key): every frame's ``key`` (one of LABEL_KEYS) in index order (for weighted epochs).
    """

    inputs: str

    def __len__(self) -> int: ...

    def gather(self, idx: Sequence[int]) -> Dict[str, np.ndarray]: ...

    def labels(self, key: str) -> np.ndarray: ...


def check_label_key(key: str) -> None:
    """``LabelledFrames.labels`` serves LABEL_KEYS only; another key is refused by name."""
    if key not in LABEL_KEYS:
        raise ValueError(f"key={key!r}; valid: {list(LABEL_KEYS)}")


def input_kind(dataset: Any) -> str:
    """The ``inputs`` a dataset declares; a dataset that declares none, or another kind, is refused by name."""
    kind = getattr(dataset, "inputs", None)
    if kind not in INPUT_KINDS:
        raise TypeError(f"{type(dataset).__name__} declares inputs={kind!r}; a training set declares one of "
                        f"{list(INPUT_KINDS)} (agents/cilrs/data.py: LabelledFrames)")
    return kind


class FrameDataset(Dataset):
    """All frames of some shards (e.g. the union of DAgger rounds 0..r), memory-mapped.

    ``ds[i]`` gives one frame as a dict of tensors; ``ds.gather(idx)`` a batch as numpy arrays, reading each
    shard's rows in one sorted fancy index (much cheaper than per-item reads on memmaps). The optional coach
    targets are served only when every shard has them. A ``LabelledFrames`` of camera frames.
    """

    inputs = "camera"

    def __init__(self, shards: Iterable[PathLike]):
        all_shards = [Path(s) for s in shards]
        self.arrays: List[Dict[str, np.ndarray]] = []
        self.shards: List[Path] = []
        for s in all_shards:
            arrs = {k: np.load(s / f"{k}.npy", mmap_mode="r") for k in REQUIRED}
            if len(arrs["action"]) == 0:
                continue
            for k in OPTIONAL:
                if (s / f"{k}.npy").is_file():
                    arrs[k] = np.load(s / f"{k}.npy", mmap_mode="r")
            self.arrays.append(arrs)
            self.shards.append(s)
        shapes = {a["camera"].shape[1:] for a in self.arrays}
        if len(shapes) > 1:
            raise ValueError(f"shards hold cameras of different shapes {sorted(shapes)}; collect all rounds with one store_size")
        self.camera_shape = shapes.pop() if shapes else None
        self.keys = list(REQUIRED) + [k for k in OPTIONAL if self.arrays and all(k in a for a in self.arrays)]
        sizes = np.array([len(a["action"]) for a in self.arrays], dtype=np.int64)
        self.shard_of = np.repeat(np.arange(len(sizes)), sizes)
        self.row_of = np.concatenate([np.arange(n) for n in sizes]) if len(sizes) else np.zeros(0, np.int64)

    @classmethod
    def from_rounds(cls, data_dir: PathLike, rounds: Iterable[int]) -> "FrameDataset":
        return cls([s for r in rounds for s in list_shards(round_dir(data_dir, r))])

    def __len__(self) -> int:
        return len(self.shard_of)

    def gather(self, idx: Sequence[int]) -> Dict[str, np.ndarray]:
        """Frames ``idx`` (in that order) as numpy arrays keyed like ``FrameRecord``'s fields."""
        idx = np.asarray(idx, dtype=np.int64)
        order = np.argsort(idx, kind="stable")
        sorted_idx = idx[order]
        parts: Dict[str, list] = {k: [] for k in self.keys}
        for s in np.unique(self.shard_of[sorted_idx]):
            rows = self.row_of[sorted_idx[self.shard_of[sorted_idx] == s]]
            for k in self.keys:
                parts[k].append(np.asarray(self.arrays[s][k][rows]))
        out = {k: np.concatenate(v) for k, v in parts.items()}
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        return {k: v[inverse] for k, v in out.items()}

    def labels(self, key: str) -> np.ndarray:
        """Every frame's ``key`` (command, speed, action), in index order (for weighted epochs)."""
        check_label_key(key)
        if not self.arrays:
            return np.zeros((0, 2) if key == "action" else 0, np.int64 if key == "command" else np.float32)
        return np.concatenate([np.asarray(a[key]) for a in self.arrays])

    def __getitem__(self, i: int) -> Dict[str, torch.Tensor]:
        s, r = self.shard_of[i], self.row_of[i]
        return {k: torch.as_tensor(np.array(self.arrays[s][k][r])) for k in self.keys}  # a copy: memmaps are read-only


class FrameSubset:
    """Some frames of a ``LabelledFrames`` (``index`` into it, in that order): what a capped DAgger round trains
    on; a ``LabelledFrames`` with its base's ``inputs``."""

    def __init__(self, base: LabelledFrames, index: Sequence[int]):
        self.base = base
        self.inputs = input_kind(base)
        self.index = np.asarray(index, dtype=np.int64)
        if len(self.index) and (self.index.min() < 0 or self.index.max() >= len(base)):
            raise IndexError(f"subset indices must lie in 0..{len(base) - 1}")
        self.keys = getattr(base, "keys", None)
        self.camera_shape = getattr(base, "camera_shape", None)

    def __len__(self) -> int:
        return len(self.index)

    def gather(self, idx: Sequence[int]) -> Dict[str, np.ndarray]:
        return self.base.gather(self.index[np.asarray(idx, dtype=np.int64)])

    def labels(self, key: str) -> np.ndarray:
        return np.asarray(self.base.labels(key))[self.index]
