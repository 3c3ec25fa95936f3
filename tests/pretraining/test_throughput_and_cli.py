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
