"""The run scaffolding the pre-trainers share (pretraining/run.py)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from agents.encoders import load_encoder_checkpoint, make_encoder
from pretraining.common import initial_backbone
from pretraining.run import TrainingRun, last_step, mean_stats, preset_config


@dataclasses.dataclass
class _Cfg:
    out: str
    device: str = "cpu"
    amp: bool = True
    seed: int = 0


def test_resume_restores_state_step_rng_and_cuts_the_log(tmp_path):
    run = TrainingRun(_Cfg(out=str(tmp_path / "run")))
    model = nn.Linear(3, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    assert run.resume(log_fields=["step", "loss"], model=model, optimizer=opt) is None and not run.resumed
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    for step in (1, 2):
        run.log.write(step=step, loss=0.5 * step)
    run.step = 2
    run.save(extra=7)
    expected_draw = torch.rand(3)
    run.log.write(step=3, loss=9.0)  # logged after the last checkpoint: a kill loses it, the resume drops it

    model2 = nn.Linear(3, 2)
    opt2 = torch.optim.SGD(model2.parameters(), lr=0.1, momentum=0.9)
    run2 = TrainingRun(_Cfg(out=str(tmp_path / "run")))
    ckpt = run2.resume(log_fields=["step", "loss"], model=model2, optimizer=opt2)
    assert run2.resumed and run2.step == 2 and ckpt["extra"] == 7 and ckpt["config"]["seed"] == 0
    torch.testing.assert_close(model2.weight, model.weight)
    assert opt2.state_dict()["state"][0]["momentum_buffer"].abs().sum() > 0
    torch.testing.assert_close(torch.rand(3), expected_draw)  # the RNG continues where the checkpoint was taken
    assert [r["step"] for r in run2.log.read()] == ["1", "2"]
    assert not [p for p in (tmp_path / "run").iterdir() if ".tmp" in p.name]  # atomic writes left no temp file


def test_finish_exports_the_encoder_and_summarises(tmp_path):
    run = TrainingRun(_Cfg(out=str(tmp_path / "run")))
    encoder = make_encoder("random", "resnet18")
    run.resume(log_fields=["step", "loss", "acc"], encoder=encoder)
    run.step = 4
    rows = [{"step": "0", "loss": "", "acc": "0.1"}, {"step": "1", "loss": "2.5", "acc": ""},
            {"step": "4", "loss": "1.5", "acc": ""}]
    summary = run.finish(rows, encoder=encoder, method="dino", meta={"acc": 0.1}, summary={"acc": [(0, 0.1)]})
    assert list(summary) == ["steps", "first_loss", "last_loss", "acc", "encoder", "out"]
    assert (summary["steps"], summary["first_loss"], summary["last_loss"]) == (4, 2.5, 1.5)
    saved = load_encoder_checkpoint(summary["encoder"])
    assert saved["method"] == "dino" and saved["meta"]["step"] == 4 and saved["meta"]["acc"] == 0.1
    assert saved["meta"]["config"]["out"] == str(tmp_path / "run")


def test_small_helpers():
    assert last_step(total_steps=10, max_steps=None) == 10 and last_step(total_steps=10, max_steps=3) == 3
    assert last_step(total_steps=10, max_steps=30) == 10
    assert mean_stats([{"loss": 1.0}, {"loss": 2.0}]) == {"steps": 2, "loss": 1.5}
    assert mean_stats([]) == {"steps": 0}
    with pytest.raises(ValueError, match="random.*imagenet.*supervised"):
        initial_backbone("resnet18", "dino")
    import torch

    from agents.encoders import make_encoder

    start = initial_backbone("resnet18", "supervised")  # the shipped fractal-supervised encoder
    torch.testing.assert_close(start.conv1.weight, make_encoder("supervised", "resnet18").conv1.weight)
    presets = {"small": {"_doc": "d", "seed": 3}}
    assert preset_config(_Cfg, presets, "small", out="o") == _Cfg(out="o", seed=3)
    with pytest.raises(ValueError, match=r"\['small'\]"):
        preset_config(_Cfg, presets, "big", out="o")


def test_recalibrate_bn_measures_the_data_and_leaves_the_weights():
    import torch

    from agents.encoders import make_encoder
    from pretraining.common import recalibrate_bn

    enc = make_encoder("random", "resnet18", seed=0)
    weights = {k: v.clone() for k, v in enc.state_dict().items() if "running" not in k and "num_batches" not in k}
    g = torch.Generator().manual_seed(0)
    batches = [(3.0 + 2.0 * torch.randn(8, 3, 32, 32, generator=g), None) for _ in range(3)]
    assert recalibrate_bn(enc, batches) is enc and not enc.training
    bn1 = enc.bn1 if hasattr(enc, "bn1") else next(m for m in enc.modules() if isinstance(m, torch.nn.BatchNorm2d))
    with torch.no_grad():  # the first BatchNorm's mean: the average over all batches of its input's channel means
        conv = next(m for m in enc.modules() if isinstance(m, torch.nn.Conv2d))
        expect = torch.stack([conv(x).mean(dim=(0, 2, 3)) for x, _ in batches]).mean(dim=0)
    torch.testing.assert_close(bn1.running_mean, expect, rtol=1e-4, atol=1e-4)
    assert bn1.momentum == 0.1
    for k, v in enc.state_dict().items():
        if k in weights:
            assert torch.equal(v, weights[k]), k
