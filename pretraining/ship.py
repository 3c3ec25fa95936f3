"""Ship pre-trained encoders with the package: half-precision copies under agents/encoder_weights/ with a card each.

    python -m pretraining.ship --run dino=runs/dino_lite --run vpr=runs/vpr_lite ... \
        [--probes results/representation.json] [--card dino:wall=TEXT ...]

For each run folder's ``encoder.pth`` (agents.encoders checkpoint format) this writes
``agents/encoder_weights/<method>_<arch>.pth``: the same format with float tensors in float16 (half the bytes;
``make_encoder`` loads them back into a float32 backbone), meta = the card. It also records the shipped
encoder's features on a fixed frame (``fixed_frame.png``, a 72x128 driving frame kept in the folder), so a test
can check that a loaded file reproduces them; and it rewrites the folder's README.md (one card per file:
method, data, steps, wall time, probe figures, sha256) and cards.json from every shipped file's meta.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.encoders import (IMAGENET_MEAN, IMAGENET_STD, SHIPPED_DIR, atomic_torch_save, load_encoder_checkpoint,
                             make_encoder, shipped_weights_path)
from carlalite_env.atomic import is_temporary, write_json, write_text
from carlalite_env.cli import option, parse_config
from carlalite_env.digest import file_sha256

FIXED_FRAME = SHIPPED_DIR / "fixed_frame.png"


def fixed_frame() -> torch.Tensor:
    """The card's reference input: fixed_frame.png as a (1, 3, 72, 128) ImageNet-normalised float tensor."""
    from PIL import Image

    img = np.asarray(Image.open(FIXED_FRAME).convert("RGB"), dtype=np.float32) / 255.0
    x = torch.from_numpy(img).permute(2, 0, 1)[None]
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


@torch.no_grad()
def reference_features(encoder: torch.nn.Module) -> list[float]:
    return [round(float(v), 6) for v in encoder.eval()(fixed_frame())[0]]


def ship(*, method: str, run: str | os.PathLike, card: dict[str, Any]) -> Path:
    """Write the half-precision copy of ``run/encoder.pth`` as the shipped ``method`` encoder; return its path."""
    src = Path(run) / "encoder.pth"
    ckpt = load_encoder_checkpoint(src)
    if ckpt["method"] != method:
        raise ValueError(f"{src} holds a {ckpt['method']!r} encoder, not {method!r}")
    state = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()}
    dst = shipped_weights_path(method, ckpt["arch"])
    meta = {**card, "method": method, "arch": ckpt["arch"], "dtype": "float16", "source": str(src),
            "source_sha256": file_sha256(src), "run_meta": ckpt["meta"]}
    atomic_torch_save({**ckpt, "state_dict": state, "meta": meta}, dst)
    # The features the shipped (half-precision) weights give, loaded as a user loads them.
    meta["fixed_frame_features"] = reference_features(make_encoder(method, ckpt["arch"], weights=dst))
    atomic_torch_save({**ckpt, "state_dict": state, "meta": meta}, dst)
    return dst


def probe_line(table: dict, name: str) -> str:
    """A card's probe figures: the row ``name`` of a benchmarks.representation JSON, as its table prints them."""
    rows = {r["encoder"]: r for r in table["rows"]}
    if name not in rows:
        raise ValueError(f"no row {name!r} in the representation table; rows: {sorted(rows)}")
    r = rows[name]
    parts = []
    for dom in ("train", "test"):
        probes = ", ".join(f"{k} {r[f'{k}_{dom}_mean']:.3f}" for k in ("light", "hazard", "junction"))
        parts.append(f"{dom}: balanced acc {probes}; R^2 acc {r[f'acc_r2_{dom}_mean']:.3f}, steer "
                     f"{r[f'steer_r2_{dom}_mean']:.3f}; R@1 {r[f'R@1_{dom}']:.3f}")
    gate = r["gate"] + (f", {r['gate_classification']} on the 3 classification probes" if "gate_classification" in r
                        else "")
    return "; ".join(parts) + f"; gate vs random: {gate} ({table['command']})"


def write_cards() -> Path:
    """README.md + cards.json of agents/encoder_weights/ from the shipped files' own meta."""
    cards = []
    for path in sorted(p for p in SHIPPED_DIR.glob("*.pth") if not is_temporary(p)):
        meta = torch.load(path, map_location="cpu", weights_only=True)["meta"]
        card = {k: v for k, v in meta.items() if k not in ("run_meta", "fixed_frame_features")}
        cards.append({"file": path.name, "bytes": path.stat().st_size, "sha256": file_sha256(path), **card})
    write_json(SHIPPED_DIR / "cards.json", cards)
    total = sum(c["bytes"] for c in cards)
    md = ["# Shipped encoders", "",
          "`agents.make_encoder(method, arch)` loads these when no `weights` is given (half precision on disk, float32 "
          "once loaded). Written by `python -m pretraining.ship` (pretraining/ship.py); each file's meta holds its card, "
          "the training run's config and its features on `fixed_frame.png` (tests/agents/test_shipped_encoders.py "
          f"checks them). {len(cards)} files, {total / 2**20:.1f} MiB in all."
          + (" That is over a ~100 MB budget: every method keeps its file, since each is a row of"
             " results/representation.md, and the from-scratch `dino` is the file the study's dino rows"
             " ran (not dino_supinit)." if total > 100 * 2**20 else ""), ""]
    for c in cards:
        md += [f"## {c['file']}", ""]
        for key in ("method", "arch", "what", "data", "steps", "wall", "probes", "command"):
            if key in c:
                md.append(f"- **{key}**: {c[key]}")
        md += [f"- **sha256**: `{c['sha256']}` ({c['bytes'] / 2**20:.1f} MiB, {c['dtype']})",
               f"- **trained from**: `{c['source']}` (sha256 `{c['source_sha256'][:16]}...`, float32)", ""]
    return write_text(SHIPPED_DIR / "README.md", "\n".join(md))


@dataclasses.dataclass(frozen=True, kw_only=True)
class ShipOptions:
    """Options of python -m pretraining.ship."""

    run: tuple[str, ...] = option((), "METHOD=RUN_FOLDER, repeatable: the run whose encoder.pth becomes the shipped "
                                      "METHOD encoder", repeat=True)
    card: tuple[str, ...] = option((), "METHOD:KEY=TEXT, repeatable: a card line (what, data, steps, wall, command)",
                                   repeat=True)
    probes: str | None = option(None, "benchmarks.representation JSON: each card's probe line from its row (named as "
                                      "the method)")


def main(argv: list[str] | None = None) -> None:
    a = parse_config(ShipOptions, prog="python -m pretraining.ship", description=__doc__, argv=argv)
    cards: dict[str, dict[str, str]] = {}
    for item in a.card:
        head, _, text = item.partition("=")
        method, _, key = head.partition(":")
        if not (method and key and text):
            raise SystemExit(f"--card {item!r}: use METHOD:KEY=TEXT")
        cards.setdefault(method, {})[key] = text
    table = json.loads(Path(a.probes).read_text()) if a.probes else None
    for item in a.run:
        method, _, run = item.partition("=")
        if not run:
            raise SystemExit(f"--run {item!r}: use METHOD=RUN_FOLDER")
        card = dict(cards.get(method, {}))
        if table is not None:
            card["probes"] = probe_line(table, method)
        print(ship(method=method, run=run, card=card))
    print(write_cards())


if __name__ == "__main__":
    main(sys.argv[1:])
