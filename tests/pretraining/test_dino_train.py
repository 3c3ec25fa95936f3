"""A short DINO run on a tiny synthetic pool (pretraining/dino/train.py)."""

from __future__ import annotations

import shutil

import numpy as np
import torch

from agents.encoders import make_encoder
from pretraining.dino.head import DINOHead
from pretraining.dino.loss import DINOLoss
from pretraining.dino.train import DINOModel, config_from_preset, train_dino
from pretraining.dino.transform import DINOTransform


def _cfg(pool, out, **kw):
    return config_from_preset("smoke", pool=str(pool.root), out=str(out), global_size=32, local_size=16,
                              n_local_crops=2, out_dim=256, hidden_dim=128, bottleneck_dim=64, batch_size=16, epochs=3,
                              lr=0.016, warmup_epochs=1, freeze_last_layer_epochs=0, eval_size=32, device="cpu", **kw)


def _model(cfg, state):
    backbone = make_encoder("random", cfg.arch)
    m = DINOModel(backbone=backbone, head=DINOHead(in_dim=512, out_dim=cfg.out_dim, hidden_dim=cfg.hidden_dim,
                                                    bottleneck_dim=cfg.bottleneck_dim))
    m.load_state_dict(state)
    return m


def test_short_run_lowers_the_loss_without_collapse_and_resumes(tiny_pool, tmp_path):
    out = tmp_path / "dino"
    cfg = _cfg(tiny_pool, out)
    train_dino(_cfg(tiny_pool, out, max_steps=0), progress=False)  # step 0: the initial student
    shutil.copy(out / "checkpoint.pth", tmp_path / "init.pth")
    train_dino(_cfg(tiny_pool, out, max_steps=10), progress=False)
    summary = train_dino(cfg, progress=False)  # resumed after step 10
    steps_per_epoch = (len(tiny_pool) - 24) // 16  # 1 of 6 drives held out
    assert summary["steps"] == 3 * steps_per_epoch

    rows = [line.split(",") for line in (out / "log.csv").read_text().splitlines()[1:]]
    loss_steps = [int(r[0]) for r in rows if r[2]]
    assert loss_steps == list(range(1, summary["steps"] + 1))  # resume lost and repeated nothing
    last = [r for r in rows if r[2]][-1]
    assert float(last[6]) > 1e-3  # teacher per-dim std above a floor: not collapsed to a constant
    assert int(last[7]) > 1  # the batch does not all pick the same prototype
    assert summary["knn"] and all(0.0 <= acc <= 1.0 for _, acc in summary["knn"])
    assert (out / "loss.png").is_file() and (out / "knn.png").is_file()

    # The optimisation lowers eq. (5): against the final teacher and centre, on the same views, the trained
    # student scores lower than the initial one. (The logged loss itself first rises towards log K while the
    # centre, started at 0, catches up; a few dozen steps do not reach the phase where it falls.)
    init, final = torch.load(tmp_path / "init.pth", weights_only=True), torch.load(out / "checkpoint.pth", weights_only=True)
    teacher, s_init, s_final = _model(cfg, final["teacher"]), _model(cfg, init["student"]), _model(cfg, final["student"])
    t = DINOTransform(global_size=32, local_size=16, n_local_crops=2)
    torch.manual_seed(1)
    frames = [t(np.array(tiny_pool.image(i))) for i in range(0, len(tiny_pool), 3)]
    views = [torch.stack([f[v] for f in frames]) for v in range(4)]

    def loss_of(student):
        fn = DINOLoss(out_dim=cfg.out_dim)
        fn.load_state_dict(final["loss"])
        with torch.no_grad():
            return fn(student_output=student(views), teacher_output=teacher(views[:2]), teacher_temp=cfg.teacher_temp).item()

    assert loss_of(s_final) < loss_of(s_init)

    enc = make_encoder("dino", "resnet18", weights=summary["encoder"])
    torch.testing.assert_close(enc.conv1.weight, teacher.backbone.conv1.weight)  # the teacher's backbone is exported
