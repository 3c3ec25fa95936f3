"""Oriented-box collision tests (separating axis theorem), vectorised over box pairs."""
from __future__ import annotations

import numpy as np


def obb_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a, b: (N, 4, 2) box corners. True where box a[i] overlaps box b[i] (SAT over the 4 edge normals)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.ndim == 2:
        a, b = a[None], b[None]
    axes = np.concatenate([a[:, 1:3] - a[:, 0:2], b[:, 1:3] - b[:, 0:2]], axis=1)  # (N, 4, 2) edge directions
    axes = np.stack([-axes[..., 1], axes[..., 0]], -1)
    pa = np.einsum("nkd,ncd->nkc", axes, a)
    pb = np.einsum("nkd,ncd->nkc", axes, b)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep.any(-1)


def points_in_box(points: np.ndarray, cx, cy, yaw, length, width, margin=0.0) -> np.ndarray:
    """Which points (N, 2) lie inside the box dilated by margin (walkers as discs of radius margin)."""
    d = np.asarray(points, float) - np.array([cx, cy])
    c, s = np.cos(yaw), np.sin(yaw)
    lon = d[:, 0] * c + d[:, 1] * s
    lat = -d[:, 0] * s + d[:, 1] * c
    return (np.abs(lon) <= length / 2 + margin) & (np.abs(lat) <= width / 2 + margin)
