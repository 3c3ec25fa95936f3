"""DINO multi-crop augmentation (REFERENCE §4; paper §3.1: 2 global views covering > 50 %, local views < 50 %)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
import torchvision.transforms.v2 as T

from agents.encoders import IMAGENET_MEAN, IMAGENET_STD


class DINOTransform:
    """(H, W, 3) uint8 frame -> [global_1, global_2, local_1 .. local_N] ImageNet-normalised float tensors.

    Args (keyword-only):
        global_size / local_size: crop sizes in px (DINO 224 / 96; smaller on CPU).
        n_local_crops: N (DINO 8; 0 disables multi-crop).
        global_scale / local_scale: RandomResizedCrop area fractions (ViT recipe (0.4, 1) / (0.05, 0.4);
            ResNet-50 recipe (0.14, 1) / (0.05, 0.14)).
        Blur sigma is DINO's (0.1, 2.0) px at 224 px, scaled with the crop size so small presets blur alike.
    Global 1 always blurs; global 2 blurs with p 0.1 and solarises with p 0.2; locals blur with p 0.5.
    """

    def __init__(
        self,
        *,
        global_size: int = 224,
        local_size: int = 96,
        n_local_crops: int = 8,
        global_scale: Sequence[float] = (0.4, 1.0),
        local_scale: Sequence[float] = (0.05, 0.4),
        flip_p: float = 0.5,
        jitter: Sequence[float] = (0.4, 0.4, 0.2, 0.1),
        jitter_p: float = 0.8,
        grayscale_p: float = 0.2,
    ) -> None:
        self.n_local_crops = n_local_crops
        color = [
            T.RandomHorizontalFlip(flip_p),
            T.RandomApply([T.ColorJitter(*jitter)], p=jitter_p),
            T.RandomGrayscale(grayscale_p),
        ]
        norm = [T.ToDtype(torch.float32, scale=True), T.Normalize(IMAGENET_MEAN, IMAGENET_STD)]

        def crop(size: int, scale: Sequence[float]) -> T.Transform:
            return T.RandomResizedCrop(size, scale=tuple(scale), interpolation=T.InterpolationMode.BICUBIC, antialias=True)

        self.global_1 = T.Compose([crop(global_size, global_scale), *color, _blur(global_size, 1.0), *norm])
        self.global_2 = T.Compose(
            [crop(global_size, global_scale), *color, _blur(global_size, 0.1), T.RandomSolarize(128, p=0.2), *norm]
        )
        self.local = T.Compose([crop(local_size, local_scale), *color, _blur(local_size, 0.5), *norm])

    def __call__(self, image: np.ndarray) -> list[torch.Tensor]:
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)  # uint8 (3, H, W)
        return [self.global_1(x), self.global_2(x)] + [self.local(x) for _ in range(self.n_local_crops)]


def _blur(size: int, p: float) -> T.Transform:
    s = size / 224.0
    sigma = (0.1 * s, 2.0 * s)
    kernel = 2 * math.ceil(3 * sigma[1]) + 1
    return T.RandomApply([T.GaussianBlur(kernel, sigma=sigma)], p=p)
