"""Triplet margin loss for place recognition (docs/reference.md §5).

    L = mean_j max(0, ||q - p|| - ||q - n_j|| + m)

on L2-normalised descriptors. m = sqrt(0.1) ~ 0.316 as VPRPre's SegVPR encoder; NetVLAD practice uses 0.1.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class TripletMarginLoss(nn.Module):
    def __init__(self, *, margin: float = math.sqrt(0.1)) -> None:
        super().__init__()
        self.margin = margin

    def forward(self, *, query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor) -> torch.Tensor:
        """query, positive: (B, D); negatives: (B, N, D). Mean over the B * N triplets."""
        d_pos = (query - positive).norm(dim=-1, keepdim=True)  # (B, 1)
        d_neg = (query[:, None, :] - negatives).norm(dim=-1)  # (B, N)
        return torch.relu(d_pos - d_neg + self.margin).mean()
