"""CILRS data shards and supervised training: the loss as the paper's equations, schedule, kill and resume."""
import json

import numpy as np
import pytest
import torch

from agents.cilrs import CILRS, CILRSConfig
from agents.cilrs.data import FrameDataset, FrameRecord, FrameSubset, LabelledFrames, list_shards, shard_dir, write_shard
from agents.cilrs.model import read_cilrs_file
from agents.cilrs.train import STATE_NAME, TrainOptions, cilrs_loss, lr_at, train_cilrs




def record(rng, n, *, coach=False, hw=(16, 24)):
    cmd = rng.integers(0, 6, n)
    kw = dict(coach_alpha=rng.uniform(1, 5, (n, 2)), coach_beta=rng.uniform(1, 5, (n, 2)),
              coach_value=rng.normal(size=n)) if coach else {}
    return FrameRecord(camera=rng.integers(0, 256, (n, *hw, 3), dtype=np.uint8), speed=rng.uniform(0, 8, n),
                       command=cmd, action=np.stack([np.tanh(cmd / 3.0 - 1), np.zeros(n)], 1),
                       agent_action=np.full((n, 2), np.nan), **kw)


def test_loss_equals_the_hand_computation():
    pred = torch.tensor([[0.5, -0.2], [0.0, 0.3]])
    target = torch.tensor([[0.1, 0.1], [-1.0, 0.3]])
    pred_s, target_s = torch.tensor([0.2, 0.9]), torch.tensor([0.5, 0.5])
    out = cilrs_loss(pred_action=pred, target_action=target, pred_speed=pred_s, target_speed=target_s, lambda_speed=0.05)
    action_l1 = ((0.4 + 0.3) + (1.0 + 0.0)) / 2  # ||a_hat - a||_1 per frame, mean over the batch
    speed_l1 = (0.3 + 0.4) / 2
    assert out["action_l1"].item() == pytest.approx(action_l1)
    assert out["speed_l1"].item() == pytest.approx(speed_l1)
    assert out["loss"].item() == pytest.approx(action_l1 + 0.05 * speed_l1)


def test_lr_steps_down_from_the_15th_epoch():
    lrs = [lr_at(e, lr=1e-4, step_epoch=15, gamma=0.1) for e in range(20)]
    assert lrs[:14] == [1e-4] * 14 and lrs[14:] == pytest.approx([1e-5] * 6)


def test_every_training_set_declares_its_inputs_and_the_loss_reads_the_declaration(tmp_path, rng):
    from agents.cilrs.frozen import FeatureCache, FeatureDataset
    from agents.cilrs.train import batch_loss

    write_shard(record(rng, 6), shard_dir(tmp_path / "data", 0, 0),
                meta={"route": "Town01-train-00", "weather": "ClearNoon"})
    frames = FrameDataset(list_shards(tmp_path / "data" / "round_00"))
    config = CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), freeze="all", seed=0)
    features = FeatureDataset(frames.shards, FeatureCache(model=CILRS(config), cache_dir=tmp_path / "f", log=print))
    for ds, kind in ((frames, "camera"), (FrameSubset(frames, [4, 1]), "camera"), (features, "feature"),
                     (FrameSubset(features, [0, 2]), "feature")):
        assert isinstance(ds, LabelledFrames) and ds.inputs == kind
    model = CILRS(config).eval()
    with torch.no_grad():  # the same frames through the whole network and through the head on cached features
        live = batch_loss(model, frames.gather([0, 3]), 0.05, inputs="camera")["loss"]
        cached = batch_loss(model, features.gather([0, 3]), 0.05, inputs="feature")["loss"]
    torch.testing.assert_close(live, cached)

    class Undeclared:  # a dataset that does not say what its batches hold is refused, by name
        def __len__(self):
            return 1

    with pytest.raises(TypeError, match="Undeclared declares inputs=None"):
        train_cilrs(model=model, dataset=Undeclared(), options=TrainOptions(epochs=1), out_dir=tmp_path / "x")


def test_a_partly_frozen_encoder_trains_on_its_cached_stages_as_on_frames(tmp_path, rng):
    """freeze="4": the cache holds layer3's map; the loss on it equals the whole network's on the frames, and a fit
    on the cache changes layer4 and leaves the fixed stages as they were."""
    from agents.cilrs.frozen import FeatureCache, FeatureDataset
    from agents.cilrs.train import batch_loss

    write_shard(record(rng, 6, hw=(32, 48)), shard_dir(tmp_path / "data", 0, 0),
                meta={"route": "Town01-train-00", "weather": "ClearNoon"})
    frames = FrameDataset(list_shards(tmp_path / "data" / "round_00"))
    config = CILRSConfig(method="random", arch="resnet18", image_size=(32, 48), freeze="4", pool="spatial", seed=0)
    cache = FeatureCache(model=CILRS(config), cache_dir=tmp_path / "f", log=print)
    features = FeatureDataset(frames.shards, cache)
    model = CILRS(config)
    assert cache.dim == int(np.prod(model.frozen_shape)) and features.arrays["feature"].dtype == np.float16
    model.eval()
    with torch.no_grad():
        live = batch_loss(model, frames.gather([0, 3]), 0.05, inputs="camera")["loss"]
        cached = batch_loss(model, features.gather([0, 3]), 0.05, inputs="feature")["loss"]
    torch.testing.assert_close(live, cached, rtol=2e-3, atol=2e-3)  # the cache is float16
    before = {k: v.clone() for k, v in model.encoder.state_dict().items()}
    train_cilrs(model=model, dataset=features, options=TrainOptions(epochs=1, batch_size=3), out_dir=tmp_path / "fit")
    after = model.encoder.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith("layer4."))
    assert not torch.equal(before["layer4.0.conv1.weight"], after["layer4.0.conv1.weight"])


def test_frame_record_validates(rng):
    good = record(rng, 4)
    assert len(good) == 4 and not good.has_coach_targets
    with pytest.raises(ValueError, match="action"):
        FrameRecord(**{**good.__dict__, "action": np.full((4, 2), 2.0)})
    with pytest.raises(ValueError, match="speed"):
        FrameRecord(**{**good.__dict__, "speed": np.zeros(3)})
    with pytest.raises(ValueError, match="all of"):
        FrameRecord(**{**good.__dict__, "coach_value": np.zeros(4)})


def test_shards_round_trip_and_union_of_rounds(tmp_path, rng):
    recs = {(0, 0): record(rng, 5, coach=True), (0, 1): record(rng, 0, coach=False), (1, 0): record(rng, 3, coach=True)}
    for (r, e), rec in recs.items():
        write_shard(rec, shard_dir(tmp_path, r, e), meta={"visited_steps": 7})
    with pytest.raises(FileExistsError):
        write_shard(recs[(0, 0)], shard_dir(tmp_path, 0, 0))
    assert [p.name for p in list_shards(tmp_path / "round_00")] == ["ep_00000", "ep_00001"]
    assert json.loads((shard_dir(tmp_path, 0, 1) / "meta.json").read_text()) == {"frames": 0, "visited_steps": 7}
    ds = FrameDataset.from_rounds(tmp_path, [0, 1])
    assert len(ds) == 8 and "coach_alpha" in ds.keys  # the empty shard is skipped, so every shard has the targets
    batch = ds.gather([7, 0, 5])
    np.testing.assert_array_equal(batch["camera"][0], recs[(1, 0)].camera[2])
    np.testing.assert_array_equal(batch["camera"][1], recs[(0, 0)].camera[0])
    np.testing.assert_array_equal(batch["action"][2], recs[(1, 0)].action[0])
    item = ds[4]
    assert item["camera"].dtype == torch.uint8 and item["command"].item() == recs[(0, 0)].command[4]
    assert len(FrameDataset.from_rounds(tmp_path, [0])) == 5


class Killed(Exception):
    pass


class TinyEncoder(torch.nn.Module):
    """A stand-in f_E so the training test costs milliseconds per step (the architecture is tested elsewhere)."""

    out_dim = 8

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 8, 3, stride=2)
        self.bn = torch.nn.BatchNorm2d(8)

    def forward(self, x):
        return torch.relu(self.bn(self.conv(x))).mean(dim=(2, 3))


def tiny_cilrs(config):
    torch.manual_seed(0)
    return CILRS(config, encoder=TinyEncoder())


def test_training_fits_and_resumes_after_a_kill(tmp_path, rng):
    for e in range(2):
        write_shard(record(rng, 24), shard_dir(tmp_path / "data", 0, e))
    ds = FrameDataset.from_rounds(tmp_path / "data", [0])
    opts = TrainOptions(epochs=3, batch_size=16, lr=1e-3, lr_step_epoch=3, seed=0)
    config = CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), seed=0)

    def kill_after_epoch_2(line):
        if "epoch 2/3" in line:
            raise Killed

    with pytest.raises(Killed):
        train_cilrs(model=tiny_cilrs(config), dataset=ds, options=opts, out_dir=tmp_path / "a", log=kill_after_epoch_2)
    state = torch.load(tmp_path / "a" / STATE_NAME, weights_only=True)
    assert len(json.loads(state["history"])) == 2 and not (tmp_path / "a" / "agent.pt").exists()
    lines = []
    history = train_cilrs(model=tiny_cilrs(config), dataset=ds, options=opts, out_dir=tmp_path / "a", log=lines.append)
    assert "resumed training" in lines[0] and len(history) == 3 and sum("epoch" in x for x in lines[1:]) == 1
    # an uninterrupted run gives the same result: the resumed run continued the same optimisation
    ref = train_cilrs(model=tiny_cilrs(config), dataset=ds, options=opts, out_dir=tmp_path / "b", log=lambda s: None)
    assert [h["loss"] for h in history] == pytest.approx([h["loss"] for h in ref], rel=1e-4)
    assert history[-1]["loss"] < history[0]["loss"]
    assert history[-1]["lr"] == pytest.approx(1e-4)
    assert read_cilrs_file(tmp_path / "a" / "agent.pt")["meta"]["final"]["epoch"] == 3
    with pytest.raises(ValueError, match="other options"):
        train_cilrs(model=tiny_cilrs(config), dataset=ds, options=TrainOptions(epochs=4, batch_size=16),
                    out_dir=tmp_path / "a", log=lambda s: None)


def test_bf16_autocast_trains_on_the_cpu(tmp_path, rng):
    write_shard(record(rng, 32), shard_dir(tmp_path / "data", 0, 0))
    ds = FrameDataset.from_rounds(tmp_path / "data", [0])
    config = CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), seed=0)
    opts = TrainOptions(epochs=3, batch_size=16, lr=1e-3, seed=0, amp=True)  # bf16 autocast of the forward
    history = train_cilrs(model=tiny_cilrs(config), dataset=ds, options=opts, out_dir=tmp_path / "a", log=lambda s: None)
    assert all(np.isfinite(h["loss"]) for h in history) and history[-1]["loss"] < history[0]["loss"]
    state = read_cilrs_file(tmp_path / "a" / "agent.pt")["state_dict"]
    assert all(v.dtype == torch.float32 for v in state.values() if v.is_floating_point())  # weights stay float32
