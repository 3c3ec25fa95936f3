"""The frozen-encoder agent mode: f_E fixed (``CILRSConfig.freeze="all"``: no gradient, BatchNorm in eval mode),
so f_E(X) is a fixed function of each stored frame. It is computed ONCE per frame and cached; every DAgger
round then trains only f_M, f_J, the branches and the speed head on the cached features (minutes on a CPU
instead of hours), with the paper's loss (L1 action + lambda_S L1 speed, agents/cilrs/train.py). This probes
the representation each pre-training gives; the paper's own mode fine-tunes f_E (``DaggerTrainer``).

    FeatureCache       shard folder -> (T, out_dim) float32 features, one ``.npy`` per shard, written atomically
                       (temporary name + os.replace), so a killed extraction resumes at its first missing shard
    FeatureDataset     the cached features + speed, command, action of some shards; ``gather`` as FrameDataset
    FrozenDaggerTrainer  DaggerTrainer whose rounds fit on FeatureDataset (collection is DaggerTrainer's: the
                       agent still drives from camera frames)

The agent file is a whole CILRS (its encoder included), so the Leaderboard and DAgger load it as any other.
Cached features equal the live forward's: both run ``CILRS.encode`` on the same stored frame (the stored
frames are already at ``image_size`` when ``store_size`` = ``image_size``).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from agents.cilrs.conditions import check_training_shards
from agents.cilrs.dagger import DaggerTrainer
from agents.cilrs.data import LABEL_KEYS, FrameSubset, check_label_key
from agents.cilrs.model import CILRS
from agents.cilrs.train import train_cilrs
from carlalite_env.atomic import atomic_path
from carlalite_env.progress import progress_bar


class FeatureCache:
    """f_E features of shards, cached under ``cache_dir/<round>/<shard>.npy`` (keyed by the shard's round and
    episode folders). Runs that share demonstrations (``shared_data``) share their features there, but each run's
    own DAgger rounds go under its ``own_dir``: two runs' ``round_01/ep_00000`` have the same names, not frames."""

    def __init__(self, *, model: CILRS, cache_dir: str | os.PathLike, batch_size: int = 64,
                 log: Callable[[str], None] = print, own_dir: Optional[str | os.PathLike] = None,
                 shared_data: Optional[str | os.PathLike] = None):
        self.own_dir = Path(own_dir) if own_dir is not None else Path(cache_dir)
        self.shared_data = Path(shared_data).resolve() if shared_data is not None else None
        if model.frozen_stages == 0:
            raise ValueError(f"a feature cache needs a fixed encoder (freeze 'all', or '1'..'4': its first stages), "
                             f"got freeze={model.config.freeze!r}")
        self.model, self.cache_dir, self.batch_size, self.log = model, Path(cache_dir), int(batch_size), log
        self.images = 0
        self.seconds = 0.0
        partial = model.frozen_stages < 5
        spatial = model.config.pool == "spatial" or partial
        # a map (4096 values a frame for resnet18's layer4 at 64 px, 8192 for its layer3) is kept in float16: half
        # the RAM and disk, a relative error of ~5e-4, far below what the head resolves
        shape = model.frozen_shape if partial else (model.map_shape if spatial else (model.encoder.out_dim,))
        self.dim = int(np.prod(shape))
        self.dtype = np.float16 if spatial else np.float32

    def path_of(self, shard: Path) -> Path:
        shard = Path(shard)
        shared = self.shared_data is None or shard.resolve().is_relative_to(self.shared_data)
        return (self.cache_dir if shared else self.own_dir) / shard.parent.name / f"{shard.name}.npy"

    def features(self, shard: Path) -> np.ndarray:
        path = self.path_of(shard)
        if path.is_file():
            return np.load(path, mmap_mode="r")
        check_training_shards([shard], stage="feature cache")
        camera = np.load(Path(shard) / "camera.npy", mmap_mode="r")
        out = np.zeros((len(camera), self.dim), self.dtype)
        t0 = time.perf_counter()
        self.model.eval()
        with torch.inference_mode():
            device = next(self.model.parameters()).device
            for i in range(0, len(camera), self.batch_size):
                x = torch.as_tensor(np.array(camera[i:i + self.batch_size]), device=device)  # a copy: memmaps are read-only
                out[i:i + len(x)] = self.model.encode_frozen(x).flatten(1).float().cpu().numpy()
        self.seconds += time.perf_counter() - t0
        self.images += len(camera)
        with atomic_path(path) as tmp:
            np.save(tmp, out)
        return out

    def fill(self, shards: Sequence[Path]) -> int:
        """Cache every shard's features; returns how many images were encoded now (0 when all were cached)."""
        before = self.images
        for s in _progress(list(shards), desc="features"):
            self.features(s)
        return self.images - before


class FeatureDataset:
    """Cached features and labels of ``shards``: ``gather(idx)`` -> {"feature", "speed", "command", "action"}, a
    ``LabelledFrames`` (agents/cilrs/data.py) whose inputs are f_E's features."""

    inputs = "feature"

    def __init__(self, shards: Sequence[Path], cache: FeatureCache):
        check_training_shards(list(shards), stage="fit (frozen encoder)")
        parts: Dict[str, List[np.ndarray]] = {k: [] for k in ("feature", *LABEL_KEYS)}
        for s in shards:
            n = len(np.load(Path(s) / "action.npy", mmap_mode="r"))
            if n == 0:
                continue
            parts["feature"].append(np.asarray(cache.features(s)))
            for k in LABEL_KEYS:
                parts[k].append(np.load(Path(s) / f"{k}.npy"))
        empty = {"feature": np.zeros((0, cache.dim), cache.dtype), "speed": np.zeros(0, np.float32),
                 "command": np.zeros(0, np.int64), "action": np.zeros((0, 2), np.float32)}
        self.arrays = {k: (np.concatenate(v) if v else empty[k]) for k, v in parts.items()}
        self.keys = list(self.arrays)

    def __len__(self) -> int:
        return len(self.arrays["action"])

    def gather(self, idx: Sequence[int]) -> Dict[str, np.ndarray]:
        idx = np.asarray(idx, dtype=np.int64)
        return {k: v[idx] for k, v in self.arrays.items()}

    def labels(self, key: str) -> np.ndarray:
        check_label_key(key)
        return self.arrays[key]


class FrozenDaggerTrainer(DaggerTrainer):
    """DaggerTrainer with a frozen f_E: each round fits the head on cached features (module docstring).
    Features live in OUT/features (``feature_batch`` images per encoder forward). ``shared_features``: where the
    features of the shared demonstrations (``demos``) go instead, so that runs with the same encoder (training
    seeds) encode them once; the caller names it per encoder. The run's own rounds stay in OUT/features."""

    def __init__(self, *, feature_batch: int = 64, shared_features: Optional[str | os.PathLike] = None, **kw):
        super().__init__(**kw)
        if shared_features is not None and self.demos is None:
            raise ValueError("shared_features holds the shared demonstrations' features: it needs demos")
        self.shared_features = Path(shared_features) if shared_features is not None else None
        if self.model_config.freeze != "all":
            raise ValueError(f"FrozenDaggerTrainer needs model_config.freeze='all', got {self.model_config.freeze!r}")
        if self.model_config.method == "random" and self.model_config.seed is None:
            raise ValueError("a frozen random encoder needs model_config.seed: the cache and every round's agent "
                             "must hold the same f_E")
        self.feature_batch = feature_batch
        self._cache: Optional[FeatureCache] = None

    @property
    def cache(self) -> FeatureCache:
        if self._cache is None:
            with torch.random.fork_rng(devices=[]):  # the encoder only: the head's init draws stay the same
                model = CILRS(self.model_config)
            own = self.out / "features"
            self._cache = FeatureCache(model=model, cache_dir=self.shared_features or own, own_dir=own,
                                       shared_data=self.demos if self.shared_features else None,
                                       batch_size=self.feature_batch, log=self.log)
        return self._cache

    def train_round(self, r, *, shards, index, agent_file, meta):
        dataset = FrameSubset(FeatureDataset(shards, self.cache), index)
        # agent_{r-1}'s head when fine-tuning, else a fresh one (the paper retrains); f_E is the cache's either way
        return train_cilrs(model=self.start_model(r), dataset=dataset, options=self.training_options(r), out_dir=agent_file.parent,
                           log=self.log, keep_state=False, meta={**meta, "mode": "frozen"})


def _progress(it, desc: str):
    return progress_bar(it, desc=desc, leave=False, disable=not sys.stderr.isatty())
