"""Pre-train the three encoders at smoke size and plug each into SB3 PPO as a feature extractor.

    python examples/pretrain_encoders.py --pool POOL --out runs/pretrain_example
    python examples/pretrain_encoders.py --tiny        # synthetic pool, a few steps each (used by a test)

Without --pool a synthetic pool is written (pretraining/synthetic.py); with the simulator, collect one first:
python -m pretraining.collect --out POOL --frames 2000.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carlalite_env.cli import option, parse_config
from pretraining.dino.train import config_from_preset as dino_preset
from pretraining.dino.train import train_dino
from pretraining.supervised import config_from_preset as sup_preset
from pretraining.supervised import train_supervised
from pretraining.synthetic import make_synthetic_pool
from pretraining.vpr.train import config_from_preset as vpr_preset
from pretraining.vpr.train import train_vpr


def run(*, pool: str | None, out: str, tiny: bool) -> dict:
    out_dir = Path(out)
    if pool is None:
        pool = str(out_dir / "pool")
        if not Path(pool, "pool.json").is_file():
            make_synthetic_pool(pool, n_episodes=6, frames_per_episode=24 if tiny else 48,
                                image_size=(32, 32) if tiny else (64, 64), radius_m=12.0 if tiny else 30.0,
                                step_m=1.0 if tiny else 1.5, rng=np.random.default_rng(0))
    size = dict(global_size=32, local_size=16, eval_size=32, out_dim=128, hidden_dim=64, bottleneck_dim=32,
                max_steps=3) if tiny else {}
    dino = train_dino(dino_preset("smoke", pool=pool, out=str(out_dir / "dino"), **size), progress=not tiny)
    vpr = train_vpr(vpr_preset("smoke", pool=pool, out=str(out_dir / "vpr"),
                               **(dict(image_size=32, max_steps=3, bank_size=100, pos_radius_m=2.0, neg_radius_m=8.0)
                                  if tiny else {})), progress=not tiny)
    sup = train_supervised(sup_preset("smoke", pool=pool, out=str(out_dir / "supervised"),
                                      **(dict(image_size=32, max_steps=3) if tiny else {})), progress=not tiny)
    summary = {"dino": dino, "vpr": vpr, "supervised": sup}
    print(json.dumps({k: {kk: v[kk] for kk in ("steps", "first_loss", "last_loss", "encoder")} for k, v in summary.items()},
                     indent=1))
    return summary


@dataclass(frozen=True, kw_only=True)
class Options:
    pool: str | None = option(None, "pool folder; none: write a synthetic pool under --out")
    out: str = option("runs/pretrain_example", "output folder")
    tiny: bool = option(False, "a few steps per method (seconds), as the test runs it")


def main(argv=None) -> None:
    a = parse_config(Options, prog="python examples/pretrain_encoders.py", description=__doc__, argv=argv)
    run(pool=a.pool, out=a.out, tiny=a.tiny)


if __name__ == "__main__":
    main()
