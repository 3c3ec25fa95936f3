"""An on-disk pool of camera frames for pre-training: sharded, appendable, crash-safe, memory-mapped.

Layout of a pool folder::

    pool.json            {"format": "leaderboardlite.pool/1", "image_shape": [H, W, 3]}
    shard_000000.npy     (N, H, W, 3) uint8 RGB frames
    shard_000000.json    {"n": N, "records": [PoolRecord as dict, ...]}   <- the shard's commit marker

A shard is written to a temporary name and renamed; its JSON index is written (also tmp + rename) only after
the images have landed. A shard counts only once its JSON exists, so a kill at any point leaves at most a
half-written shard that readers ignore and the next writer deletes. Reads go through ``np.load(mmap_mode="r")``
so a pool larger than RAM still trains.

Every appended frame passes ``splits.check_train_condition``: no test town or test weather can enter a pool,
whoever calls ``append``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from carlalite_env.atomic import atomic_path, is_temporary, write_text
from pretraining.splits import check_train_condition

POOL_FORMAT = "leaderboardlite.pool/1"
_SHARD_RE = re.compile(r"^shard_(\d{6})\.(npy|json)$")


@dataclasses.dataclass(frozen=True)
class PoolRecord:
    """Metadata of one pooled frame (the env's ``info`` at that step, README.md, "The env")."""

    episode: int  # drive id, unique within the pool (VPR positives come from a *different* episode)
    frame: int  # step index within the episode
    town: str  # e.g. "Town01"
    route: str  # route id as the env names it
    weather: str  # e.g. "ClearNoon"
    pose: tuple[float, float, float]  # (x [m], y [m], yaw [rad]) in the town frame
    split: str = "train"  # env split the frame was driven in; only "train" is accepted
    command: int = 3  # 0 LEFT .. 5 CHANGELANERIGHT
    speed: float = 0.0  # [m/s]
    in_junction: bool = False
    light_ahead: int = 0  # 0 none, 1 green, 2 yellow, 3 red
    vehicle_ahead_m: float = math.inf  # [m], inf if none within 50 m
    walker_near: bool = False

    def __post_init__(self) -> None:
        if len(self.pose) != 3:
            raise ValueError(f"pose must be (x, y, yaw), got {self.pose!r}")
        object.__setattr__(self, "pose", tuple(float(v) for v in self.pose))
        if self.light_ahead not in (0, 1, 2, 3):
            raise ValueError(f"light_ahead must be 0 none, 1 green, 2 yellow or 3 red, got {self.light_ahead!r}")
        if not 0 <= int(self.command) <= 5:
            raise ValueError(f"command must be in 0..5, got {self.command!r}")

    @classmethod
    def from_info(cls, info: dict, *, episode: int, frame: int, split: str, speed: float = 0.0) -> "PoolRecord":
        """Build a record from the env's step ``info`` dict."""
        scene = info.get("scene", {})
        return cls(
            episode=int(episode), frame=int(frame), town=str(info["town"]), route=str(info["route"]),
            weather=str(info["weather"]), pose=tuple(np.asarray(info["pose"], dtype=float).tolist()), split=split,
            command=int(info.get("command", 3)), speed=float(speed),
            in_junction=bool(scene.get("in_junction", False)), light_ahead=int(scene.get("light_ahead", 0)),
            vehicle_ahead_m=float(scene.get("vehicle_ahead_m", math.inf)),
            walker_near=bool(scene.get("walker_near", False)),
        )

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["pose"] = list(self.pose)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "PoolRecord":
        d = dict(d)
        d["pose"] = tuple(d["pose"])
        return cls(**d)


class ImagePool:
    """Read and append frames of a pool folder (layout in the module docstring).

    Args:
        root: pool folder.
        image_shape: (H, W, 3); needed to create a new pool, checked against an existing one.
        shard_size: frames buffered before a shard is written (a kill loses at most this many).
    """

    def __init__(self, root: str | os.PathLike, *, image_shape: Sequence[int] | None = None, shard_size: int = 256):
        self.root = Path(root)
        self.shard_size = int(shard_size)
        self.image_shape = open_manifest(self.root / "pool.json", fmt=POOL_FORMAT, image_shape=image_shape,
                                         missing=f"no pool at {root} (pass image_shape=(H, W, 3) to create one)")
        self._buf_images: list[np.ndarray] = []
        self._buf_records: list[PoolRecord] = []
        self._cleaned = False
        self.refresh()

    # -- reading ------------------------------------------------------------------------------------------

    def refresh(self) -> None:
        """Re-scan the committed shards (another process may have appended)."""
        ids = sorted(int(m.group(1)) for p in self.root.iterdir() if (m := _SHARD_RE.match(p.name)) and m.group(2) == "json")
        self._shard_ids = ids
        self.records: list[PoolRecord] = []
        sizes = []
        for i in ids:
            idx = json.loads(self._json_path(i).read_text())
            self.records.extend(PoolRecord.from_json(r) for r in idx["records"])
            sizes.append(int(idx["n"]))
        self._offsets = np.concatenate([[0], np.cumsum(sizes, dtype=np.int64)]).astype(np.int64)
        self._mmaps: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def _shard(self, k: int) -> np.ndarray:
        arr = self._mmaps.get(k)
        if arr is None:
            arr = np.load(self._npy_path(self._shard_ids[k]), mmap_mode="r")
            self._mmaps[k] = arr
        return arr

    def image(self, index: int) -> np.ndarray:
        """Frame ``index`` as a read-only (H, W, 3) uint8 view of the memory map."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range for a pool of {len(self)}")
        k = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return self._shard(k)[index - self._offsets[k]]

    def images(self, indices: Iterable[int]) -> np.ndarray:
        return np.stack([np.asarray(self.image(int(i))) for i in indices])

    def column(self, name: str) -> np.ndarray:
        """One PoolRecord field for all frames, e.g. column("episode")."""
        return np.asarray([getattr(r, name) for r in self.records])

    def poses(self) -> np.ndarray:
        return np.asarray([r.pose for r in self.records], dtype=np.float64).reshape(-1, 3)

    def next_episode_id(self) -> int:
        eps = [r.episode for r in self.records] + [r.episode for r in self._buf_records]
        return max(eps) + 1 if eps else 0

    def __getstate__(self) -> dict:  # DataLoader workers re-open their own memory maps
        state = self.__dict__.copy()
        state["_mmaps"] = {}
        return state

    # -- appending ----------------------------------------------------------------------------------------

    def append(self, image: np.ndarray, record: PoolRecord) -> None:
        """Buffer one frame; a shard is written every ``shard_size`` frames (call ``flush`` at the end)."""
        if not isinstance(record, PoolRecord):
            raise TypeError(f"record must be a PoolRecord, got {type(record).__name__}")
        check_train_condition(town=record.town, weather=record.weather, split=record.split)
        image = np.asarray(image)
        if image.shape != self.image_shape or image.dtype != np.uint8:
            raise ValueError(f"image must be uint8 of shape {self.image_shape}, got {image.dtype} {image.shape}")
        self._buf_images.append(image.copy())
        self._buf_records.append(record)
        if len(self._buf_images) >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        """Write the buffered frames as one shard: images (tmp + rename), then the index (tmp + rename)."""
        if not self._buf_images:
            return
        self._clean_partial()
        sid = max(self._shard_ids, default=-1) + 1
        npy = self._npy_path(sid)
        with atomic_path(npy, fsync=True) as tmp, open(tmp, "wb") as f:
            np.save(f, np.stack(self._buf_images))
        index = {"n": len(self._buf_records), "records": [r.to_json() for r in self._buf_records]}
        write_text(self._json_path(sid), json.dumps(index), fsync=True)
        self._buf_images, self._buf_records = [], []
        self.refresh()

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> "ImagePool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _clean_partial(self) -> None:
        """Delete what a killed writer left: temp files and shards whose index never landed."""
        if self._cleaned:
            return
        committed = set(self._shard_ids)
        for p in self.root.iterdir():
            m = _SHARD_RE.match(p.name)
            if is_temporary(p) or (m and m.group(2) == "npy" and int(m.group(1)) not in committed):
                p.unlink(missing_ok=True)
        self._cleaned = True

    def _npy_path(self, sid: int) -> Path:
        return self.root / f"shard_{sid:06d}.npy"

    def _json_path(self, sid: int) -> Path:
        return self.root / f"shard_{sid:06d}.json"


class PoolDataset(Dataset):
    """A torch Dataset over (a subset of) a pool: returns (transform(image), target(record)).

    ``transform`` receives the (H, W, 3) uint8 numpy frame (default: a (3, H, W) uint8 tensor);
    ``target`` receives the PoolRecord (default: the frame's pool index).
    """

    def __init__(
        self,
        pool: ImagePool,
        *,
        transform: Callable[[np.ndarray], Any] | None = None,
        target: Callable[[PoolRecord], Any] | None = None,
        indices: Sequence[int] | None = None,
    ) -> None:
        self.pool = pool
        self.transform = transform
        self.target = target
        self.indices = np.arange(len(pool)) if indices is None else np.asarray(indices, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> tuple[Any, Any]:
        j = int(self.indices[i])
        img = np.array(self.pool.image(j))  # copy out of the read-only memory map
        x = self.transform(img) if self.transform is not None else torch.from_numpy(img).permute(2, 0, 1)
        y = self.target(self.pool.records[j]) if self.target is not None else j
        return x, y


def image_folder_dataset(root: str | os.PathLike, *, transform: Callable | None = None):
    """An ImageFolder (root/<class>/<image>) for DINO or supervised pre-training on ordinary image sets.

    ``transform`` receives an (H, W, 3) uint8 numpy array, as with PoolDataset, so the same transforms serve.
    """
    from torchvision.datasets import ImageFolder

    return ImageFolder(str(root), transform=_FromPIL(transform) if transform is not None else None)


class _FromPIL:
    """PIL image -> (H, W, 3) uint8 array -> transform (a class, not a lambda, so DataLoader workers pickle it)."""

    def __init__(self, transform: Callable[[np.ndarray], Any]) -> None:
        self.transform = transform

    def __call__(self, img: Any) -> Any:
        return self.transform(np.array(img.convert("RGB")))


def split_by_episode(pool: ImagePool, *, held_out_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (train, held_out) with whole episodes held out, so a monitor never sees a training drive."""
    episodes = pool.column("episode")
    uniq = np.unique(episodes)
    if len(uniq) < 2:
        raise ValueError("need at least 2 episodes in the pool to hold some out")
    n_held = min(len(uniq) - 1, max(1, round(held_out_fraction * len(uniq))))
    held = rng.choice(uniq, size=n_held, replace=False)
    mask = np.isin(episodes, held)
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def open_manifest(manifest: Path, *, fmt: str, image_shape: Sequence[int] | None, missing: str) -> tuple[int, ...]:
    """The (H, W, 3) image shape of an image store from its manifest file, creating the store when
    ``image_shape`` is given and there is none yet; an existing store of another format or shape raises, and a
    missing one with no ``image_shape`` raises FileNotFoundError(``missing``). Shared by the pool and the probe
    store (pretraining/probes.py)."""
    if manifest.is_file():
        meta = json.loads(manifest.read_text())
        if meta.get("format") != fmt:
            raise ValueError(f"{manifest}: not a {fmt} folder")
        shape = tuple(meta["image_shape"])
        if image_shape is not None and tuple(image_shape) != shape:
            raise ValueError(f"{manifest.parent} holds images of shape {shape}, not {tuple(image_shape)}")
        return shape
    if image_shape is None:
        raise FileNotFoundError(missing)
    shape = tuple(int(v) for v in image_shape)
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"image_shape must be (H, W, 3), got {image_shape!r}")
    write_text(manifest, json.dumps({"format": fmt, "image_shape": list(shape)}), fsync=True)
    return shape
