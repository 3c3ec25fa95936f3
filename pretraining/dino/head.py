"""DINO projection head h (docs/reference.md §4): MLP (GELU; BatchNorm optional) -> L2 normalise -> weight-normalised K-way layer."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class WeightNormLinear(nn.Module):
    """y = g * x @ (v / ||v||)^T, one norm g per output unit (weight normalisation, no bias).

    DINO fixes g = 1 (``norm_last_layer``) which stabilises training; it is then a buffer-like parameter
    without gradient.
    """

    def __init__(self, *, in_dim: int, out_dim: int, norm_frozen: bool = True) -> None:
        super().__init__()
        self.weight_v = nn.Parameter(torch.empty(out_dim, in_dim))
        nn.init.trunc_normal_(self.weight_v, std=0.02)
        self.weight_g = nn.Parameter(torch.ones(out_dim, 1), requires_grad=not norm_frozen)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight_g * F.normalize(self.weight_v, dim=1))


class DINOHead(nn.Module):
    """Backbone feature -> K logits g_theta(x) (paper eq. 1 takes their softmax).

    Args (keyword-only):
        in_dim: backbone feature size (512 resnet18/34, 2048 resnet50).
        out_dim: K prototypes (DINO 65536; a few thousand on CPU).
        hidden_dim: MLP width (2048). bottleneck_dim: size before the last layer (256).
        n_layers: MLP layers including the bottleneck projection (3).
        norm_last_layer: freeze the last layer's norm at 1.
        use_bn: BatchNorm after each hidden layer (DINO's ``use_bn_in_head``; off by default there). With a
            ResNet on a small pool it keeps the embeddings of a batch apart while the backbone is still near
            its random init, where without it every image picks the same few prototypes
            (pretraining/README.md, "DINO on CPU").
    """

    def __init__(
        self, *, in_dim: int, out_dim: int = 65536, hidden_dim: int = 2048, bottleneck_dim: int = 256,
        n_layers: int = 3, norm_last_layer: bool = True, use_bn: bool = False,
    ) -> None:
        super().__init__()
        if n_layers < 1:
            raise ValueError(f"n_layers must be >= 1, got {n_layers}")
        dims = [in_dim] + [hidden_dim] * (n_layers - 1) + [bottleneck_dim]
        layers: list[nn.Module] = []
        for i in range(n_layers):
            layers.append(nn.Linear(dims[i], dims[i + 1]))
            if i < n_layers - 1:
                if use_bn:
                    layers.append(nn.BatchNorm1d(dims[i + 1]))
                layers.append(nn.GELU())
        self.mlp = nn.Sequential(*layers)
        for m in self.mlp:
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        self.last_layer = WeightNormLinear(in_dim=bottleneck_dim, out_dim=out_dim, norm_frozen=norm_last_layer)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """The L2-normalised bottleneck z, before the prototypes."""
        return F.normalize(self.mlp(x), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.last_layer(self.embed(x))
