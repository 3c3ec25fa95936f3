"""DINO loss (paper §3.1 eqs. 1, 3-5; docs/reference.md §4).

    P_s(x') = softmax(g_s(x') / tau_s)                          eq. (1)
    P_t(x)  = softmax((g_t(x) - c) / tau_t)                     teacher, centred and sharpened
    L = 1/|pairs| * sum_{x in globals} sum_{x' in V, x' != x} H(P_t(x), P_s(x')),   H(a, b) = -sum a log b   eq. (5)

eq. (5) is a sum; like DINO's code we divide by the number of (x, x') pairs so the value does not depend on
the number of crops, and average over the batch. The centre c is an EMA of the teacher's batch mean,
updated *after* the loss (momentum 0.9); centring and sharpening together avoid collapse.

Centre at step 0: DINO starts c at 0. Then the first targets are the sharpened outputs of the teacher (equal to
the student at init) *uncentred*: peaked on the prototypes every image of a random network shares, so the
teacher entropy h(P_t) starts low and rises by about a nat over the ~20 steps (momentum 0.9) the EMA needs to
catch up. In a long run that transient is invisible (DINO's own ViT-S log rises from epoch 0 to 1 and then
falls, facebookresearch/dino#76); in a run of a few dozen steps it is the whole logged curve, so the loss
seems to rise while the KL term falls. ``center_init="first_batch"`` starts c at the first teacher batch's
mean (an EMA started at its first sample, as a bias-corrected EMA would be), so the logged loss measures the
optimisation from step 1. ``"zeros"`` is DINO's choice.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn


CENTERINGS = ("ema", "sinkhorn")


def koleo_loss(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """DINOv2's KoLeo regulariser (Sablayrolles et al. 2019, "Spreading vectors"): -mean_i log(d_i), d_i the
    distance from L2-normalised row i to its nearest other row. (B, D) -> scalar. It grows without bound as
    the rows of a batch come together, so it keeps the features from collapsing to a point, which Sinkhorn
    targets alone do not: identical rows get uniform targets and a zero KL (pretraining/README.md)."""
    if len(x) < 2:
        raise ValueError("KoLeo needs at least 2 rows")
    x = F.normalize(x.float(), dim=-1, eps=eps)
    with torch.no_grad():
        dots = x @ x.T
        dots.fill_diagonal_(-2.0)  # never its own neighbour
        nearest = dots.argmax(dim=1)
    d = (x - x[nearest]).norm(dim=-1)
    return -torch.log(d + eps).mean()


@torch.no_grad()
def sinkhorn_knopp(logits: torch.Tensor, *, temp: float, iters: int = 3) -> torch.Tensor:
    """Teacher targets by Sinkhorn-Knopp (SwAV; DINOv2's teacher centering): exp(logits / temp) rescaled, row
    and column in turn, until every prototype carries an equal share of the batch and every image sums to 1.
    (B, K) logits -> (B, K) targets, rows summing to 1. Computed in log space (exp(logit / 0.04) overflows and
    underflows); the prototype sums run over every process of a distributed batch."""
    log_q = logits.float().T / temp  # (K, B)
    k, b_local = log_q.shape
    world = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
    b = b_local * world
    for _ in range(iters):
        log_q -= _logsumexp_over_batch(log_q, world) + math.log(k)  # each prototype: 1/K of the mass
        log_q -= torch.logsumexp(log_q, dim=0, keepdim=True) + math.log(b)  # each image: 1/B of the mass
    return (log_q + math.log(b)).exp().T


def _logsumexp_over_batch(log_q: torch.Tensor, world: int) -> torch.Tensor:
    """log sum_b exp(log_q[:, b]) over the images of every process: (K, 1)."""
    if world == 1:
        return torch.logsumexp(log_q, dim=1, keepdim=True)
    m = log_q.max(dim=1, keepdim=True).values
    dist.all_reduce(m, op=dist.ReduceOp.MAX)
    total = (log_q - m).exp().sum(dim=1, keepdim=True)
    dist.all_reduce(total)
    return total.log() + m


class DINOLoss(nn.Module):
    """Cross-entropy between centred/sharpened teacher views and student views, all pairs but same view.

    Args (keyword-only):
        out_dim: K.
        student_temp: tau_s (0.1).
        center_momentum: EMA momentum of the centre (0.9).
        center_init: "zeros" (DINO) or "first_batch" (c starts at the first teacher batch's mean; module doc).
        centering: "ema" (DINO: subtract the centre c, then softmax at tau_t) or "sinkhorn" (DINOv2: the
            targets of the batch's global views by Sinkhorn-Knopp at tau_t, equal mass per prototype, so no
            prototype can take the whole batch; c is still tracked for the monitors).
        sinkhorn_queue: with "sinkhorn", also balance over this many past teacher rows (SwAV's queue for
            small batches: a batch of 64 global views cannot spread over K = 1024 prototypes, a window of
            past batches can). The current rows' targets are used; the queue is a buffer, so it resumes.
    After each call ``last_teacher_entropy`` holds h(P_t) of that call's targets (nats, log K if uniform):
    the loss is h(P_t) + KL(P_t || P_s), and DINO's paper (§5.3, Fig. 7) tells collapse apart by the two terms
    (uniform: h -> log K; one prototype: h -> 0; the KL goes to 0 in both). ``last_mean_entropy`` holds
    h(mean_batch P_t), the entropy of the batch's average target: near log K while the images spread over the
    prototypes, near 0 when they all pick one. No collapse = h(P_t) well below log K *and* h(mean P_t) high.
    """

    def __init__(self, *, out_dim: int, student_temp: float = 0.1, center_momentum: float = 0.9,
                 center_init: str = "zeros", centering: str = "ema", sinkhorn_iters: int = 3,
                 sinkhorn_queue: int = 0) -> None:
        super().__init__()
        if center_init not in ("zeros", "first_batch"):
            raise ValueError(f"center_init={center_init!r} is not valid; choose one of ['zeros', 'first_batch']")
        if centering not in CENTERINGS:
            raise ValueError(f"centering={centering!r} is not valid; choose one of {list(CENTERINGS)}")
        self.centering, self.sinkhorn_iters = centering, sinkhorn_iters
        self.student_temp = student_temp
        self.center_momentum = center_momentum
        self.center_init = center_init
        self.register_buffer("center", torch.zeros(1, out_dim))
        self.register_buffer("center_initialized", torch.tensor(center_init == "zeros"))
        if sinkhorn_queue < 0 or (sinkhorn_queue and centering != "sinkhorn"):
            raise ValueError(f"sinkhorn_queue={sinkhorn_queue} needs centering='sinkhorn' and must be >= 0")
        self.register_buffer("queue", torch.zeros(sinkhorn_queue, out_dim))
        self.register_buffer("queue_filled", torch.tensor(0))
        self.last_teacher_entropy: float = float("nan")
        self.last_mean_entropy: float = float("nan")

    def forward(
        self,
        *,
        student_output: Sequence[torch.Tensor],
        teacher_output: Sequence[torch.Tensor],
        teacher_temp: float,
    ) -> torch.Tensor:
        """``student_output``: one (B, K) tensor per view, the global views first in the teacher's order;
        ``teacher_output``: one (B, K) tensor per global view. Updates the centre as a side effect."""
        if len(teacher_output) > len(student_output):
            raise ValueError("the student must see every view the teacher sees (global views first)")
        if not bool(self.center_initialized):
            self.center.copy_(self._batch_mean(torch.cat([t.detach().float() for t in teacher_output])))
            self.center_initialized.fill_(True)
        if self.centering == "sinkhorn":
            n = len(teacher_output)
            cur = torch.cat([t.detach().float() for t in teacher_output])
            filled = int(self.queue_filled)
            rows = torch.cat([self.queue[:filled], cur]) if filled else cur
            teacher_probs = list(sinkhorn_knopp(rows, temp=teacher_temp, iters=self.sinkhorn_iters)[-len(cur):].chunk(n))
            if len(self.queue):  # newest first; the oldest rows drop out
                q = len(self.queue)
                self.queue.copy_(torch.cat([cur, self.queue])[:q])
                self.queue_filled.fill_(min(filled + len(cur), q))
        else:
            teacher_probs = [F.softmax((t.float() - self.center) / teacher_temp, dim=-1).detach() for t in teacher_output]
        student_logp = [F.log_softmax(s.float() / self.student_temp, dim=-1) for s in student_output]
        total, n_pairs = 0.0, 0
        for it, p_t in enumerate(teacher_probs):
            for iv, logp_s in enumerate(student_logp):
                if iv == it:  # x' != x: a view is not its own target
                    continue
                total = total + torch.sum(-p_t * logp_s, dim=-1).mean()
                n_pairs += 1
        if n_pairs == 0:
            raise ValueError("no (teacher, student) view pairs: give at least 2 views")
        with torch.no_grad():
            self.last_teacher_entropy = float(torch.stack(
                [-(p * torch.log(p.clamp_min(1e-12))).sum(dim=-1).mean() for p in teacher_probs]).mean())
            mean_p = torch.cat(teacher_probs).mean(dim=0)
            self.last_mean_entropy = float(-(mean_p * torch.log(mean_p.clamp_min(1e-12))).sum())
        self.update_center(torch.cat([t.detach().float() for t in teacher_output]))
        return total / n_pairs

    @torch.no_grad()
    def update_center(self, teacher_output: torch.Tensor) -> None:
        """c <- m c + (1 - m) mean(teacher batch), averaged across processes when distributed."""
        batch_center = self._batch_mean(teacher_output)
        self.center.mul_(self.center_momentum).add_(batch_center * (1 - self.center_momentum))

    @staticmethod
    def _batch_mean(teacher_output: torch.Tensor) -> torch.Tensor:
        total = teacher_output.sum(dim=0, keepdim=True)
        n = torch.tensor(float(len(teacher_output)), device=teacher_output.device)
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(total)
            dist.all_reduce(n)
        return total / n
