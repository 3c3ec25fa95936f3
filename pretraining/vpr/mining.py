"""Positives, negatives and hard-negative mining from poses (docs/reference.md §5; NetVLAD's weak supervision).

A positive is the same place seen on a *different drive*: same town, within ``radius_m`` and a similar
heading (a camera facing the other way sees another place). A negative is far away (> ``radius_m``, 25 m
by default) or in another town. Among positives NetVLAD takes the one nearest in descriptor space; among
negatives the hardest (nearest in descriptor space), which is what makes the triplet loss informative.
"""

from __future__ import annotations

import numpy as np
import torch


def _yaw_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.arctan2(np.sin(a - b), np.cos(a - b)))


def positive_mask(
    query_poses: np.ndarray, db_poses: np.ndarray, *, query_towns: np.ndarray, db_towns: np.ndarray,
    query_episodes: np.ndarray | None = None, db_episodes: np.ndarray | None = None,
    radius_m: float = 3.0, max_yaw_rad: float = np.deg2rad(30.0),
) -> np.ndarray:
    """(Q, N) bool: db frame j is a positive of query i. Poses are (x [m], y [m], yaw [rad]).

    With episodes given, frames of the query's own drive are never positives.
    """
    d = np.linalg.norm(query_poses[:, None, :2] - db_poses[None, :, :2], axis=-1)
    mask = (d <= radius_m) & (_yaw_diff(query_poses[:, None, 2], db_poses[None, :, 2]) <= max_yaw_rad)
    mask &= query_towns[:, None] == db_towns[None, :]
    if query_episodes is not None and db_episodes is not None:
        mask &= query_episodes[:, None] != db_episodes[None, :]
    return mask


def negative_mask(
    query_poses: np.ndarray, db_poses: np.ndarray, *, query_towns: np.ndarray, db_towns: np.ndarray, radius_m: float = 25.0,
) -> np.ndarray:
    """(Q, N) bool: db frame j is farther than ``radius_m`` from query i, or in another town."""
    d = np.linalg.norm(query_poses[:, None, :2] - db_poses[None, :, :2], axis=-1)
    return (d > radius_m) | (query_towns[:, None] != db_towns[None, :])


def hardest(query_desc: torch.Tensor, db_desc: torch.Tensor, mask: np.ndarray | torch.Tensor, *, n: int) -> torch.Tensor:
    """(Q, n) indices of the ``n`` db descriptors nearest to each query among ``mask``'s True entries.

    Rows with fewer than n candidates repeat their nearest one; a row without any raises ValueError.
    """
    mask = torch.as_tensor(mask, dtype=torch.bool)
    if not bool(mask.any(dim=1).all()):
        raise ValueError("some queries have no candidate in the mask; filter them out first")
    dist = torch.cdist(query_desc.float(), db_desc.float())
    dist = dist.masked_fill(~mask, float("inf"))
    k = min(n, dist.shape[1])
    vals, idx = dist.topk(k, dim=1, largest=False)
    first = idx[:, :1].expand_as(idx)
    idx = torch.where(torch.isinf(vals), first, idx)  # fewer candidates than n: reuse the hardest
    if k < n:
        idx = torch.cat([idx, idx[:, :1].expand(-1, n - k)], dim=1)
    return idx
