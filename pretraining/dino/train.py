"""DINO self-distillation of a ResNet backbone on pooled driving frames (paper §3.1; docs/reference.md §4).

student g_s = head(backbone), teacher g_t = same architecture, an EMA of the student (eq. 2), no gradient.
Loss: pretraining/dino/loss.py (eq. 5). Monitor: weighted k-NN accuracy of the teacher backbone on held-out
drives (scene classes, pretraining/labels.py). Output folder::

    checkpoint.pth   full training state (resume after a kill: rerun the same command)
    log.csv          one row per step (loss, lr, momentum, teacher temp, collapse stats) + k-NN rows
    loss.png knn.png curves
    encoder.pth      the teacher backbone, agents.encoders checkpoint format, method "dino" ("dino_supinit" with --init supervised)

As DINO's main_dino.py: setup_dino builds the run, train_one_epoch trains one epoch and returns its stats;
the run scaffolding (resume, checkpoints, export) is pretraining/run.py.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from agents.encoders import ARCHS, ResNetBackbone
from pretraining import common
from pretraining.dino.head import DINOHead
from pretraining.dino.loss import DINOLoss, koleo_loss
from pretraining.dino.transform import DINOCrops, DINOPhotometric
from pretraining.labels import scene_class
from pretraining.pool import ImagePool, PoolDataset, image_folder_dataset, split_by_episode
from pretraining.run import TrainingRun, last_step, mean_stats, preset_config
from pretraining.schedules import cosine_schedule, teacher_temp_schedule, warmup_cosine_schedule
from pretraining.transforms import EvalTransform


from carlalite_env.cli import option

_opt = option  # a field with its help text (carlalite_env/cli.py)


@dataclasses.dataclass
class DINOConfig:
    """Options of a DINO run (defaults: the `cpu` preset's scale)."""

    pool: str | None = _opt(None, "image pool folder (pretraining/pool.py) to train on; labels for k-NN come from its scene labels")
    image_folder: str | None = _opt(None, "alternatively an ImageFolder root (root/<class>/<img>); its classes label the k-NN monitor")
    out: str = _opt("runs/dino", "output folder: checkpoint.pth, log.csv, loss.png, knn.png, encoder.pth")
    arch: str = _opt("resnet18", f"backbone, one of {list(ARCHS)}; the paper uses resnet50 for every method")
    init: str = _opt("random", "backbone init before DINO: 'random', 'imagenet' (needs the local torchvision file) or "
                               "'supervised' (the shipped fractal-supervised encoder, the offline stand-in for ImageNet)")
    out_dim: int = _opt(4096, "K, number of prototypes of the head's last layer. DINO: 65536. Larger K helps on big data, costs memory")
    hidden_dim: int = _opt(1024, "head MLP width (DINO 2048)")
    bottleneck_dim: int = _opt(256, "head bottleneck before the weight-normalised last layer (DINO 256)")
    norm_last_layer: bool = _opt(True, "freeze the last layer's weight norm at 1 (DINO default; more stable)")
    use_bn_in_head: bool = _opt(False, "BatchNorm in the head's MLP (DINO's use_bn_in_head). On a small pool with a "
                                       "ResNet it keeps DINO from settling on a few prototypes early")
    global_size: int = _opt(96, "global crop size [px] (DINO 224; the agent sees small images on CPU, docs/reference.md §6)")
    local_size: int = _opt(48, "local crop size [px] (DINO 96)")
    n_local_crops: int = _opt(4, "number of local crops (DINO 8); 0 trains on the 2 global views only")
    global_scale: tuple[float, float] = _opt((0.4, 1.0), "global crop area range; ResNet-50 recipe (0.14, 1)")
    local_scale: tuple[float, float] = _opt((0.05, 0.4), "local crop area range; ResNet-50 recipe (0.05, 0.14)")
    hue: float = _opt(0.1, "colour jitter's hue shift, a share of the colour circle (DINO 0.1); 0 keeps a traffic "
                           "light's red and green apart")
    grayscale_p: float = _opt(0.2, "probability of a grayscale view (DINO 0.2); 0 keeps colour in every view")
    epochs: int = _opt(30, "passes over the training frames; schedules span all of them")
    max_steps: int | None = _opt(None, "stop after this many optimiser steps in all (schedules still span `epochs`)")
    batch_size: int = _opt(32, "images per step (each gives 2 + n_local_crops views)")
    optimizer: str = _opt("adamw", "'adamw' (DINO's ViT recipe) or 'sgd' (DINO's ResNet-50 recipe, momentum 0.9)")
    lr: float = _opt(5e-4, "peak lr per 256 images; the used lr is lr * batch_size / 256 (DINO's linear scaling rule)")
    min_lr: float = _opt(1e-6, "lr at the end of the cosine decay")
    warmup_epochs: float = _opt(1.0, "linear lr warm-up length [epochs]")
    weight_decay: float = _opt(0.04, "weight decay (DINO ViT 0.04, ResNet-50 1e-4); not applied to biases and norms")
    momentum_teacher: float = _opt(0.996, "teacher EMA momentum at step 0, cosine to 1 (eq. 2). Raise to 0.9995 for small batches")
    student_temp: float = _opt(0.1, "tau_s (eq. 1)")
    teacher_temp: float = _opt(0.04, "tau_t after warm-up; above 0.07 training tends to collapse")
    warmup_teacher_temp: float = _opt(0.04, "tau_t at step 0 (DINO warms 0.04 -> 0.07 on long runs)")
    warmup_teacher_temp_epochs: float = _opt(0.0, "teacher temperature warm-up length [epochs]")
    center_momentum: float = _opt(0.9, "momentum of the teacher-output centre (centering against collapse)")
    centering: str = _opt("ema", "'ema' (DINO: subtract an EMA centre) or 'sinkhorn' (DINOv2: Sinkhorn-Knopp targets, "
                                 "equal mass per prototype in each batch; robust against few-prototype collapse)")
    sinkhorn_queue: int = _opt(0, "with --centering sinkhorn: also balance the targets over this many past teacher "
                                  "rows (SwAV's queue; a small batch cannot spread over K prototypes); 0: the batch only")
    center_init: str = _opt("first_batch", "centre at step 0: 'first_batch' (mean of the first teacher batch) or "
                                           "'zeros' (DINO). With zeros the logged loss of a short run rises for ~20 "
                                           "steps while the centre catches up (pretraining/dino/loss.py)")
    koleo_weight: float = _opt(0.0, "weight of DINOv2's KoLeo term on the student's two global views (DINOv2: 0.1; "
                                    "--koleo-on picks the features); spreads a batch so it cannot meet in a point")
    koleo_on: str = _opt("backbone", "what KoLeo spreads: 'backbone' (DINOv2: the pooled feature) or 'bottleneck' (the "
                                     "head's z before the prototypes, where a small-pool run collapses)")
    clip_grad: float = _opt(3.0, "max gradient norm per parameter tensor (DINO clips each at 3.0); 0 disables")
    freeze_last_layer_epochs: float = _opt(1.0, "keep the head's last layer fixed this long [epochs] (DINO: 1)")
    held_out_fraction: float = _opt(0.2, "fraction of drives (episodes) held out for the k-NN monitor")
    knn_every_epochs: int = _opt(1, "run the k-NN monitor every this many epochs (and at the end)")
    knn_every_steps: int = _opt(0, "also run it every this many steps (0: only per epoch); for curves of short runs")
    knn_k: int = _opt(20, "k of the weighted k-NN monitor (DINO eval_knn uses 20)")
    knn_temp: float = _opt(0.07, "temperature of the k-NN vote weights")
    knn_max_frames: int = _opt(0, "cap the k-NN bank and query sets at this many frames each (a fixed random subset, "
                                  "by seed): the monitor's cost on a big pool; 0 uses every frame")
    eval_size: int = _opt(96, "shorter side [px] of frames for the k-NN monitor (use the agent's image_size)")
    ckpt_every_steps: int = _opt(100, "write checkpoint.pth every this many steps (and at each epoch end)")
    num_workers: int = _opt(0, "DataLoader workers; 0 on a 2-core CPU (augmentation then shares the core)")
    device: str = _opt("auto", "'auto' (cuda if available), 'cpu', 'cuda', 'cuda:1', ...")
    amp: bool = _opt(True, "mixed precision (float16 autocast + GradScaler) when on CUDA; ignored on CPU")
    seed: int = _opt(0, "seed of init, data order and held-out split")


PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_doc="resnet18, 64/32 px, 2 local crops, K 512: a couple of minutes on 2 CPU cores",
                  arch="resnet18", out_dim=512, hidden_dim=256, bottleneck_dim=64, global_size=64, local_size=32,
                  n_local_crops=2, epochs=4, batch_size=16, lr=2e-3, warmup_epochs=0.5, momentum_teacher=0.996,
                  eval_size=64, ckpt_every_steps=20),
    "cpu": dict(_doc="resnet18, 72/32 px, 2 local crops, K 4096, 1 epoch of batch 16 with k-NN every 60 steps: "
                     "9 min (539 s) on a 5000-frame pool, 2 shared CPU cores (pretraining/README.md)",
                arch="resnet18", out_dim=4096, hidden_dim=1024, bottleneck_dim=256, global_size=72, local_size=32,
                n_local_crops=2, epochs=1, batch_size=16, lr=2e-3, warmup_epochs=0.2, freeze_last_layer_epochs=0.25,
                momentum_teacher=0.996, eval_size=72, knn_every_steps=60, ckpt_every_steps=20),
    "lite": dict(_doc="resnet18, 64/32 px, 4 local crops, K 1024, BN head, Sinkhorn-Knopp centering, batch 32, AdamW "
                      "3e-4, teacher EMA 0.99, 4 epochs: the shipped DINO encoder; 71 min on a 16000-frame pool "
                      "with the 2 cores shared (pretraining/README.md, 'DINO on CPU')",
                 arch="resnet18", out_dim=1024, hidden_dim=1024, bottleneck_dim=128, global_size=64, local_size=32,
                 n_local_crops=4, global_scale=(0.25, 1.0), local_scale=(0.05, 0.25), epochs=4, batch_size=32,
                 use_bn_in_head=True, centering="sinkhorn", lr=2.4e-3, min_lr=1e-6, warmup_epochs=0.5,
                 freeze_last_layer_epochs=0.5, momentum_teacher=0.99, teacher_temp=0.04, warmup_teacher_temp=0.04,
                 eval_size=72, knn_every_epochs=1, knn_every_steps=300, knn_max_frames=2000, ckpt_every_steps=50),
    "long": dict(_doc="resnet18, 96/48 px, 4 local crops, K 4096, 30 epochs: hours on 2 CPU cores (not measured)",
                 arch="resnet18", out_dim=4096, hidden_dim=1024, bottleneck_dim=256, global_size=96, local_size=48,
                 n_local_crops=4, epochs=30, batch_size=32),
    "paper": dict(_doc="DINO's ResNet-50 recipe (docs/reference.md §4): 224/96 px, 8 local crops, K 65536, SGD 0.03; needs GPUs",
                  arch="resnet50", out_dim=65536, hidden_dim=2048, bottleneck_dim=256, global_size=224, local_size=96,
                  n_local_crops=8, global_scale=(0.14, 1.0), local_scale=(0.05, 0.14), epochs=100, batch_size=256,
                  optimizer="sgd", lr=0.03, weight_decay=1e-4, warmup_epochs=10, eval_size=224, num_workers=8),
}


def config_from_preset(name: str, **overrides: Any) -> DINOConfig:
    return preset_config(DINOConfig, PRESETS, name, **overrides)


KOLEO_ON = ("backbone", "bottleneck")
DINO_METHODS = ("dino", "dino_supinit")  # what train_dino exports: from a random init / from --init supervised


class DINOModel(nn.Module):
    """backbone f -> head h (paper §3.1: g = h o f); DINO features are the backbone's."""

    def __init__(self, *, backbone: ResNetBackbone, head: DINOHead) -> None:
        super().__init__()
        self.backbone, self.head = backbone, head

    def forward(self, views: list[torch.Tensor]) -> list[torch.Tensor]:
        """One head output per view; views of equal size share a forward pass (as DINO's MultiCropWrapper)."""
        return self.forward_with_features(views)[0]

    def forward_with_features(self, views: list[torch.Tensor], *, features: str = "backbone"
                              ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """(head outputs, features), one of each per view; ``features``: 'backbone' (pooled backbone output) or
        'bottleneck' (the head's L2-normalised z before the prototypes)."""
        if features not in KOLEO_ON:
            raise ValueError(f"features={features!r} is not valid; choose one of {list(KOLEO_ON)}")
        out: list[torch.Tensor] = []
        feats: list[torch.Tensor] = []
        i = 0
        while i < len(views):
            j = i
            while j < len(views) and views[j].shape[-2:] == views[i].shape[-2:]:
                j += 1
            f = self.backbone(torch.cat(views[i:j]))
            z = self.head.embed(f)
            out.extend(self.head.last_layer(z).chunk(j - i))
            feats.extend((f if features == "backbone" else z).chunk(j - i))
            i = j
        return out, feats


def build_datasets(cfg: DINOConfig, *, rng: np.random.Generator) -> tuple[Dataset, Dataset, Dataset]:
    """(train views dataset, k-NN bank dataset, k-NN query dataset), the last two with eval transforms."""
    transform = DINOCrops(global_size=cfg.global_size, local_size=cfg.local_size, n_local_crops=cfg.n_local_crops,
                          global_scale=cfg.global_scale, local_scale=cfg.local_scale)
    eval_t = EvalTransform(size=cfg.eval_size)
    if (cfg.pool is None) == (cfg.image_folder is None):
        raise ValueError("give exactly one of pool= or image_folder=")
    if cfg.pool is not None:
        pool = ImagePool(cfg.pool)
        train_idx, held_idx = split_by_episode(pool, held_out_fraction=cfg.held_out_fraction, rng=rng)
        train = PoolDataset(pool, transform=transform, target=scene_class, indices=train_idx)
        bank = PoolDataset(pool, transform=eval_t, target=scene_class, indices=_cap(train_idx, cfg.knn_max_frames, rng))
        query = PoolDataset(pool, transform=eval_t, target=scene_class, indices=_cap(held_idx, cfg.knn_max_frames, rng))
        return train, bank, query
    full_train = image_folder_dataset(cfg.image_folder, transform=transform)
    full_eval = image_folder_dataset(cfg.image_folder, transform=eval_t)
    perm = rng.permutation(len(full_train))
    n_held = max(1, int(cfg.held_out_fraction * len(perm)))
    held_idx, train_idx = np.sort(perm[:n_held]), np.sort(perm[n_held:])
    return Subset(full_train, train_idx.tolist()), Subset(full_eval, train_idx.tolist()), Subset(full_eval, held_idx.tolist())


def _cap(indices, n: int, rng: np.random.Generator):
    """A sorted random subset of ``n`` indices (all of them when n is 0 or not smaller)."""
    indices = np.asarray(indices)
    if n <= 0 or n >= len(indices):
        return indices
    return np.sort(rng.choice(indices, size=n, replace=False))


def _param_groups(model: nn.Module) -> list[dict]:
    # DINO's get_params_groups: no weight decay on biases and norm parameters.
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if name.endswith(".bias") or p.ndim == 1 else decay).append(p)
    return [{"params": decay}, {"params": no_decay, "weight_decay": 0.0}]


@dataclasses.dataclass(frozen=True, kw_only=True)
class DINOTraining:
    """What setup_dino builds and train_one_epoch trains: the data, student, teacher, loss and optimiser.

    Frozen as a bundle; the modules inside train, and ``run.step`` counts the steps."""

    cfg: DINOConfig
    run: TrainingRun
    train_set: Dataset
    bank_set: Dataset
    query_set: Dataset
    student: DINOModel
    teacher: DINOModel
    loss_fn: DINOLoss
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    photometric: DINOPhotometric
    n_steps_epoch: int
    total_steps: int  # the schedules span all epochs ...
    last_step: int  # ... a run may stop earlier (max_steps)

    def teacher_temp(self, step: int) -> float:
        cfg = self.cfg
        return teacher_temp_schedule(step, warmup_steps=int(cfg.warmup_teacher_temp_epochs * self.n_steps_epoch),
                                     warmup_temp=cfg.warmup_teacher_temp, temp=cfg.teacher_temp)


LOG_FIELDS = ["step", "epoch", "loss", "teacher_entropy", "mean_entropy", "kl", "koleo", "lr", "momentum", "teacher_temp",
              "teacher_std", "teacher_prototypes", "images_per_s", "knn_acc",
              "heldout_entropy", "heldout_mean_entropy", "heldout_prototypes"]


def setup_dino(cfg: DINOConfig) -> DINOTraining:
    """Data, student and EMA teacher, loss, optimiser; resumed from OUT/checkpoint.pth when there is one."""
    if cfg.koleo_on not in KOLEO_ON:
        raise ValueError(f"koleo_on={cfg.koleo_on!r} is not valid; choose one of {list(KOLEO_ON)}")
    run = TrainingRun(cfg)
    rng = np.random.default_rng(cfg.seed)
    train_set, bank_set, query_set = build_datasets(cfg, rng=rng)
    n_steps_epoch = common.steps_per_epoch(len(train_set), cfg.batch_size)
    total_steps = cfg.epochs * n_steps_epoch

    backbone = common.initial_backbone(cfg.arch, cfg.init)
    head = DINOHead(in_dim=backbone.out_dim, out_dim=cfg.out_dim, hidden_dim=cfg.hidden_dim,
                    bottleneck_dim=cfg.bottleneck_dim, norm_last_layer=cfg.norm_last_layer, use_bn=cfg.use_bn_in_head)
    student = DINOModel(backbone=backbone, head=head).to(run.device)
    teacher = copy.deepcopy(student)
    teacher.requires_grad_(False)  # eq. 2: the teacher only moves by EMA
    loss_fn = DINOLoss(out_dim=cfg.out_dim, student_temp=cfg.student_temp, center_momentum=cfg.center_momentum,
                       center_init=cfg.center_init, centering=cfg.centering,
                       sinkhorn_queue=cfg.sinkhorn_queue).to(run.device)
    groups = _param_groups(student)
    if cfg.optimizer == "adamw":
        optimizer = torch.optim.AdamW(groups, lr=0.0, weight_decay=cfg.weight_decay)
    elif cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(groups, lr=0.0, momentum=0.9, weight_decay=cfg.weight_decay)
    else:
        raise ValueError(f"optimizer={cfg.optimizer!r} is not valid; choose one of ['adamw', 'sgd']")
    scaler = torch.amp.GradScaler("cuda", enabled=run.use_amp)
    run.resume(log_fields=LOG_FIELDS, student=student, teacher=teacher, loss=loss_fn, optimizer=optimizer,
               scaler=scaler)
    return DINOTraining(cfg=cfg, run=run, train_set=train_set, bank_set=bank_set, query_set=query_set, student=student,
                        teacher=teacher, loss_fn=loss_fn, optimizer=optimizer, scaler=scaler,
                        photometric=DINOPhotometric(jitter=(0.4, 0.4, 0.2, cfg.hue), grayscale_p=cfg.grayscale_p), n_steps_epoch=n_steps_epoch, total_steps=total_steps,
                        last_step=last_step(total_steps=total_steps, max_steps=cfg.max_steps))


def knn_monitor(t: DINOTraining) -> dict[str, str]:
    """k-NN accuracy of the teacher backbone on held-out drives, and the teacher's targets P_t on them, as log fields.

    The held-out set is large enough that h(mean P_t) can reach log K (a training batch of B images caps
    it near log 2B), so the collapse check reads these two entropies, not the per-step batch figures."""
    cfg, device, teacher = t.cfg, t.run.device, t.teacher
    kw = dict(batch_size=64, num_workers=cfg.num_workers)
    bank_f, bank_y = common.extract_features(teacher.backbone, DataLoader(t.bank_set, **kw), device=device)
    q_f, q_y = common.extract_features(teacher.backbone, DataLoader(t.query_set, **kw), device=device)
    acc = common.knn_accuracy(bank_f, bank_y, q_f, q_y, k=cfg.knn_k, temperature=cfg.knn_temp)
    with torch.no_grad():
        head = teacher.head.eval()
        logits = torch.cat([head(f.to(device)).float() for f in q_f.split(256)])
        head.train()
        p = torch.softmax((logits - t.loss_fn.center) / t.teacher_temp(t.run.step), dim=-1)
        h_img = float(-(p * torch.log(p.clamp_min(1e-12))).sum(dim=-1).mean())
        p_mean = p.mean(dim=0)
        h_mean = float(-(p_mean * torch.log(p_mean.clamp_min(1e-12))).sum())
        n_protos = int(torch.unique(p.argmax(dim=1)).numel())
    return {"knn_acc": f"{acc:.4f}", "heldout_entropy": f"{h_img:.4f}", "heldout_mean_entropy": f"{h_mean:.4f}",
            "heldout_prototypes": str(n_protos)}


def train_one_epoch(t: DINOTraining, *, bar: tqdm) -> dict[str, float]:
    """Train from ``t.run.step`` to the end of its epoch (or the run's last step), as main_dino's
    train_one_epoch: one log row per step, the k-NN monitor and checkpoint.pth when due. Returns the mean of
    the per-step figures it logged (steps, loss, teacher entropy, KL, teacher std, teacher prototypes)."""
    cfg, run, student, teacher, loss_fn, optimizer = t.cfg, t.run, t.student, t.teacher, t.loss_fn, t.optimizer
    device, n_steps_epoch = run.device, t.n_steps_epoch
    epoch, start_batch = divmod(run.step, n_steps_epoch)
    sampler = common.EpochSampler(range(len(t.train_set)), seed=cfg.seed, epoch=epoch, batch_size=cfg.batch_size,
                                  start_batch=start_batch)
    loader = DataLoader(t.train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.num_workers,
                        drop_last=True, pin_memory=device.type == "cuda", persistent_workers=False)
    student.train()
    teacher.train()  # as DINO: the teacher's BN uses batch statistics of the global views
    stats: list[dict[str, float]] = []
    t0 = time.perf_counter()
    for views, _ in loader:
        step = run.step
        lr = warmup_cosine_schedule(step, total_steps=t.total_steps, warmup_steps=int(cfg.warmup_epochs * n_steps_epoch),
                                    base_value=cfg.lr * cfg.batch_size / 256, final_value=cfg.min_lr)
        momentum = cosine_schedule(step, t.total_steps, cfg.momentum_teacher, 1.0)
        t_temp = t.teacher_temp(step)
        for g in optimizer.param_groups:
            g["lr"] = lr
        views = t.photometric([v.to(device, non_blocking=True) for v in views])  # batched colour work
        with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=run.use_amp):
            with torch.no_grad():
                teacher_out = teacher(views[:2])  # only the global views go through the teacher
            student_out, student_feats = student.forward_with_features(views, features=cfg.koleo_on)
            loss = loss_fn(student_output=student_out, teacher_output=teacher_out, teacher_temp=t_temp)
            koleo = sum(koleo_loss(f) for f in student_feats[:2]) / 2 if cfg.koleo_weight > 0 else None
        dino_loss = loss.item()
        if koleo is not None:
            loss = loss + cfg.koleo_weight * koleo
        if not math.isfinite(loss.item()):
            raise FloatingPointError(f"DINO loss is {loss.item()} at step {step}; lower lr or teacher_temp")
        optimizer.zero_grad(set_to_none=True)
        t.scaler.scale(loss).backward()
        t.scaler.unscale_(optimizer)
        if cfg.clip_grad > 0:
            for p in student.parameters():
                if p.grad is not None:
                    torch.nn.utils.clip_grad_norm_(p, cfg.clip_grad)
        if step < cfg.freeze_last_layer_epochs * n_steps_epoch:  # DINO: last layer fixed at first
            for p in student.head.last_layer.parameters():
                p.grad = None
        t.scaler.step(optimizer)
        t.scaler.update()
        with torch.no_grad():  # eq. 2: theta_t <- lambda theta_t + (1 - lambda) theta_s
            for p_s, p_t in zip(student.parameters(), teacher.parameters()):
                p_t.mul_(momentum).add_(p_s.detach(), alpha=1 - momentum)
            t_all = torch.cat(teacher_out).float()
            teacher_std = float(t_all.std(dim=0).mean())  # ~0 for a collapsed (constant) teacher
            n_protos = int(torch.unique(t_all.argmax(dim=1)).numel())  # 1 if every image picks one prototype
        t_entropy = loss_fn.last_teacher_entropy  # DINO loss = h(P_t) + KL(P_t || P_s) (DINO paper §5.3)
        run.step = step = step + 1
        dt = time.perf_counter() - t0
        t0 = time.perf_counter()
        run.log.write(step=step, epoch=f"{step / n_steps_epoch:.3f}", loss=f"{dino_loss:.5f}",
                      teacher_entropy=f"{t_entropy:.5f}", mean_entropy=f"{loss_fn.last_mean_entropy:.5f}",
                      kl=f"{dino_loss - t_entropy:.5f}", koleo="" if koleo is None else f"{koleo.item():.5f}",
                      lr=f"{lr:.3e}", momentum=f"{momentum:.6f}",
                      teacher_temp=f"{t_temp:.4f}", teacher_std=f"{teacher_std:.4g}", teacher_prototypes=n_protos,
                      images_per_s=f"{cfg.batch_size / dt:.1f}")
        stats.append({"loss": dino_loss, "teacher_entropy": t_entropy, "kl": dino_loss - t_entropy,
                      "teacher_std": teacher_std, "teacher_prototypes": n_protos})
        bar.update(1)
        bar.set_postfix(loss=f"{dino_loss:.3f}", protos=n_protos)
        end_of_epoch = step % n_steps_epoch == 0
        if ((end_of_epoch and (step // n_steps_epoch) % cfg.knn_every_epochs == 0) or step == t.last_step
                or (cfg.knn_every_steps > 0 and step % cfg.knn_every_steps == 0)):
            run.log.write(step=step, epoch=f"{step / n_steps_epoch:.3f}", **knn_monitor(t))
        if step % cfg.ckpt_every_steps == 0 or end_of_epoch or step == t.last_step:
            run.save()
        if step >= t.last_step:
            break
    return mean_stats(stats)


def train_dino(cfg: DINOConfig, *, progress: bool = True) -> dict:
    """Run (or resume) DINO; return a summary (first/last loss, k-NN accuracies, paths)."""
    t = setup_dino(cfg)
    run = t.run
    if run.step == 0:
        run.log.write(step=0, epoch=0, **knn_monitor(t))
        run.save()  # the initial state: a reference for the run, and resuming from it is the same run
    bar = run.progress_bar(total=t.last_step, desc="dino", enabled=progress)
    while run.step < t.last_step:
        train_one_epoch(t, bar=bar)
    bar.close()

    rows = run.log.read()
    common.plot_curves(rows, x="step", ys=["loss"], path=run.out / "loss.png", title="DINO loss (eq. 5)")
    common.plot_curves(rows, x="step", ys=["knn_acc"], path=run.out / "knn.png", title="k-NN accuracy, held-out drives")
    knn_rows = [(int(r["step"]), float(r["knn_acc"])) for r in rows if r["knn_acc"]]
    # A start from the supervised (fractal) encoder is its own method: labels were used before DINO.
    method = "dino_supinit" if cfg.init == "supervised" else "dino"
    return run.finish(rows, encoder=t.teacher.backbone, method=method,
                      meta={"knn_acc": knn_rows[-1][1] if knn_rows else None}, summary={"knn": knn_rows})
