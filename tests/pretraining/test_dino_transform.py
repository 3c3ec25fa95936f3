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


def test_colour_preserving_jitter_keeps_a_red_light_red():
    from pretraining.dino.transform import DINOPhotometric

    red = torch.full((64, 3, 8, 8), 25, dtype=torch.uint8)
    red[:, 0] = 230  # a red traffic-light blob
    torch.manual_seed(0)
    kept = DINOPhotometric(jitter=(0.4, 0.4, 0.2, 0.0), grayscale_p=0.0).view(red, blur_p=0.0, solarize_p=0.0)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)  # undo ImageNet normalisation
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    rgb = kept * std + mean
    assert bool((rgb[:, 0] > rgb[:, 1] + 0.1).all())
    gray = DINOPhotometric(jitter=(0.4, 0.4, 0.2, 0.0), grayscale_p=1.0).view(red, blur_p=0.0, solarize_p=0.0)
    rgb = gray * std + mean
    assert torch.allclose(rgb[:, 0], rgb[:, 1], atol=1e-5)  # DINO's grayscale views drop that cue
