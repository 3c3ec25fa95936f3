"""A tiny VPR run: mines triplets, trains, reports Recall@K, exports a backbone make_encoder loads (pretraining/vpr)."""

from __future__ import annotations

import numpy as np
import torch

from agents.encoders import make_encoder
from pretraining.vpr.train import VPRNet, _descriptors, config_from_preset, mine_triplets, train_vpr


def _cfg(pool, out, **kw):
    return config_from_preset("smoke", pool=str(pool.root), out=str(out), image_size=32, n_negatives=2, bank_size=120,
                              queries_per_epoch=32, epochs=2, batch_size=8, pos_radius_m=2.0, eval_radius_m=3.0,
                              neg_radius_m=8.0, device="cpu", **kw)


def test_mined_triplets_respect_poses_and_drives(tiny_pool, tmp_path):
    cfg = _cfg(tiny_pool, tmp_path / "vpr")
    cand = np.arange(len(tiny_pool))
    net = VPRNet(backbone=make_encoder("random", "resnet18"))
    desc = _descriptors(net, tiny_pool, cand, size=32, device=torch.device("cpu"))
    trip = mine_triplets(pool=tiny_pool, candidates=cand, descriptors=desc, cfg=cfg, rng=np.random.default_rng(0))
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
