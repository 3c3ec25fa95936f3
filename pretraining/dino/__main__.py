"""python -m pretraining.dino --pool POOL --preset smoke|cpu|paper --out DIR  (rerun the same command to resume)."""

from __future__ import annotations

import sys

from carlalite_env.cli import run_cli
from pretraining.dino.train import PRESETS, DINOConfig, train_dino


def main(argv: list[str] | None = None) -> dict:
    return run_cli(DINOConfig, train_dino, prog="python -m pretraining.dino", presets=PRESETS, argv=argv,
                   description="DINO self-distillation of a ResNet encoder on pooled frames (paper §3.1). "
                                   "Writes OUT/encoder.pth for make_encoder('dino', weights=...).")


if __name__ == "__main__":
    main(sys.argv[1:])
