"""examples/pretrain_*.py run at tiny size so they cannot rot."""

import runpy
from pathlib import Path

from agents.encoders import make_encoder

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_pretrain_encoders_example_tiny(tmp_path):
    mod = runpy.run_path(str(EXAMPLES / "pretrain_encoders.py"))
    summary = mod["run"](pool=None, out=str(tmp_path), tiny=True)
    for method in ("dino", "vpr", "supervised"):
        make_encoder(method, "resnet18", weights=summary[method]["encoder"])
