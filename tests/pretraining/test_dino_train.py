"""A short DINO run on a tiny synthetic pool (pretraining/dino/train.py)."""

from __future__ import annotations

import csv

import numpy as np
import torch

from agents.encoders import make_encoder
from pretraining.dino.train import config_from_preset, train_dino


def _cfg(pool, out, **kw):
    # The smoke preset's optimisation (lr, warm-up, teacher momentum, centre init) at 32/16 px and K 256.
    return config_from_preset("smoke", pool=str(pool.root), out=str(out), global_size=32, local_size=16,
                              n_local_crops=2, out_dim=256, hidden_dim=128, bottleneck_dim=64, batch_size=16, epochs=6,
                              eval_size=32, device="cpu", **kw)


def test_short_run_lowers_the_loss_without_collapse_and_resumes(tiny_pool, tmp_path):
    out = tmp_path / "dino"
    train_dino(_cfg(tiny_pool, out, max_steps=10), progress=False)  # killed after step 10 ...
    summary = train_dino(_cfg(tiny_pool, out), progress=False)  # ... and resumed by rerunning the command
    steps_per_epoch = (len(tiny_pool) - 24) // 16  # 1 of 6 drives held out
    assert summary["steps"] == 6 * steps_per_epoch

    with open(out / "log.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["loss"]]
    assert [int(r["step"]) for r in rows] == list(range(1, summary["steps"] + 1))  # resume lost and repeated nothing
    loss = np.array([float(r["loss"]) for r in rows])
    assert loss[:5].mean() > loss[-5:].mean() + 0.2  # the logged eq. (5) falls (moving average of 5 steps)
    for r in rows[-5:]:
        assert float(r["teacher_std"]) > 0.03  # teacher per-dim spread above a floor: not a constant output
        assert int(r["teacher_prototypes"]) > 4  # the batch does not all pick the same prototype
        assert 0.5 < float(r["teacher_entropy"]) < np.log(256) - 0.5  # neither one-hot nor uniform collapse
    np.testing.assert_allclose([float(r["teacher_entropy"]) + float(r["kl"]) for r in rows], loss, atol=1e-3)
    assert summary["knn"] and all(0.0 <= acc <= 1.0 for _, acc in summary["knn"])
    assert (out / "loss.png").is_file() and (out / "knn.png").is_file()

    enc = make_encoder("dino", "resnet18", weights=summary["encoder"])
    teacher = torch.load(out / "checkpoint.pth", weights_only=True)["teacher"]
    torch.testing.assert_close(enc.conv1.weight, teacher["backbone.conv1.weight"])  # the teacher's backbone is exported


def test_koleo_term_is_logged_apart_from_the_dino_loss_and_bad_targets_are_named(tiny_pool, tmp_path):
    import pytest

    from pretraining.dino.train import setup_dino

    out = tmp_path / "koleo"
    train_dino(_cfg(tiny_pool, out, max_steps=3, koleo_weight=0.1, koleo_on="bottleneck"), progress=False)
    with open(out / "log.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["loss"]]
    assert len(rows) == 3 and all(np.isfinite(float(r["koleo"])) for r in rows)  # logged each step
    np.testing.assert_allclose([float(r["teacher_entropy"]) + float(r["kl"]) for r in rows],
                               [float(r["loss"]) for r in rows], atol=1e-3)  # "loss" stays eq. (5)
    with pytest.raises(ValueError, match="backbone"):
        setup_dino(_cfg(tiny_pool, tmp_path / "bad", koleo_on="head"))


def test_a_start_from_the_supervised_encoder_is_exported_as_dino_supinit(tiny_pool, tmp_path):
    from agents.encoders import load_encoder_checkpoint

    summary = train_dino(_cfg(tiny_pool, tmp_path / "supinit", max_steps=1, init="supervised"), progress=False)
    assert load_encoder_checkpoint(summary["encoder"])["method"] == "dino_supinit"  # labels came first: its own row
    make_encoder("dino_supinit", "resnet18", weights=summary["encoder"])
    from benchmarks.pretraining import runs_table

    md = runs_table([tmp_path / "supinit"], docs=True, name="runs", out_dir=tmp_path / "res", docs_dir=tmp_path / "docs")
    assert "| dino_supinit |" in md.with_suffix(".md").read_text() and "k-NN" in md.with_suffix(".md").read_text()
    assert (tmp_path / "docs" / "pretraining_dino_supinit_curves.png").is_file()  # its collapse-check curves
