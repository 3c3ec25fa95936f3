"""Training throughput of DINO and VPR next to plain supervised training of the same backbone, same resolution.

Model compute only (random tensors in place of decoded, augmented frames), so the figure isolates what each
method's step costs: a DINO image is 2 global views through teacher and student plus ``n_local_crops`` local
views through the student, one backward and an EMA update; a VPR query is a triplet tuple of 2 + n_negatives
images (query, positive, negatives) through backbone and GeM, one backward; a supervised image is one view.
"""

from __future__ import annotations

import copy
import statistics
import time

import torch
import torch.nn.functional as F

from agents.encoders import make_encoder
from pretraining.common import resolve_device
from pretraining.dino.head import DINOHead
from pretraining.dino.loss import DINOLoss
from pretraining.dino.train import DINOModel
from pretraining.supervised import Classifier
from pretraining.vpr.loss import TripletMarginLoss
from pretraining.vpr.train import VPRNet


def _time_one(fn, *, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - t0


def _time_interleaved(fns: dict, *, steps: int, warmup: int, device: torch.device) -> dict[str, float]:
    """Median seconds per call of each fn, calls interleaved (a, b, a, b, ...) so load from other jobs on a
    shared machine hits both alike; the median ignores the odd stalled step."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(steps):
        for k, fn in fns.items():
            times[k].append(_time_one(fn, device=device))
    return {k: statistics.median(v) for k, v in times.items()}


def measure_throughput(
    *, arch: str = "resnet18", image_size: int = 96, batch_size: int = 32, n_local_crops: int = 4,
    local_size: int | None = None, out_dim: int = 4096, hidden_dim: int = 1024, bottleneck_dim: int = 256,
    n_classes: int = 16, use_bn_in_head: bool = False, vpr_batch_size: int = 8, n_negatives: int = 5,
    steps: int = 3, warmup: int = 1, device: str = "auto", amp: bool = True, seed: int = 0,
) -> dict:
    """Images/s of a DINO training step and of a supervised step (source images per second), medians over
    ``steps`` interleaved steps after ``warmup`` steps of each.

    ``local_size`` defaults to image_size // 2 (DINO's 224/96 ratio rounded). Returns a dict with
    dino_images_per_s, dino_views_per_s, supervised_images_per_s and dino_vs_supervised (ratio).
    """
    dev = resolve_device(device)
    use_amp = amp and dev.type == "cuda"
    local_size = local_size or image_size // 2
    g = torch.Generator().manual_seed(seed)
    globals_ = [torch.randn(batch_size, 3, image_size, image_size, generator=g).to(dev) for _ in range(2)]
    locals_ = [torch.randn(batch_size, 3, local_size, local_size, generator=g).to(dev) for _ in range(n_local_crops)]
    labels = torch.randint(0, n_classes, (batch_size,), generator=g).to(dev)

    backbone = make_encoder("random", arch, seed=seed)
    student = DINOModel(backbone=backbone, head=DINOHead(in_dim=backbone.out_dim, out_dim=out_dim, hidden_dim=hidden_dim,
                                                          bottleneck_dim=bottleneck_dim, use_bn=use_bn_in_head)).to(dev)
    teacher = copy.deepcopy(student).requires_grad_(False)
    loss_fn = DINOLoss(out_dim=out_dim).to(dev)
    opt = torch.optim.AdamW(student.parameters(), lr=1e-4)

    def dino_step() -> None:
        with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=use_amp):
            with torch.no_grad():
                t_out = teacher(globals_)
            loss = loss_fn(student_output=student(globals_ + locals_), teacher_output=t_out, teacher_temp=0.04)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            for p_s, p_t in zip(student.parameters(), teacher.parameters()):
                p_t.mul_(0.996).add_(p_s, alpha=0.004)

    clf = Classifier(backbone=make_encoder("random", arch, seed=seed), n_classes=n_classes).to(dev)
    opt_c = torch.optim.AdamW(clf.parameters(), lr=1e-4)

    def supervised_step() -> None:
        with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=use_amp):
            loss = F.cross_entropy(clf(globals_[0]).float(), labels)
        opt_c.zero_grad(set_to_none=True)
        loss.backward()
        opt_c.step()

    vpr = VPRNet(backbone=make_encoder("random", arch, seed=seed)).to(dev)
    opt_v = torch.optim.Adam(vpr.parameters(), lr=1e-4)
    triplet = TripletMarginLoss()
    tuples = torch.randn(vpr_batch_size * (2 + n_negatives), 3, image_size, image_size, generator=g).to(dev)

    def vpr_step() -> None:
        with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=use_amp):
            d = vpr(tuples).float().view(vpr_batch_size, 2 + n_negatives, -1)
            loss = triplet(query=d[:, 0], positive=d[:, 1], negatives=d[:, 2:])
        opt_v.zero_grad(set_to_none=True)
        loss.backward()
        opt_v.step()

    med = _time_interleaved({"dino": dino_step, "supervised": supervised_step, "vpr": vpr_step}, steps=steps,
                            warmup=warmup, device=dev)
    t_dino, t_sup, t_vpr = med["dino"], med["supervised"], med["vpr"]
    return {
        "arch": arch, "image_size": image_size, "local_size": local_size, "n_local_crops": n_local_crops,
        "batch_size": batch_size, "out_dim": out_dim, "device": str(dev), "steps": steps, "warmup": warmup,
        "dino_step_s_median": t_dino, "supervised_step_s_median": t_sup,
        "dino_images_per_s": batch_size / t_dino, "dino_views_per_s": batch_size * (2 + n_local_crops) / t_dino,
        "supervised_images_per_s": batch_size / t_sup, "dino_vs_supervised": t_sup / t_dino,
        "vpr_batch_size": vpr_batch_size, "n_negatives": n_negatives, "vpr_step_s_median": t_vpr,
        "vpr_queries_per_s": vpr_batch_size / t_vpr, "vpr_images_per_s": vpr_batch_size * (2 + n_negatives) / t_vpr,
    }
