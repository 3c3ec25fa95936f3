"""Generalised-mean pooling (Radenović et al.; VPRPre/SegVPR use it with p = 3, docs/reference.md §5).

    GeM(X)_c = ( 1/|X_c| * sum_{x in X_c} max(x, eps)^p )^(1/p)

p = 1 is average pooling, p -> inf max pooling; p is learnt.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class GeM(nn.Module):
    def __init__(self, *, p: float = 3.0, eps: float = 1e-6, learnable: bool = True) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)), requires_grad=learnable)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) feature map -> (B, C)."""
        p = self.p.clamp(min=1.0)  # keep it a mean between average and max pooling
        return F.avg_pool2d(x.clamp(min=self.eps).pow(p), kernel_size=x.shape[-2:]).pow(1.0 / p).flatten(1)
