"""Supervised pre-training on scene classes and on an ImageFolder (pretraining/supervised.py)."""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from agents.encoders import make_encoder
from pretraining.labels import SCENE_CLASSES, scene_class
from pretraining.pool import PoolRecord
from pretraining.supervised import config_from_preset, setup_supervised, train_one_epoch, train_supervised


def test_scene_classes_are_16_and_documented():
    assert len(SCENE_CLASSES) == 16 and len(set(SCENE_CLASSES)) == 16
    rec = PoolRecord(episode=0, frame=0, town="Town01", route="r", weather="ClearNoon", pose=(0, 0, 0), light_ahead=3,
                      in_junction=True, vehicle_ahead_m=10.0)
    assert SCENE_CLASSES[scene_class(rec)] == "red/junction/vehicle"


def test_pool_run_resumes_and_exports(tiny_pool, tmp_path):
    kw = dict(pool=str(tiny_pool.root), out=str(tmp_path / "sup"), image_size=32, batch_size=16, epochs=2, device="cpu")
    train_supervised(config_from_preset("smoke", max_steps=4, **kw), progress=False)
    summary = train_supervised(config_from_preset("smoke", **kw), progress=False)
    assert summary["steps"] == 2 * ((len(tiny_pool) - 24) // 16)  # 1 of 6 drives held out
    assert 0.0 <= summary["held_out_acc"][-1][1] <= 1.0
    make_encoder("supervised_scene", "resnet18", weights=summary["encoder"])  # a pool's scene classes: in-domain


def test_image_folder_run(tmp_path, rng):
    for c, colour in enumerate([(255, 0, 0), (0, 0, 255)]):
        (tmp_path / "imgs" / f"class{c}").mkdir(parents=True)
        for i in range(10):
            img = np.clip(np.array(colour) + rng.normal(0, 30, (24, 24, 3)), 0, 255).astype(np.uint8)
            Image.fromarray(img).save(tmp_path / "imgs" / f"class{c}" / f"{i}.png")
    cfg = config_from_preset("smoke", image_folder=str(tmp_path / "imgs"), out=str(tmp_path / "sup"), image_size=24,
                             batch_size=8, epochs=10, lr=3e-3, device="cpu")
    summary = train_supervised(cfg, progress=False)
    assert summary["held_out_acc"][-1][1] == 1.0  # red vs blue is learnable in a few steps


def test_killed_after_epoch_one_and_resumed_equals_an_uninterrupted_run(tiny_pool, tmp_path):
    kw = dict(pool=str(tiny_pool.root), image_size=32, batch_size=16, epochs=2, device="cpu")
    full = train_supervised(config_from_preset("smoke", out=str(tmp_path / "full"), **kw), progress=False)
    n_epoch = (len(tiny_pool) - 24) // 16  # 1 of 6 drives held out
    train_supervised(config_from_preset("smoke", out=str(tmp_path / "kill"), max_steps=n_epoch, **kw), progress=False)
    resumed = train_supervised(config_from_preset("smoke", out=str(tmp_path / "kill"), **kw), progress=False)
    assert resumed["steps"] == full["steps"] == 2 * n_epoch
    assert (resumed["first_loss"], resumed["last_loss"], resumed["held_out_acc"]) == (
        full["first_loss"], full["last_loss"], full["held_out_acc"])
    logs = [[(r.split(",")[:4]) for r in (tmp_path / d / "log.csv").read_text().splitlines()] for d in ("full", "kill")]
    assert logs[0] == logs[1]  # every step's loss and lr, and the held-out rows (images_per_s left out)
    weights = [torch.load(tmp_path / d / "encoder.pth", weights_only=True)["state_dict"] for d in ("full", "kill")]
    for k in weights[0]:
        assert torch.equal(weights[0][k], weights[1][k]), k


def test_train_one_epoch_returns_the_mean_of_what_it_logged(tiny_pool, tmp_path):
    cfg = config_from_preset("smoke", pool=str(tiny_pool.root), out=str(tmp_path / "sup"), image_size=32,
                             batch_size=16, epochs=2, device="cpu")
    t = setup_supervised(cfg)
    stats = train_one_epoch(t, bar=tqdm(disable=True))
    losses = [float(r["loss"]) for r in t.run.log.read() if r["loss"]]
    assert stats["steps"] == len(losses) == t.n_steps_epoch == t.run.step
    assert abs(stats["loss"] - np.mean(losses)) < 1e-4  # the log rounds to 5 decimals
