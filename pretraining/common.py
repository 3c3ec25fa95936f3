"""Pieces the pre-training trainers share: device, initial backbone, resumable sampling, checkpoints, CSV logs,
plots, k-NN (the run scaffolding around them: pretraining/run.py)."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agents.encoders import ResNetBackbone, atomic_torch_save, make_encoder
from carlalite_env.atomic import atomic_path

INITS = ("random", "imagenet", "supervised")


def resolve_device(device: str) -> torch.device:
    """"auto" -> cuda if available else cpu; anything else is passed to torch.device."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def initial_backbone(arch: str, init: str) -> ResNetBackbone:
    """The backbone a run starts from: random, torchvision's ImageNet weights (the local file, agents/encoders.py),
    or the shipped out-of-domain supervised encoder (FractalDB classes, pretraining/README.md): this package's
    stand-in for starting from ImageNet weights, as VPRPre does."""
    if init not in INITS:
        raise ValueError(f"init={init!r} is not valid; choose one of {list(INITS)}")
    return make_encoder(init, arch)


class EpochSampler:
    """Indices of one epoch in a fixed order per (seed, epoch), from batch ``start_batch`` on.

    Deterministic so a run resumed mid-epoch continues with exactly the frames it had not seen yet.
    """

    def __init__(self, indices: Sequence[int], *, seed: int, epoch: int, batch_size: int, start_batch: int = 0) -> None:
        order = np.random.default_rng([seed, epoch]).permutation(np.asarray(indices))
        n_batches = len(order) // batch_size  # drop_last: every step sees a full batch
        self.order = order[start_batch * batch_size:n_batches * batch_size].tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.order)

    def __len__(self) -> int:
        return len(self.order)


def steps_per_epoch(n: int, batch_size: int) -> int:
    if n < batch_size:
        raise ValueError(f"only {n} training frames for batch_size={batch_size}; collect more or lower the batch size")
    return n // batch_size


def load_checkpoint(path: Path) -> dict | None:
    if not path.is_file():
        return None
    return torch.load(path, map_location="cpu", weights_only=True)


def save_checkpoint(obj: dict, path: Path) -> None:
    atomic_torch_save(obj, path)


def config_dict(cfg: Any) -> dict:
    d = dataclasses.asdict(cfg)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


class CSVLog:
    """Append rows to a CSV; on resume, drop rows past the resumed step so the log matches the checkpoint."""

    def __init__(self, path: Path, *, fields: Sequence[str], resume_step: int | None) -> None:
        self.path, self.fields = path, list(fields)
        rows = []
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:  # a kill here keeps the old log
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows(rows)

    def write(self, **row: Any) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow({k: row.get(k, "") for k in self.fields})

    def read(self) -> list[dict]:
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))


def plot_curves(rows: list[dict], *, x: str, ys: Sequence[str], path: Path, title: str) -> None:
    """One PNG with a line per column of ``ys`` (rows where the column is empty are skipped)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    drawn = False
    for y in ys:
        pts = [(float(r[x]), float(r[y])) for r in rows if r.get(y) not in ("", None)]
        if pts:
            ax.plot(*zip(*pts), marker="." if len(pts) < 50 else None, label=y)
            drawn = True
    ax.set_xlabel(x)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


@torch.no_grad()
def extract_features(model: nn.Module, loader: Iterable, *, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(features, labels) of ``model`` in eval mode over ``loader``; the model's mode is restored after."""
    was_training = model.training
    model.eval()
    feats, labels = [], []
    for x, y in loader:
        feats.append(model(x.to(device)).float().cpu())
        labels.append(torch.as_tensor(y))
    model.train(was_training)
    return torch.cat(feats), torch.cat(labels)


@torch.no_grad()
def recalibrate_bn(model: nn.Module, loader: Iterable, *, device: torch.device | str = "cpu") -> nn.Module:
    """Re-estimate every BatchNorm's running mean and variance as the plain average over ``loader`` (forward
    passes in train mode, no gradient: no weight changes); returns the model in eval mode.

    A fresh ResNet's running statistics are the init's (mean 0, variance 1), so in eval mode its BatchNorms
    pass activations through unnormalised. Any training run, even at learning rate 0, replaces them with the
    data's, and that alone moves a frozen-feature k-NN a long way (pretraining/README.md, "BatchNorm
    statistics"). A random init with recalibrated statistics is the control that separates what a
    pre-training run learned in its weights from what its BatchNorms measured."""
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average: every batch counts alike
    model.train()
    for x, *_ in loader:
        model(x.to(device))
    for m in bns:
        m.momentum = 0.1  # torch's default, for any later training
    return model.eval()


def knn_accuracy(
    train_features: torch.Tensor, train_labels: torch.Tensor, test_features: torch.Tensor, test_labels: torch.Tensor,
    *, k: int = 20, temperature: float = 0.07,
) -> float:
    """Weighted k-NN top-1 accuracy on cosine similarity, as DINO's eval_knn (votes exp(sim / T))."""
    train_features = F.normalize(train_features, dim=1)
    test_features = F.normalize(test_features, dim=1)
    n_classes = int(max(train_labels.max(), test_labels.max())) + 1
    k = min(k, len(train_features))
    sim, idx = (test_features @ train_features.T).topk(k, dim=1)
    votes = torch.zeros(len(test_features), n_classes)
    votes.scatter_add_(1, train_labels[idx], (sim / temperature).exp())
    return float((votes.argmax(dim=1) == test_labels).float().mean())
