"""DINO multi-crop augmentation (docs/reference.md §4; paper §3.1: 2 global views covering > 50 %, local views < 50 %).

Two stages, so the costly colour work runs once per batch instead of once per view:

    DINOCrops        per image (in the Dataset): random resized crops + flips -> uint8 views
    DINOPhotometric  per batch (in the training loop, on the training device): colour jitter, grayscale, blur,
                     solarise, ImageNet normalisation, vectorised over the batch

``DINOTransform`` chains the two for one image. On one CPU thread torchvision's per-image ColorJitter (its hue
step converts to HSV) and GaussianBlur cost ~20 ms a view, more than the ResNet-18 step itself at 64 px; the
batched version costs well under 1 ms a view.

The jitter follows torchvision's ColorJitter(0.4, 0.4, 0.2, 0.1) in a fixed order (brightness, contrast,
saturation, hue) rather than a random one; the hue shift is a rotation of RGB about the grey axis by
2*pi*h (h in [-0.1, 0.1] of the colour circle), the usual linear stand-in for HSV's hue shift.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
import torchvision.transforms.v2 as T

from agents.encoders import IMAGENET_MEAN, IMAGENET_STD


class DINOCrops:
    """(H, W, 3) uint8 frame -> [global_1, global_2, local_1 .. local_N] uint8 (3, h, w) tensors.

    Args (keyword-only):
        global_size / local_size: crop sizes in px (DINO 224 / 96; smaller on CPU).
        n_local_crops: N (DINO 8; 0 disables multi-crop).
        global_scale / local_scale: RandomResizedCrop area fractions (ViT recipe (0.4, 1) / (0.05, 0.4);
            ResNet-50 recipe (0.14, 1) / (0.05, 0.14)).
        flip_p: horizontal flip probability per view.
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
    ) -> None:
        self.n_local_crops = n_local_crops

        def crop(size: int, scale: Sequence[float]) -> T.Transform:
            return T.Compose([T.RandomResizedCrop(size, scale=tuple(scale), interpolation=T.InterpolationMode.BICUBIC,
                                                  antialias=True), T.RandomHorizontalFlip(flip_p)])

        self.global_crop = crop(global_size, global_scale)
        self.local_crop = crop(local_size, local_scale)

    def __call__(self, image: np.ndarray) -> list[torch.Tensor]:
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)  # uint8 (3, H, W)
        return [self.global_crop(x), self.global_crop(x)] + [self.local_crop(x) for _ in range(self.n_local_crops)]


class DINOPhotometric:
    """Batched photometric half of DINO's augmentation: list of (B, 3, h, w) uint8 views -> normalised float.

    Per view position as DINO: global 1 always blurs; global 2 blurs with p 0.1 and solarises with p 0.2;
    locals blur with p 0.5. Every view: colour jitter with p ``jitter_p``, grayscale with p ``grayscale_p``.
    Blur sigma is DINO's (0.1, 2.0) px at 224 px, scaled with the view size so small presets blur alike.
    Random draws come from torch's global generator (saved in the training checkpoint, so a resumed run
    draws the same).
    """

    def __init__(self, *, jitter: Sequence[float] = (0.4, 0.4, 0.2, 0.1), jitter_p: float = 0.8,
                 grayscale_p: float = 0.2) -> None:
        self.brightness, self.contrast, self.saturation, self.hue = (float(v) for v in jitter)
        self.jitter_p, self.grayscale_p = jitter_p, grayscale_p

    def __call__(self, views: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        out = []
        for i, v in enumerate(views):
            blur_p, solarize_p = (1.0, 0.0) if i == 0 else (0.1, 0.2) if i == 1 else (0.5, 0.0)
            out.append(self.view(v, blur_p=blur_p, solarize_p=solarize_p))
        return out

    def view(self, x: torch.Tensor, *, blur_p: float, solarize_p: float) -> torch.Tensor:
        """One view position for the whole batch: (B, 3, h, w) uint8 -> ImageNet-normalised float32."""
        x = x.float() / 255.0
        b = x.shape[0]
        x = torch.where(_coin(b, self.jitter_p, x), self._jitter(x), x)
        x = torch.where(_coin(b, self.grayscale_p, x), _gray(x).expand_as(x), x)
        x = torch.where(_coin(b, blur_p, x), _gaussian_blur(x, sigma=_blur_sigma(b, x.shape[-1], x.device)), x)
        x = torch.where(_coin(b, solarize_p, x) & (x >= 0.5), 1.0 - x, x)  # RandomSolarize(128)
        mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
        return (x - mean) / std

    def _jitter(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]

        def factor(strength: float) -> torch.Tensor:
            return (1.0 + (2.0 * torch.rand(b, 1, 1, 1) - 1.0) * strength).to(x.device)

        x = (x * factor(self.brightness)).clamp(0, 1)
        m = _gray(x).mean(dim=(-2, -1), keepdim=True)
        x = ((x - m) * factor(self.contrast) + m).clamp(0, 1)
        g = _gray(x)
        x = ((x - g) * factor(self.saturation) + g).clamp(0, 1)
        theta = ((2.0 * torch.rand(b) - 1.0) * self.hue * 2.0 * math.pi).to(x.device)
        return torch.einsum("bij,bjhw->bihw", _hue_rotation(theta), x).clamp(0, 1)


class DINOTransform:
    """(H, W, 3) uint8 frame -> DINO's normalised views: DINOCrops then DINOPhotometric on a batch of one."""

    def __init__(self, *, global_size: int = 224, local_size: int = 96, n_local_crops: int = 8,
                 global_scale: Sequence[float] = (0.4, 1.0), local_scale: Sequence[float] = (0.05, 0.4)) -> None:
        self.crops = DINOCrops(global_size=global_size, local_size=local_size, n_local_crops=n_local_crops,
                               global_scale=global_scale, local_scale=local_scale)
        self.photometric = DINOPhotometric()

    def __call__(self, image: np.ndarray) -> list[torch.Tensor]:
        return [v[0] for v in self.photometric([c[None] for c in self.crops(image)])]


def _coin(b: int, p: float, like: torch.Tensor) -> torch.Tensor:
    """(B, 1, 1, 1) bool, True with probability p per sample."""
    return (torch.rand(b, 1, 1, 1) < p).to(like.device)


def _gray(x: torch.Tensor) -> torch.Tensor:
    """ITU-R 601 luma, as torchvision's rgb_to_grayscale: (B, 1, h, w)."""
    return (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])


def _hue_rotation(theta: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotations of RGB about the grey axis (1, 1, 1)/sqrt(3) by theta (Rodrigues' formula)."""
    k = torch.full((3,), 1.0 / math.sqrt(3.0), device=theta.device)
    kx = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], device=theta.device)
    c, s = theta.cos().view(-1, 1, 1), theta.sin().view(-1, 1, 1)
    eye = torch.eye(3, device=theta.device)
    return c * eye + s * kx + (1 - c) * torch.outer(k, k)


def _blur_sigma(b: int, size: int, device: torch.device) -> torch.Tensor:
    s = size / 224.0
    return ((0.1 + 1.9 * torch.rand(b)) * s).to(device)  # DINO: sigma in (0.1, 2.0) px at 224 px


def _gaussian_blur(x: torch.Tensor, *, sigma: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur with one sigma per sample, reflect padding (as torchvision's GaussianBlur)."""
    b, c, h, w = x.shape
    radius = max(1, math.ceil(3 * float(sigma.max())))
    t = torch.arange(-radius, radius + 1, device=x.device, dtype=x.dtype)
    k = torch.exp(-0.5 * (t[None] / sigma[:, None]) ** 2)
    k = (k / k.sum(dim=1, keepdim=True)).repeat_interleave(c, dim=0)  # (B*c, 2r+1)
    y = F.pad(x.reshape(1, b * c, h, w), (radius, radius, radius, radius), mode="reflect")
    y = F.conv2d(y, k[:, None, None, :], groups=b * c)
    y = F.conv2d(y, k[:, None, :, None], groups=b * c)
    return y.reshape(b, c, h, w)
