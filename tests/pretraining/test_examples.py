"""examples/pretrain_*.py run at tiny size so they cannot rot; benchmarks/pretraining.py reads their runs."""

import runpy
from pathlib import Path

from agents.encoders import make_encoder
from benchmarks.pretraining import runs_table

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_pretrain_encoders_example_tiny_and_its_runs_table(tmp_path):
    mod = runpy.run_path(str(EXAMPLES / "pretrain_encoders.py"))
    summary = mod["run"](pool=None, out=str(tmp_path / "runs"), tiny=True)
    for key, method in (("dino", "dino"), ("vpr", "vpr"), ("supervised", "supervised_scene")):
        make_encoder(method, "resnet18", weights=summary[key]["encoder"])

    # The runs table and the docs figures come from the run folders' own logs, never typed in.
    runs = [Path(summary[m]["out"]) for m in ("dino", "vpr", "supervised")]
    runs_table(runs, docs=True, out_dir=tmp_path / "results", docs_dir=tmp_path / "docs")
    md = (tmp_path / "results" / "pretraining_runs.md").read_text()
    assert all(str(r) in md for r in runs) and "R@1/5/10" in md and "k-NN" in md
    assert {p.name for p in (tmp_path / "docs").iterdir()} == {
        "pretraining_dino_curves.png", "pretraining_vpr_recall.png", "pretraining_supervised_accuracy.png"}
