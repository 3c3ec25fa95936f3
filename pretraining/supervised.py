"""Supervised classification pre-training of the ResNet backbone (the paper's baseline family, §4).

Two data sources:
  * an ImageFolder (root/<class>/<img>, or root/train + root/val): ImageNet semantics, cross-entropy over
    its classes;
  * a pool: the 16 scene classes of pretraining/labels.py (traffic-light state x in junction x vehicle
    within 20 m), derived from the simulator's labels, on held-out drives for accuracy.

The `fractal` preset is the offline stand-in for the paper's ImageNet baseline (large, out-of-domain,
task-agnostic): an ImageFolder of FractalDB-style IFS classes written by pretraining/fractal.py
(`python -m pretraining.fractal --out runs/fractaldb`, then `--image-folder runs/fractaldb --preset fractal`).

Output folder: checkpoint.pth (resume: rerun the same command), log.csv, loss.png, accuracy.png and
encoder.pth (agents.encoders checkpoint format, method "supervised"; "supervised_scene" from a pool). As DINO's
main_dino.py: setup_supervised builds the run, train_one_epoch trains one epoch and returns its stats; the run
scaffolding (resume, checkpoints, export) is pretraining/run.py.

CLI: python -m pretraining.supervised --pool POOL --preset smoke|cpu|paper --out DIR
     python -m pretraining.supervised --image-folder runs/fractaldb --preset fractal --out DIR
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from agents.encoders import ARCHS
from pretraining import common
from pretraining.labels import SCENE_CLASSES, scene_class
from pretraining.pool import ImagePool, PoolDataset, image_folder_dataset, split_by_episode
from pretraining.run import TrainingRun, last_step, mean_stats, preset_config
from pretraining.transforms import EvalTransform, TrainTransform


from carlalite_env.cli import option

_opt = option  # a field with its help text (carlalite_env/cli.py)


@dataclasses.dataclass
class SupervisedConfig:
    """Options of a supervised run (defaults: the `cpu` preset's scale)."""

    pool: str | None = _opt(None, "image pool folder; classes = the 16 scene classes of pretraining/labels.py")
    image_folder: str | None = _opt(None, "alternatively an ImageFolder root (root/<class>/<img> or root/train, root/val)")
    out: str = _opt("runs/supervised", "output folder: checkpoint.pth, log.csv, loss.png, accuracy.png, encoder.pth")
    arch: str = _opt("resnet18", f"backbone, one of {list(ARCHS)}; the paper uses resnet50")
    init: str = _opt("random", "backbone init: 'random', 'imagenet' (fine-tunes the local torchvision file) or "
                               "'supervised' (the shipped fractal-supervised encoder)")
    image_size: int = _opt(96, "shorter side [px] of frames (use the agent's image_size)")
    epochs: int = _opt(10, "passes over the training frames")
    max_steps: int | None = _opt(None, "stop after this many steps in all")
    batch_size: int = _opt(32, "images per step")
    optimizer: str = _opt("adam", "'adam' or 'sgd' (ImageNet recipe: sgd, lr 0.1 per 256, momentum 0.9, wd 1e-4)")
    lr: float = _opt(1e-3, "peak learning rate (cosine decay to 0 over the run)")
    weight_decay: float = _opt(1e-4, "weight decay")
    balanced_loss: bool = _opt(True, "weight the cross-entropy by inverse class frequency (scene classes are skewed)")
    held_out_fraction: float = _opt(0.2, "fraction of drives (or images for an ImageFolder without val/) held out")
    ckpt_every_steps: int = _opt(100, "write checkpoint.pth every this many steps (and at each epoch end)")
    num_workers: int = _opt(0, "DataLoader workers")
    device: str = _opt("auto", "'auto' (cuda if available), 'cpu', 'cuda', ...")
    amp: bool = _opt(True, "float16 autocast + GradScaler on CUDA; ignored on CPU")
    seed: int = _opt(0, "seed of init, data order, held-out split")


PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_doc="resnet18 at 64 px, 3 epochs: 8.5 min on a 4000-frame pool, 2 loaded CPU cores", arch="resnet18", image_size=64,
                  epochs=3, batch_size=16, ckpt_every_steps=20),
    "cpu": dict(_doc="resnet18 at 72 px (the 72x128 pool as is), 4 epochs, batch 32: 7.3 min (437 s) on a 5000-frame "
                     "pool, 2 shared CPU cores (pretraining/README.md)", arch="resnet18", image_size=72, epochs=4, batch_size=32),
    "paper": dict(_doc="resnet50 ImageNet-style: sgd 0.1 per 256, 90 epochs, 224 px; GPU", arch="resnet50",
                  image_size=224, epochs=90, batch_size=256, optimizer="sgd", lr=0.1, num_workers=8),
    "fractal": dict(_doc="resnet18 at 72 px on pretraining/fractal.py's 100 classes x 300 images (27000 train, 3000 "
                         "val), 4 epochs of batch 64 = 1684 steps: 31 min at 60 img/s on one thread, 59 min at the "
                         "32 img/s measured on 2 loaded cores (pretraining/README.md)", arch="resnet18", image_size=72,
                    epochs=4, batch_size=64, balanced_loss=False),
}


def config_from_preset(name: str, **overrides: Any) -> SupervisedConfig:
    return preset_config(SupervisedConfig, PRESETS, name, **overrides)


class Classifier(nn.Module):
    """backbone -> linear classifier (torchvision's fc)."""

    def __init__(self, *, backbone: nn.Module, n_classes: int) -> None:
        super().__init__()
        self.backbone = backbone
        self.fc = nn.Linear(backbone.out_dim, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.backbone(x))


def build_datasets(cfg: SupervisedConfig, *, rng: np.random.Generator) -> tuple[Dataset, Dataset, list[str], np.ndarray]:
    """(train, held-out, class names, train labels)."""
    train_t, eval_t = TrainTransform(size=cfg.image_size), EvalTransform(size=cfg.image_size)
    if (cfg.pool is None) == (cfg.image_folder is None):
        raise ValueError("give exactly one of pool= or image_folder=")
    if cfg.pool is not None:
        pool = ImagePool(cfg.pool)
        tr, ho = split_by_episode(pool, held_out_fraction=cfg.held_out_fraction, rng=rng)
        labels = np.asarray([scene_class(pool.records[i]) for i in tr])
        return (PoolDataset(pool, transform=train_t, target=scene_class, indices=tr),
                PoolDataset(pool, transform=eval_t, target=scene_class, indices=ho), list(SCENE_CLASSES), labels)
    root = Path(cfg.image_folder)
    if (root / "train").is_dir() and (root / "val").is_dir():
        train = image_folder_dataset(root / "train", transform=train_t)
        return train, image_folder_dataset(root / "val", transform=eval_t), list(train.classes), np.asarray(train.targets)
    full_t, full_e = image_folder_dataset(root, transform=train_t), image_folder_dataset(root, transform=eval_t)
    perm = rng.permutation(len(full_t))
    n_held = max(1, int(cfg.held_out_fraction * len(perm)))
    ho, tr = np.sort(perm[:n_held]), np.sort(perm[n_held:])
    return (Subset(full_t, tr.tolist()), Subset(full_e, ho.tolist()), list(full_t.classes),
            np.asarray(full_t.targets)[tr])


@torch.no_grad()
def evaluate(model: nn.Module, dataset: Dataset, *, n_classes: int, device: torch.device) -> tuple[float, float]:
    """(accuracy, balanced accuracy = mean recall over the classes present)."""
    model.eval()
    preds, ys = [], []
    for x, y in DataLoader(dataset, batch_size=64):
        preds.append(model(x.to(device)).argmax(dim=1).cpu())
        ys.append(torch.as_tensor(y))
    model.train()
    p, y = torch.cat(preds), torch.cat(ys)
    recalls = [float((p[y == c] == c).float().mean()) for c in range(n_classes) if (y == c).any()]
    return float((p == y).float().mean()), float(np.mean(recalls))


LOG_FIELDS = ["step", "epoch", "loss", "lr", "images_per_s", "held_out_acc", "held_out_balanced_acc"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class SupervisedTraining:
    """What setup_supervised builds and train_one_epoch trains. Frozen as a bundle; ``run.step`` counts the steps."""

    cfg: SupervisedConfig
    run: TrainingRun
    train_set: Dataset
    held_set: Dataset
    classes: list[str]
    weight: torch.Tensor | None  # cross-entropy class weights (balanced_loss), or None
    model: Classifier
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    n_steps_epoch: int
    total_steps: int  # the cosine lr spans all epochs ...
    last_step: int  # ... a run may stop earlier (max_steps)

    def save(self) -> None:
        self.run.save(classes=self.classes)


def setup_supervised(cfg: SupervisedConfig) -> SupervisedTraining:
    """Data, class weights, classifier and optimiser; resumed from OUT/checkpoint.pth when there is one."""
    run = TrainingRun(cfg)
    train_set, held_set, classes, train_labels = build_datasets(cfg, rng=np.random.default_rng(cfg.seed))
    n_classes = len(classes)
    counts = np.bincount(train_labels, minlength=n_classes).astype(np.float64)
    weight = torch.tensor(np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / (counts > 0).sum(), 0.0),
                          dtype=torch.float32, device=run.device) if cfg.balanced_loss else None
    n_steps_epoch = common.steps_per_epoch(len(train_set), cfg.batch_size)
    total_steps = cfg.epochs * n_steps_epoch

    model = Classifier(backbone=common.initial_backbone(cfg.arch, cfg.init), n_classes=n_classes).to(run.device)
    if cfg.optimizer == "adam":
        optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    elif cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    else:
        raise ValueError(f"optimizer={cfg.optimizer!r} is not valid; choose one of ['adam', 'sgd']")
    scaler = torch.amp.GradScaler("cuda", enabled=run.use_amp)
    run.resume(log_fields=LOG_FIELDS, model=model, optimizer=optimizer, scaler=scaler)
    return SupervisedTraining(cfg=cfg, run=run, train_set=train_set, held_set=held_set, classes=classes, weight=weight,
                              model=model, optimizer=optimizer, scaler=scaler, n_steps_epoch=n_steps_epoch,
                              total_steps=total_steps,
                              last_step=last_step(total_steps=total_steps, max_steps=cfg.max_steps))


def log_held_out(t: SupervisedTraining) -> None:
    """Held-out accuracy and balanced accuracy now, written to the log."""
    acc, bacc = evaluate(t.model, t.held_set, n_classes=len(t.classes), device=t.run.device)
    t.run.log.write(step=t.run.step, epoch=f"{t.run.step / t.n_steps_epoch:.3f}", held_out_acc=f"{acc:.4f}",
                    held_out_balanced_acc=f"{bacc:.4f}")


def train_one_epoch(t: SupervisedTraining, *, bar: tqdm) -> dict[str, float]:
    """Train from ``t.run.step`` to the end of its epoch (or the run's last step), as main_dino's
    train_one_epoch: one log row per step, the held-out accuracy at the epoch's end, checkpoint.pth when due.
    Returns the mean of the per-step figures it logged (steps, loss)."""
    cfg, run, model, optimizer = t.cfg, t.run, t.model, t.optimizer
    device = run.device
    epoch, start_batch = divmod(run.step, t.n_steps_epoch)
    sampler = common.EpochSampler(range(len(t.train_set)), seed=cfg.seed, epoch=epoch, batch_size=cfg.batch_size,
                                  start_batch=start_batch)
    model.train()
    stats: list[dict[str, float]] = []
    t0 = time.perf_counter()
    for x, y in DataLoader(t.train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.num_workers,
                           drop_last=True, pin_memory=device.type == "cuda"):
        lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * run.step / t.total_steps))
        for g in optimizer.param_groups:
            g["lr"] = lr
        with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=run.use_amp):
            loss = F.cross_entropy(model(x.to(device)).float(), torch.as_tensor(y).to(device), weight=t.weight)
        optimizer.zero_grad(set_to_none=True)
        t.scaler.scale(loss).backward()
        t.scaler.step(optimizer)
        t.scaler.update()
        run.step += 1
        step = run.step
        dt, t0 = time.perf_counter() - t0, time.perf_counter()
        run.log.write(step=step, epoch=f"{step / t.n_steps_epoch:.3f}", loss=f"{loss.item():.5f}", lr=f"{lr:.3e}",
                      images_per_s=f"{len(x) / dt:.1f}")
        stats.append({"loss": loss.item()})
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        end_of_epoch = step % t.n_steps_epoch == 0
        if end_of_epoch or step == t.last_step:
            log_held_out(t)
        if step % cfg.ckpt_every_steps == 0 or end_of_epoch or step == t.last_step:
            t.save()
        if step >= t.last_step:
            break
    return mean_stats(stats)


def train_supervised(cfg: SupervisedConfig, *, progress: bool = True) -> dict:
    """Run (or resume) supervised pre-training; return a summary (losses, accuracies, paths)."""
    t = setup_supervised(cfg)
    run = t.run
    if run.step == 0:
        log_held_out(t)
    bar = run.progress_bar(total=t.last_step, desc="supervised", enabled=progress)
    while run.step < t.last_step:
        train_one_epoch(t, bar=bar)
    bar.close()

    rows = run.log.read()
    common.plot_curves(rows, x="step", ys=["loss"], path=run.out / "loss.png", title="supervised cross-entropy")
    common.plot_curves(rows, x="step", ys=["held_out_acc", "held_out_balanced_acc"], path=run.out / "accuracy.png",
                       title="held-out accuracy")
    accs = [(int(r["step"]), float(r["held_out_acc"]), float(r["held_out_balanced_acc"])) for r in rows if r["held_out_acc"]]
    # An ImageFolder is the out-of-domain corpus (ImageNet, or the fractals standing in for it); a pool's
    # scene classes are in-domain supervision, a method of their own (agents/encoders.py).
    method = "supervised" if cfg.image_folder is not None else "supervised_scene"
    return run.finish(rows, encoder=t.model.backbone, method=method,
                      meta={"classes": t.classes, "held_out_acc": accs[-1][1] if accs else None},
                      summary={"held_out_acc": accs})


def main(argv: list[str] | None = None) -> dict:
    from carlalite_env.cli import run_cli

    return run_cli(SupervisedConfig, train_supervised, prog="python -m pretraining.supervised", presets=PRESETS,
                   argv=argv, description="Supervised classification pre-training of a ResNet encoder (ImageFolder or the "
                                   "pool's scene classes). Writes OUT/encoder.pth for make_encoder('supervised', ...).")


if __name__ == "__main__":
    main(sys.argv[1:])
