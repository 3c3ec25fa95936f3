"""Multi-crop views: count, sizes, normalisation (pretraining/dino/transform.py)."""

import numpy as np
import torch

from pretraining.dino.transform import DINOTransform


def test_views_count_sizes_and_normalised(rng):
    t = DINOTransform(global_size=32, local_size=16, n_local_crops=3)
    views = t(rng.integers(0, 256, (36, 64, 3), dtype=np.uint8))
    assert [tuple(v.shape) for v in views] == [(3, 32, 32)] * 2 + [(3, 16, 16)] * 3
    assert all(v.dtype == torch.float32 for v in views)
    assert -2.2 < float(torch.stack(views[:2]).min()) and float(torch.stack(views[:2]).max()) < 2.7  # ImageNet-normalised
    assert not torch.equal(views[0], views[1])  # two different random crops
