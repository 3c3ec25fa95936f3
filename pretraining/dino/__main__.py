"""python -m pretraining.dino --pool POOL --preset smoke|cpu|paper --out DIR  (rerun the same command to resume)."""

from __future__ import annotations

import json
import sys

from pretraining.cli import parse_config
from pretraining.dino.train import PRESETS, DINOConfig, train_dino


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_config(DINOConfig, prog="python -m pretraining.dino", presets=PRESETS, argv=argv,
                       description="DINO self-distillation of a ResNet encoder on pooled frames (paper §3.1). "
                                   "Writes OUT/encoder.pth for make_encoder('dino', weights=...).")
    summary = train_dino(cfg)
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
