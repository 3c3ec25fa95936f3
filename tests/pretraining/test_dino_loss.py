"""DINOLoss against a direct transcription of the paper's eq. (5), and its centering (pretraining/dino/loss.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pretraining.dino.head import DINOHead
from pretraining.dino.loss import DINOLoss, koleo_loss


def _eq5_oracle(student, teacher, center, tau_s, tau_t):
    """sum over teacher views x and student views x' != x of H(P_t(x), P_s(x')), per image, averaged over
    the batch and divided by the number of pairs; plain loops over numpy, eq. (1) softmax written out."""
    def softmax(v, tau):
        e = np.exp((v - v.max()) / tau)
        return e / e.sum()

    B = student[0].shape[0]
    total, pairs = 0.0, 0
    for it, t in enumerate(teacher):
        for iv, s in enumerate(student):
            if iv == it:
                continue
            pairs += 1
            for b in range(B):
                p_t = softmax(t[b] - center, tau_t)
                p_s = softmax(s[b], tau_s)
                total += -sum(p_t[k] * math.log(p_s[k]) for k in range(len(p_t))) / B
    return total / pairs


def test_loss_equals_eq5_oracle(rng):
    K, B = 7, 3
    student = [rng.normal(size=(B, K)) for _ in range(5)]  # 2 global + 3 local views
    teacher = [rng.normal(size=(B, K)) for _ in range(2)]
    loss_fn = DINOLoss(out_dim=K, student_temp=0.1)
    center = rng.normal(size=K) * 0.1
    loss_fn.center.copy_(torch.tensor(center)[None])
    got = loss_fn(student_output=[torch.tensor(s) for s in student], teacher_output=[torch.tensor(t) for t in teacher],
                  teacher_temp=0.04)
    assert got.item() == pytest.approx(_eq5_oracle(student, teacher, center, 0.1, 0.04), rel=1e-5)


def test_center_is_ema_of_teacher_mean(rng):
    loss_fn = DINOLoss(out_dim=4, center_momentum=0.9)
    t = [torch.tensor(rng.normal(size=(6, 4)), dtype=torch.float32) for _ in range(2)]
    s = [torch.zeros(6, 4) for _ in range(2)]
    loss_fn(student_output=s, teacher_output=t, teacher_temp=0.04)
    expected = 0.1 * torch.cat(t).mean(dim=0)
    torch.testing.assert_close(loss_fn.center[0], expected)
    loss_fn(student_output=s, teacher_output=t, teacher_temp=0.04)
    torch.testing.assert_close(loss_fn.center[0], 0.9 * expected + 0.1 * torch.cat(t).mean(dim=0))


def test_no_gradient_reaches_the_teacher(rng):
    student_out = [torch.randn(4, 8, requires_grad=True) for _ in range(3)]
    teacher_out = [torch.randn(4, 8, requires_grad=True) for _ in range(2)]
    DINOLoss(out_dim=8)(student_output=student_out, teacher_output=teacher_out, teacher_temp=0.04).backward()
    assert all(t.grad is None for t in teacher_out) and all(s.grad is not None for s in student_out)


def test_head_shapes_l2_bottleneck_and_frozen_norm():
    head = DINOHead(in_dim=16, out_dim=32, hidden_dim=24, bottleneck_dim=8)
    y = head(torch.randn(5, 16))
    assert y.shape == (5, 32) and y.abs().max() <= 1.0 + 1e-5  # unit features x unit prototypes: cosines
    assert not head.last_layer.weight_g.requires_grad
    assert any(isinstance(m, torch.nn.GELU) for m in head.mlp)


def test_first_batch_centre_init_then_ema(rng):
    t = [torch.tensor(rng.normal(size=(6, 4)), dtype=torch.float32) for _ in range(2)]
    s = [torch.zeros(6, 4) for _ in range(2)]
    loss_fn = DINOLoss(out_dim=4, center_momentum=0.9, center_init="first_batch")
    first = loss_fn(student_output=s, teacher_output=t, teacher_temp=0.04)
    mean = torch.cat(t).mean(dim=0)
    torch.testing.assert_close(loss_fn.center[0], mean)  # c_0 = mean, then the EMA step keeps it there
    oracle = DINOLoss(out_dim=4)
    oracle.center.copy_(mean[None])
    torch.testing.assert_close(first, oracle(student_output=s, teacher_output=t, teacher_temp=0.04))  # loss used c_0
    t2 = [x + 1 for x in t]
    loss_fn(student_output=s, teacher_output=t2, teacher_temp=0.04)
    torch.testing.assert_close(loss_fn.center[0], 0.9 * mean + 0.1 * torch.cat(t2).mean(dim=0))
    resumed = DINOLoss(out_dim=4, center_init="first_batch")
    resumed.load_state_dict(loss_fn.state_dict())  # a resumed run does not re-initialise its centre
    assert bool(resumed.center_initialized)


def test_teacher_entropy_plus_kl_is_the_loss(rng):
    s = [torch.tensor(rng.normal(size=(3, 5)), dtype=torch.float32) for _ in range(3)]
    t = [torch.tensor(rng.normal(size=(3, 5)), dtype=torch.float32) for _ in range(2)]
    loss_fn = DINOLoss(out_dim=5)
    loss = loss_fn(student_output=s, teacher_output=t, teacher_temp=0.04)
    kl = 0.0
    for it in range(2):
        p_t = torch.softmax(t[it] / 0.04, dim=-1)
        for iv in range(3):
            if iv != it:
                kl += (p_t * (p_t.log() - torch.log_softmax(s[iv] / 0.1, dim=-1))).sum(-1).mean() / 4
    assert loss.item() == pytest.approx(loss_fn.last_teacher_entropy + kl.item(), rel=1e-5)


def test_sinkhorn_targets_give_every_prototype_an_equal_share_even_when_one_logit_dominates():
    from pretraining.dino.loss import sinkhorn_knopp

    logits = torch.randn(64, 32, generator=torch.Generator().manual_seed(0))
    logits[:, 0] += 5.0  # a teacher whose every image prefers prototype 0 (the collapse EMA centring must undo)
    q = sinkhorn_knopp(logits, temp=0.04, iters=10)
    assert torch.allclose(q.sum(dim=1), torch.ones(64), atol=1e-5)  # one distribution per image
    share = q.sum(dim=0) / 64
    assert float(share[0]) < 1.5 / 32  # the preferred prototype gets about its 1/K share, not the batch
    assert float(share.max()) < 3.0 / 32  # at tau_t 0.04, 10 iterations equalise to within a few times 1/K
    assert int(q.argmax(dim=1).unique().numel()) > 16  # the images spread over the prototypes


def test_sinkhorn_centering_in_the_loss_is_finite_and_names_bad_choices():
    loss = DINOLoss(out_dim=16, centering="sinkhorn")
    views = [torch.randn(8, 16) for _ in range(3)]
    value = loss(student_output=views, teacher_output=views[:2], teacher_temp=0.04)
    assert torch.isfinite(value) and 0.0 < loss.last_teacher_entropy < math.log(16)
    with pytest.raises(ValueError, match="ema.*sinkhorn"):
        DINOLoss(out_dim=16, centering="mean")


def test_sinkhorn_queue_balances_over_past_batches_and_resumes():
    g = torch.Generator().manual_seed(0)
    loss = DINOLoss(out_dim=64, centering="sinkhorn", sinkhorn_queue=48)
    batches = [[torch.randn(8, 64, generator=g) for _ in range(3)] for _ in range(4)]
    for views in batches[:3]:
        loss(student_output=views, teacher_output=views[:2], teacher_temp=0.04)
    assert int(loss.queue_filled) == 48  # 3 batches x 2 global views x 8 rows, capped at 48
    newest = torch.cat([t.float() for t in batches[2][:2]])
    assert torch.equal(loss.queue[:16], newest)  # newest first
    back = DINOLoss(out_dim=64, centering="sinkhorn", sinkhorn_queue=48)
    back.load_state_dict(loss.state_dict())  # a resumed run has the same window
    a = loss(student_output=batches[3], teacher_output=batches[3][:2], teacher_temp=0.04)
    b = back(student_output=batches[3], teacher_output=batches[3][:2], teacher_temp=0.04)
    assert torch.equal(a, b)
    plain = DINOLoss(out_dim=64, centering="sinkhorn")
    c = plain(student_output=batches[3], teacher_output=batches[3][:2], teacher_temp=0.04)
    assert not torch.allclose(a, c)  # the window changes the targets
    with pytest.raises(ValueError, match="sinkhorn"):
        DINOLoss(out_dim=16, centering="ema", sinkhorn_queue=8)


def test_koleo_is_minus_mean_log_nearest_neighbour_distance_and_pushes_rows_apart():
    x = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.1]])
    u = torch.nn.functional.normalize(x, dim=-1)
    nearest = [float((u[0] - u[2]).norm()), float((u[1] - u[2]).norm()), float((u[2] - u[0]).norm())]
    assert koleo_loss(x).item() == pytest.approx(-np.mean(np.log(nearest)), rel=1e-5)
    assert koleo_loss(x * 7.0).item() == pytest.approx(koleo_loss(x).item(), rel=1e-5)  # on the unit sphere
    g = torch.Generator().manual_seed(0)
    near = (torch.ones(16, 8) + 1e-2 * torch.randn(16, 8, generator=g)).requires_grad_(True)
    spread = torch.randn(16, 8, generator=g)
    assert koleo_loss(near).item() > koleo_loss(spread).item() + 2.0  # a batch meeting in a point costs most
    before = koleo_loss(near)
    before.backward()
    with torch.no_grad():
        after = koleo_loss(near - 1e-3 * near.grad)
    assert after < before  # its gradient spreads the rows
    with pytest.raises(ValueError, match="2 rows"):
        koleo_loss(torch.ones(1, 4))
