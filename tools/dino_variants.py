"""Draw the DINO lite variants side by side: held-out k-NN, teacher entropies and prototypes used per step.

    python tools/dino_variants.py NAME=LOG.csv [NAME=LOG.csv ...] --out docs/pretraining_dino_variants.png

Each LOG.csv is a pretraining.dino run's log.csv (results/archive/dino_variants/ holds the variants'
logs, pretraining/README.md the commands that drew the two figures).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from carlalite_env.cli import REQUIRED, option, parse_config  # noqa: E402


def read(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@dataclass(frozen=True, kw_only=True)
class Options:
    runs: tuple[str, ...] = option(REQUIRED, "NAME=LOG.csv", positional=True)
    out: str = option(REQUIRED, "the PNG to write")
    out_dim: int = option(1024, "K, for the ln K line")
    knn_ref: tuple[str, ...] = option((), "NAME=VALUE, repeatable: a dashed k-NN reference line (a control "
                                          "encoder's figure from python -m benchmarks.pretraining knn)", repeat=True)


def main(argv: list[str] | None = None) -> None:
    a = parse_config(Options, prog="python tools/dino_variants.py", description=__doc__, argv=argv)
    fig, axes = plt.subplots(1, 4, figsize=(19, 3.8))
    for item in a.runs:
        name, _, path = item.partition("=")
        rows = read(path)
        mon = [r for r in rows if r["knn_acc"]]
        steps = [r for r in rows if r["loss"]]
        line = axes[0].plot([int(r["step"]) for r in mon], [float(r["knn_acc"]) for r in mon], marker="o", label=name)[0]
        axes[1].plot([int(r["step"]) for r in steps], [float(r["teacher_entropy"]) for r in steps], lw=0.8,
                     color=line.get_color(), label=name)
        axes[2].plot([int(r["step"]) for r in steps], [float(r["kl"]) for r in steps], lw=0.8, color=line.get_color(),
                     label=name)
        axes[3].plot([int(r["step"]) for r in steps], [int(r["teacher_prototypes"]) for r in steps], lw=0.8,
                     color=line.get_color(), label=name)
    for ref in a.knn_ref:
        name, _, value = ref.partition("=")
        axes[0].axhline(float(value), color="grey", ls=":", lw=1.2)
        axes[0].annotate(name, (0, float(value)), xytext=(2, 2), textcoords="offset points", fontsize=7, color="grey")
    axes[0].set_title("k-NN accuracy, held-out drives")
    axes[1].axhline(math.log(a.out_dim), color="grey", ls="--", lw=1, label=f"ln K = {math.log(a.out_dim):.2f}")
    axes[1].set_title("teacher entropy h(P_t) per image, training batch")
    axes[2].set_title("KL(P_t || P_s), training batch (-> 0: collapse)")
    axes[3].set_title("distinct argmax prototypes in a batch of 64 targets")
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out, dpi=100)
    print(a.out)


if __name__ == "__main__":
    main()
