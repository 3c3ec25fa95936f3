"""GeM, triplet loss, mining and Recall@K on hand-made cases (pretraining/vpr)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pretraining.vpr.gem import GeM
from pretraining.vpr.loss import TripletMarginLoss
from pretraining.vpr.mining import hardest, negative_mask, positive_mask
from pretraining.vpr.recall import recall_at_k


def test_gem_equals_direct_formula(rng):
    x = torch.tensor(rng.uniform(0, 2, size=(2, 3, 4, 5)), dtype=torch.float32)
    p = 3.0
    direct = np.array([[np.mean(np.maximum(x[b, c].numpy(), 1e-6) ** p) ** (1 / p) for c in range(3)] for b in range(2)])
    np.testing.assert_allclose(GeM(p=p)(x).detach().numpy(), direct, rtol=1e-5)
    torch.testing.assert_close(GeM(p=1.0)(x), x.mean(dim=(2, 3)))
    assert GeM().p.requires_grad


def test_triplet_loss_hand_case():
    q, pos = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]])  # d(q, p) = sqrt 2
    negs = torch.tensor([[[-1.0, 0.0], [1.0, 0.1]]])  # d = 2 (inactive at margin 0.1), 0.1 (active)
    loss = TripletMarginLoss(margin=0.1)(query=q, positive=pos, negatives=negs)
    assert loss.item() == pytest.approx((0 + (math.sqrt(2) - 0.1 + 0.1)) / 2, rel=1e-5)
    assert TripletMarginLoss().margin == pytest.approx(math.sqrt(0.1))


def test_masks_from_poses_drive_and_heading():
    poses = np.array([[0, 0, 0], [2, 0, 0.1], [2, 0, math.pi], [1, 0, 0], [40, 0, 0], [0, 0, 0]], dtype=float)
    towns = np.array(["Town01"] * 5 + ["Town03"])
    eps = np.array([0, 1, 1, 0, 1, 1])
    pos = positive_mask(poses, poses, query_towns=towns, db_towns=towns, query_episodes=eps, db_episodes=eps,
                        radius_m=3.0, max_yaw_rad=np.deg2rad(30))
    # frame 1: near, same heading, other drive -> positive; 2: facing back; 3: same drive; 5: other town
    assert pos[0].tolist() == [False, True, False, False, False, False]
    neg = negative_mask(poses, poses, query_towns=towns, db_towns=towns, radius_m=25.0)
    assert neg[0].tolist() == [False, False, False, False, True, True]


def test_mining_picks_the_hardest_negative():
    q = torch.tensor([[1.0, 0.0]])
    db = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.9, 0.1], [0.6, 0.4], [-1.0, 0.0]])
    neg = np.array([[False, True, False, True, True]])  # db 0 and 2 are not negatives
    assert hardest(q, db, neg, n=1).tolist() == [[3]]
    assert hardest(q, db, neg, n=3).tolist() == [[3, 1, 4]]
    assert hardest(q, db, np.array([[False, False, False, False, True]]), n=2).tolist() == [[4, 4]]
    with pytest.raises(ValueError):
        hardest(q, db, np.zeros((1, 5), bool), n=1)


def test_recall_at_k_hand_case():
    db = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    queries = torch.tensor([[0.9, 0.1], [0.1, 0.9], [0.0, -1.0]])
    positives = np.array([
        [True, False, False, False],  # db 0 is the nearest: a hit from K = 1
        [False, False, True, False],  # order by distance 1, 0, 2, 3: db 2 is 3rd, a hit from K = 3
        [False, False, False, False],  # no true positive in the database: left out
    ])
    assert recall_at_k(queries, db, positives, ks=(1, 2, 3)) == {1: 0.5, 2: 0.5, 3: 1.0}
    with pytest.raises(ValueError, match="shape"):
        recall_at_k(queries, db, positives[:2])
