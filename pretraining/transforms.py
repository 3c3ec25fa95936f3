"""Plain (non-DINO) image transforms: frames (H, W, 3) uint8 -> ImageNet-normalised float tensors."""

from __future__ import annotations

import numpy as np
import torch
import torchvision.transforms.v2 as T

from agents.encoders import IMAGENET_MEAN, IMAGENET_STD


class EvalTransform:
    """Resize the shorter side to ``size`` (as CameraEncoderExtractor's int image_size does) and normalise."""

    def __init__(self, *, size: int) -> None:
        self.t = T.Compose([T.Resize(size, antialias=True), T.ToDtype(torch.float32, scale=True),
                            T.Normalize(IMAGENET_MEAN, IMAGENET_STD)])

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        return self.t(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1))


class TrainTransform:
    """Light augmentation for classification/VPR: resize, mild colour jitter (no flip: it would swap the
    roadside and change the place for VPR, and left/right for driving)."""

    def __init__(self, *, size: int, jitter: float = 0.2) -> None:
        self.t = T.Compose([T.Resize(size, antialias=True), T.RandomApply([T.ColorJitter(jitter, jitter, jitter)], p=0.8),
                            T.ToDtype(torch.float32, scale=True), T.Normalize(IMAGENET_MEAN, IMAGENET_STD)])

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        return self.t(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1))
