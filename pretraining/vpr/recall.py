"""Recall@K for place recognition (docs/reference.md §5): the share of queries with a true positive among the K
database frames nearest in descriptor space. Queries without any true positive in the database are left out,
as in the standard VPR benchmarks."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch


def recall_at_k(
    query_desc: torch.Tensor, db_desc: torch.Tensor, positives: np.ndarray, *, ks: Sequence[int] = (1, 5, 10)
) -> dict[int, float]:
    """``positives``: (Q, N) bool, true positives of each query. Returns {k: recall in [0, 1]}."""
    positives = np.asarray(positives, dtype=bool)
    if positives.shape != (len(query_desc), len(db_desc)):
        raise ValueError(f"positives has shape {positives.shape}, expected (queries, database) = "
                         f"{(len(query_desc), len(db_desc))}")
    keep = positives.any(axis=1)
    if not keep.any():
        raise ValueError("no query has a true positive in the database; widen the radius or collect revisits")
    dist = torch.cdist(query_desc[torch.as_tensor(keep)].float(), db_desc.float())
    order = dist.argsort(dim=1).numpy()
    pos = positives[keep]
    hit_rank = np.array([np.flatnonzero(pos[i][order[i]])[0] for i in range(len(order))])  # first true positive
    return {int(k): float(np.mean(hit_rank < k)) for k in ks}
