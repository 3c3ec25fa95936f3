"""The demonstrations on disk: one folder ("shard") per episode of memory-mapped ``.npy`` arrays (``bev`` uint8
(T, 15, 96, 96), ``measurements`` (T, 8), ``actions`` (T, 2) clean labels, ``returns`` (T,) discounted Roach
returns), written to a temporary folder and renamed, so a killed collection leaves only whole shards; and
``DemoDataset``, which reads minibatches across shards. ``agents/coach/bc`` collects and fits them.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, Sequence

import numpy as np
from gymnasium import spaces

from agents.coach.policy import BEV_KEY, MEASUREMENTS_KEY
from carlalite_env.atomic import atomic_path, is_temporary

SHARD_ARRAYS = ("bev", "measurements", "actions", "returns")
BRAKE_LABEL = -0.3  # a label acc below this brakes
START_LABEL = 0.1  # a label acc above this drives off
STOPPED_MPS = 0.5  # [m/s] slower than this counts as standing


@dataclass(frozen=True)
class Demonstration:
    """One demonstration episode, validated on construction.

    bev: (T, C, H, W) uint8 privileged BEV; measurements: (T, M) float32; actions: (T, 2) float32 clean
    autopilot labels (acc, steer) in [-1, 1]; returns: (T,) float32 discounted returns of the env reward.
    """

    bev: np.ndarray
    measurements: np.ndarray
    actions: np.ndarray
    returns: np.ndarray

    def __post_init__(self):
        n = len(self.bev)
        if self.bev.ndim != 4 or self.bev.dtype != np.uint8:
            raise ValueError(f"bev must be (T, C, H, W) uint8, got {self.bev.shape} {self.bev.dtype}")
        for name, ndim in (("measurements", 2), ("actions", 2), ("returns", 1)):
            arr = getattr(self, name)
            if arr.ndim != ndim or len(arr) != n:
                raise ValueError(f"{name} must have {ndim} dims and {n} rows, got {arr.shape}")
        if self.actions.shape[1] != 2 or np.abs(self.actions).max(initial=0) > 1.0:
            raise ValueError("actions must be (T, 2) in [-1, 1]")



def write_shard(demo: Demonstration, shard: Path) -> Path:
    """Write ``demo`` as .npy files in the folder ``shard``, atomically (temporary folder + rename)."""
    with atomic_path(shard) as tmp:
        tmp.mkdir()
        for name in SHARD_ARRAYS:
            arr = getattr(demo, name)
            mm = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=arr.dtype, shape=arr.shape)
            mm[:] = arr
            mm.flush()
            del mm
    return shard



class DemoDataset:
    """All shards under a folder, memory-mapped; ``batches`` gathers random minibatches across shards."""

    def __init__(self, shards: Sequence[Path]):
        if not shards:
            raise FileNotFoundError("no demonstration shards; run `python -m agents.coach.bc collect` first")
        self.shards = [Path(s) for s in shards]
        self.arrays = [{n: np.load(s / f"{n}.npy", mmap_mode="r") for n in SHARD_ARRAYS} for s in self.shards]
        sizes = np.array([len(a["actions"]) for a in self.arrays])
        self.shard_of = np.repeat(np.arange(len(sizes)), sizes)
        self.row_of = np.concatenate([np.arange(n) for n in sizes])
        self._columns: Dict[tuple, np.ndarray] = {}

    @classmethod
    def from_folder(cls, folder: Path) -> "DemoDataset":
        return cls(sorted(p for p in Path(folder).iterdir() if p.is_dir() and not is_temporary(p)))

    def __len__(self) -> int:
        return len(self.shard_of)

    def gather(self, idx: np.ndarray) -> Dict[str, np.ndarray]:
        """The frames at global indices idx (any order; returned sorted). Consecutive rows of a shard are read
        as one slice: a memory map read row by row from a cold disk is ~50x slower than read in runs."""
        idx = np.sort(np.asarray(idx, np.int64))
        out = {n: [] for n in SHARD_ARRAYS}
        if not len(idx):
            return {n: np.zeros((0, *self.arrays[0][n].shape[1:]), self.arrays[0][n].dtype) for n in SHARD_ARRAYS}
        shard, row = self.shard_of[idx], self.row_of[idx]
        cut = np.flatnonzero((np.diff(shard) != 0) | (np.diff(row) != 1)) + 1
        for a, b in zip(np.r_[0, cut].tolist(), np.r_[cut, len(idx)].tolist()):
            s, r0 = int(shard[a]), int(row[a])
            for n in SHARD_ARRAYS:
                out[n].append(self.arrays[s][n][r0:r0 + (b - a)])
        return {n: np.concatenate(v) for n, v in out.items()}

    def batches(self, idx: np.ndarray, batch_size: int, rng: np.random.Generator, *, block: int = 64,
                buffer_frames: int = 8192, skip: int = 0) -> Iterator[Dict[str, np.ndarray]]:
        """Minibatches over the frames idx, each frame once (the ragged last batch dropped), drawn from a shuffle
        buffer: runs of up to ``block`` consecutive frames in random order fill a buffer of ``buffer_frames``, read
        in runs, and batches are random rows of it (frames left over go to the next buffer). The order is a pure
        function of rng's state; ``skip`` batches are passed over without reading their frames (resume)."""
        idx = np.sort(np.asarray(idx, np.int64))
        if not len(idx):
            return
        # blocks: runs of consecutive rows of one shard, cut every `block` frames
        new_run = np.r_[True, (np.diff(self.shard_of[idx]) != 0) | (np.diff(self.row_of[idx]) != 1)]
        run_id = np.cumsum(new_run) - 1
        pos_in_run = np.arange(len(idx)) - np.flatnonzero(new_run)[run_id]
        starts = np.flatnonzero(new_run | (pos_in_run % block == 0))
        blocks = np.split(idx, starts[1:])
        order = rng.permutation(len(blocks))
        carry = np.zeros(0, np.int64)
        n_batch = 0
        i = 0
        while i < len(order):
            take = []
            size = len(carry)
            while i < len(order) and size < buffer_frames:
                take.append(blocks[order[i]])
                size += len(take[-1])
                i += 1
            buf_idx = np.concatenate([carry, *take])
            perm = rng.permutation(len(buf_idx))
            n_full = len(buf_idx) // batch_size
            carry = buf_idx[perm[n_full * batch_size:]] if i < len(order) else np.zeros(0, np.int64)
            if n_batch + n_full <= skip:  # all of this buffer's batches were done before: nothing to read
                n_batch += n_full
                continue
            data = self.gather(buf_idx)  # sorted by global index
            rank = np.searchsorted(np.sort(buf_idx), buf_idx)  # buf_idx[j] sits at data row rank[j]
            for k in range(n_full):
                if n_batch >= skip:
                    rows = rank[perm[k * batch_size:(k + 1) * batch_size]]
                    yield {n: v[rows] for n, v in data.items()}
                n_batch += 1

    def column(self, name: str, j: int) -> np.ndarray:
        """(N,) column j of array name over all frames (e.g. speed: column 0 of measurements), read once."""
        if (name, j) not in self._columns:
            self._columns[name, j] = np.concatenate([np.asarray(a[name][:, j]) for a in self.arrays])
        return self._columns[name, j]

    def standing_mask(self, keep: int, go_keep: int = 0) -> np.ndarray:
        """(N,) bool over all frames: False in the middle of a run of standing frames (speed < STOPPED_MPS) more
        than 2 keep long, True elsewhere. A long wait at a light is hundreds of frames that all say "brake"; its
        first and last frames (stopping, driving off) are the ones that decide. go_keep: of the middle frames whose
        label drives off (acc > START_LABEL: a learner stuck where the expert would go, DAgger's lesson), up to
        go_keep per run stay, evenly spaced."""
        still_all = self.column("measurements", 0) < STOPPED_MPS
        go_all = self.column("actions", 0) > START_LABEL
        m = np.ones(len(still_all), bool)
        bounds = np.r_[0, np.cumsum([len(a["actions"]) for a in self.arrays])]
        for s0, s1 in zip(bounds[:-1].tolist(), bounds[1:].tolist()):  # standing runs end at a shard's end
            still, go, ms = still_all[s0:s1], go_all[s0:s1], m[s0:s1]
            edges = np.flatnonzero(np.diff(np.r_[0, still.astype(np.int8), 0]))
            for r0, r1 in zip(edges[::2].tolist(), edges[1::2].tolist()):
                if r1 - r0 > 2 * keep:
                    ms[r0 + keep:r1 - keep] = False
                    if go_keep:
                        mid = r0 + keep + np.flatnonzero(go[r0 + keep:r1 - keep])
                        if len(mid):
                            ms[mid[np.unique(np.linspace(0, len(mid) - 1, min(go_keep, len(mid))).round().astype(int))]] = True
        return m

    def observation_space(self) -> spaces.Dict:
        a = self.arrays[0]
        return spaces.Dict({
            BEV_KEY: spaces.Box(0, 255, a["bev"].shape[1:], np.uint8),
            MEASUREMENTS_KEY: spaces.Box(-np.inf, np.inf, a["measurements"].shape[1:], np.float32),
        })
