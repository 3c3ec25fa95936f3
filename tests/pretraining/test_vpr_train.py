"""A tiny VPR run: mines triplets, trains, reports Recall@K, exports a backbone make_encoder loads (pretraining/vpr)."""

from __future__ import annotations

import numpy as np
import torch

from agents.encoders import make_encoder
from pretraining.vpr.train import (VPRNet, _descriptors, anchor_positives, config_from_preset, epoch_frames,
                                  mine_triplets, train_vpr)


def _cfg(pool, out, **kw):
    kw = {**dict(image_size=32, n_negatives=2, bank_size=120, queries_per_epoch=32, epochs=2, batch_size=8,
                 pos_radius_m=2.0, eval_radius_m=3.0, neg_radius_m=8.0, device="cpu"), **kw}
    return config_from_preset("smoke", pool=str(pool.root), out=str(out), **kw)


def test_mined_triplets_respect_poses_and_drives(tiny_pool, tmp_path):
    cfg = _cfg(tiny_pool, tmp_path / "vpr")
    train_idx = np.arange(len(tiny_pool))
    anchors = anchor_positives(tiny_pool, train_idx, cfg=cfg)
    queries, bank = epoch_frames(anchors=anchors, train_idx=train_idx, cfg=cfg, rng=np.random.default_rng(0))
    net = VPRNet(backbone=make_encoder("random", "resnet18"))
    desc = _descriptors(net, tiny_pool, bank, size=32, device=torch.device("cpu"))
    trip = mine_triplets(pool=tiny_pool, queries=queries, bank=bank, descriptors=desc, anchors=anchors, cfg=cfg)
    poses, eps = tiny_pool.poses(), tiny_pool.column("episode")
    assert trip.shape[1] == 2 + cfg.n_negatives and len(trip) > 0
    d_pos = np.linalg.norm(poses[trip[:, 0], :2] - poses[trip[:, 1], :2], axis=1)
    assert (d_pos <= cfg.pos_radius_m).all() and (eps[trip[:, 0]] != eps[trip[:, 1]]).all()
    d_neg = np.linalg.norm(poses[trip[:, :1], :2] - poses[trip[:, 2:], :2], axis=2)
    assert (d_neg > cfg.neg_radius_m).all()


def test_short_run_logs_recall_resumes_and_exports(tiny_pool, tmp_path):
    out = tmp_path / "vpr"
    first = train_vpr(_cfg(tiny_pool, out, max_steps=3), progress=False)
    assert first["steps"] == 3
    summary = train_vpr(_cfg(tiny_pool, out), progress=False)  # resumes from step 3, re-using the mined triplets
    assert summary["steps"] == 8 and np.isfinite(summary["last_loss"])
    r = summary["recall"][-1][1]
    assert 0.0 <= r[1] <= r[5] <= r[10] <= 1.0
    assert (out / "recall.png").is_file() and (out / "loss.png").is_file()
    steps = [int(line.split(",")[0]) for line in (out / "log.csv").read_text().splitlines()[1:] if line.split(",")[2]]
    assert steps == list(range(1, 9))  # nothing lost or repeated across the resume
    enc = make_encoder("vpr", "resnet18", weights=summary["encoder"])
    assert enc.out_dim == 512


def test_epoch_draws_anchors_with_positives_so_a_small_bank_still_gives_full_epochs(tiny_pool, tmp_path):
    # The bank only supplies negatives: an epoch has queries_per_epoch // batch_size steps however small it is.
    cfg = _cfg(tiny_pool, tmp_path / "vpr", bank_size=16, epochs=1)
    anchors = anchor_positives(tiny_pool, np.arange(len(tiny_pool)), cfg=cfg)
    assert len(anchors) >= cfg.queries_per_epoch
    assert all(len(p) > 0 for p in anchors.values())
    summary = train_vpr(cfg, progress=False)
    assert summary["steps"] == cfg.queries_per_epoch // cfg.batch_size == 4


def test_recall_rises_on_a_toy_pool_with_learnable_places(tmp_path):
    from pretraining_fakes import make_place_pool

    pool = make_place_pool(tmp_path / "pool", rng=np.random.default_rng(0))
    cfg = config_from_preset("smoke", pool=str(pool.root), out=str(tmp_path / "vpr"), image_size=32, n_negatives=2,
                             bank_size=40, queries_per_epoch=48, epochs=6, batch_size=8, lr=3e-4, pos_radius_m=2.0,
                             eval_radius_m=2.0, neg_radius_m=8.0, recall_every_epochs=6, device="cpu")
    summary = train_vpr(cfg, progress=False)
    assert summary["steps"] == 6 * 48 // 8
    (_, before), (_, after) = summary["recall"][0], summary["recall"][-1]
    assert after[1] >= before[1] + 0.15, (before, after)  # measured: R@1 0.19 -> 0.44 (chance 1/16)
