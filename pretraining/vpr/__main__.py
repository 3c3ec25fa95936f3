"""python -m pretraining.vpr --pool POOL --preset smoke|cpu|paper --out DIR  (rerun the same command to resume)."""

from __future__ import annotations

import sys

from carlalite_env.cli import run_cli
from pretraining.vpr.train import PRESETS, VPRConfig, train_vpr


def main(argv: list[str] | None = None) -> dict:
    return run_cli(VPRConfig, train_vpr, prog="python -m pretraining.vpr", presets=PRESETS, argv=argv,
                   description="Place-recognition pre-training (GeM + triplet loss, hard negatives) of a ResNet "
                                   "encoder on a pool with revisits. Writes OUT/encoder.pth for make_encoder('vpr', ...).")


if __name__ == "__main__":
    main(sys.argv[1:])
