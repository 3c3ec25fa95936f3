"""The throughput helper and the thin CLIs (pretraining/throughput.py, carlalite_env/cli.py)."""

from __future__ import annotations

import pytest

from carlalite_env.cli import build_parser, parse_config
from pretraining.dino.train import PRESETS, DINOConfig
from pretraining.throughput import measure_throughput


def test_throughput_reports_dino_and_vpr_next_to_supervised():
    r = measure_throughput(arch="resnet18", image_size=32, batch_size=4, n_local_crops=2, out_dim=64, hidden_dim=32,
                           bottleneck_dim=16, use_bn_in_head=True, vpr_batch_size=2, n_negatives=2, steps=1, warmup=0,
                           device="cpu")
    assert r["vpr_images_per_s"] == pytest.approx(4 * r["vpr_queries_per_s"])  # query, positive, 2 negatives
    assert r["dino_images_per_s"] > 0 and r["supervised_images_per_s"] > 0
    assert r["dino_views_per_s"] == pytest.approx(4 * r["dino_images_per_s"])
    assert r["dino_images_per_s"] < r["supervised_images_per_s"]  # 4 views + teacher cost more than 1 view


def test_cli_preset_then_flags_override():
    cfg = parse_config(DINOConfig, prog="x", description="d", presets=PRESETS,
                       argv=["--preset", "smoke", "--pool", "P", "--global-scale", "0.14", "1", "--no-amp", "--epochs", "2"])
    assert cfg.pool == "P" and cfg.out_dim == PRESETS["smoke"]["out_dim"] and cfg.epochs == 2
    assert cfg.global_scale == (0.14, 1.0) and cfg.amp is False
    help_text = build_parser(DINOConfig, prog="x", description="d", presets=PRESETS).format_help()
    assert "teacher EMA momentum" in help_text and "smoke:" in help_text


def test_knn_table_scores_every_encoder_on_the_dino_monitor_split(tiny_pool, tmp_path, monkeypatch):
    import benchmarks.pretraining as bp
    from agents.encoders import make_encoder, save_encoder_checkpoint

    weights = save_encoder_checkpoint(tmp_path / "enc.pth", encoder=make_encoder("random", "resnet18", seed=1),
                                      method="supervised")
    written = {}
    monkeypatch.setattr(bp, "write_results", lambda name, payload, md, rows: written.update(
        name=name, payload=payload, md=md) or tmp_path / f"{name}.json")
    opts = bp.KnnOptions(encoder=("random", "random_bn", f"other=supervised:{weights}"), pool=str(tiny_pool.root),
                         eval_size=32, max_frames=0, threads=1)
    bp.knn_table(opts)
    rows = written["payload"]["rows"]
    assert [r["encoder"] for r in rows] == ["random", "random_bn", "other"]
    assert written["name"] == "pretraining_knn" and "`random_bn`" in written["md"]
    assert all(0.0 <= r["knn_k20"] <= 1.0 and 0.0 <= r["knn_k1"] <= 1.0 for r in rows)
    assert "| random | random |" in written["md"] and written["payload"]["queries"] > 0
