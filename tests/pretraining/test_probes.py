"""Linear driving probes (pretraining/probes.py) and the representation table CLI (benchmarks/representation.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pretraining.probes import (ProbeFrame, ProbeStore, evaluate_probes, fit_probe, is_hazard, junction_ahead_m,
                                place_recall, score_probe, world_junction_ahead_m)
from pretraining.splits import HeldOutConditionError


def frame(i: int = 0, *, domain: str = "train", drive: int = 0, town: str = "Town01", weather: str = "ClearNoon",
          **kw) -> ProbeFrame:
    kw.setdefault("pose", (float(i), 0.0, 0.0))
    return ProbeFrame(domain=domain, drive=drive, step=i, town=town, weather=weather, route=f"{town}-r",
                      split=domain, **kw)


# ------------------------------------------------------------------------------------------ refusals


@pytest.mark.parametrize("bad, named", [
    (dict(town="Town05"), "Town05"), (dict(town="Town02"), "Town02"),  # test-only towns
    (dict(weather="WetSunset"), "WetSunset"), (dict(weather="SoftRainSunset"), "SoftRainSunset"),  # test weathers
    (dict(domain="test", town="Town04", weather="WetSunset"), "Town04"),  # Town04's test routes
])
def test_fit_refuses_test_towns_routes_and_weathers(bad, named):
    frames = [frame(i) for i in range(8)] + [frame(8, **bad)]
    x = torch.randn(len(frames), 4)
    for task in ("hazard", "action"):
        with pytest.raises(ValueError, match=named):
            fit_probe(task=task, features=x, frames=frames, l2=1e-2, seed=0)
    with pytest.raises(HeldOutConditionError):  # the splits' own error, a ValueError
        fit_probe(task="light", features=x, frames=frames, l2=1e-2, seed=0)


# ------------------------------------------------------------------------------ probes on synthetic features


def _hazard_frames(n: int, rng: np.random.Generator, *, drive0: int = 0) -> list[ProbeFrame]:
    """~30 % hazards (a vehicle 10 m ahead), the rest clear; 20 frames per drive."""
    return [frame(i, drive=drive0 + i // 20, vehicle_ahead_m=10.0 if rng.random() < 0.3 else math.inf)
            for i in range(n)]


def test_probe_reads_a_label_the_features_encode_and_not_a_shuffled_one(rng):
    fit, held = _hazard_frames(400, rng), _hazard_frames(400, rng, drive0=100)
    y = lambda fr: torch.tensor([float(f.hazard) for f in fr])  # noqa: E731
    feats = lambda fr: torch.cat([torch.randn(len(fr), 15), 3.0 * y(fr)[:, None] + 0.3 * torch.randn(len(fr), 1)], 1)  # noqa: E731
    xf, xh = feats(fit), feats(held)
    probe = fit_probe(task="hazard", features=xf, frames=fit, l2=1e-2, seed=0)
    assert score_probe(probe, xh, held)["balanced_accuracy"] > 0.95
    shuffled = [fit[j] for j in rng.permutation(len(fit))]  # labels no longer match the features
    probe = fit_probe(task="hazard", features=xf, frames=shuffled, l2=1e-2, seed=0)
    assert abs(score_probe(probe, xh, held)["balanced_accuracy"] - 0.5) < 0.12


def test_four_light_classes_and_the_coach_action_regression(rng):
    def make(n, d0):
        return [frame(i, drive=d0 + i // 20, light=int(rng.integers(4)), coach_acc=float(rng.uniform(-1, 1)),
                      coach_steer=float(rng.uniform(-0.5, 0.5))) for i in range(n)]

    def feats(fr):
        onehot = torch.nn.functional.one_hot(torch.tensor([f.light for f in fr]), 4).float()
        act = torch.tensor([[f.coach_acc, f.coach_steer] for f in fr])
        return torch.cat([2 * onehot, act @ torch.tensor([[1.0, 0.5], [-0.3, 2.0]]), torch.randn(len(fr), 6)], 1)

    fit, held = make(300, 0), make(200, 50)
    light = fit_probe(task="light", features=feats(fit), frames=fit, l2=1e-3, seed=1)
    assert score_probe(light, feats(held), held)["balanced_accuracy"] > 0.95
    action = fit_probe(task="action", features=feats(fit), frames=fit, l2=1e-2, seed=1)
    s = score_probe(action, feats(held), held)
    assert s["acc_r2"] > 0.95 and s["steer_r2"] > 0.95 and s["acc_mae"] < 0.1


def test_evaluate_probes_fits_on_train_drives_and_scores_both_domains(rng):
    def make(domain, town, weather, n_drives):
        return [frame(i, domain=domain, drive=i // 20, town=town, weather=weather,
                      walker_ahead_m=8.0 if rng.random() < 0.5 else math.inf, junction_ahead_m=5.0 * (i % 7))
                for i in range(20 * n_drives)]

    frames = {"train": make("train", "Town03", "WetNoon", 10), "test": make("test", "Town05", "WetSunset", 4)}
    feats = {d: torch.cat([torch.tensor([[float(f.hazard), float(f.junction)] for f in fr]) * 3,
                           torch.randn(len(fr), 6)], 1) for d, fr in frames.items()}
    res = evaluate_probes(feats, frames, seeds=(0, 1, 2))
    assert len(res["held_out_drives"]) == 3 and not set(res["held_out_drives"]) & set(res["fit_drives"])
    for task in ("hazard", "junction"):
        for domain in ("train", "test"):
            assert res["summary"][task][domain]["balanced_accuracy"]["mean"] > 0.95
    assert 0.4 < res["summary"]["light"]["train"]["balanced_accuracy"]["mean"] <= 1.0  # one class: trivial
    assert set(res["per_seed"]) == {0, 1, 2}


def test_place_recall_finds_the_same_place_on_another_drive(rng):
    frames = [frame(i, drive=d, pose=(2.0 * (i % 30), 0.0, 0.0)) for d in range(3) for i in range(30 * d, 30 * d + 30)]
    place = torch.tensor([[np.cos(f.pose[0] / 10), np.sin(f.pose[0] / 10), f.pose[0] / 60] for f in frames])
    good = place_recall(place + 0.001 * torch.randn(len(frames), 3), frames, query_drives=[0])
    assert good["R@1"] == 1.0 and good["queries"] == 30
    noise = place_recall(torch.randn(len(frames), 64), frames, query_drives=[0])
    assert noise["R@1"] < 0.5


# ------------------------------------------------------------------------------------------- labels


def test_junction_ahead_on_a_hand_made_route():
    conn = np.array([False, False, True, False])  # lane 2 is a junction connector
    lane = np.array([0] * 40 + [2] * 10 + [1] * 30)  # route points 0.5 m apart
    s = 0.5 * np.arange(len(lane))
    assert junction_ahead_m(lane_is_connector=conn, route_lane=lane, route_s=s, k=0) == pytest.approx(20.0)
    assert junction_ahead_m(lane_is_connector=conn, route_lane=lane, route_s=s, k=44) == 0.0  # on the connector
    assert junction_ahead_m(lane_is_connector=conn, route_lane=lane, route_s=s, k=60) == math.inf  # past it
    assert junction_ahead_m(lane_is_connector=conn, route_lane=lane, route_s=s, k=0, max_m=15.0) == math.inf
    assert frame(junction_ahead_m=19.5).junction and not frame(junction_ahead_m=20.0).junction
    assert is_hazard(19.9, math.inf) and is_hazard(math.inf, 3.0) and not is_hazard(20.0, math.inf)


def test_hazard_and_junction_labels_in_a_real_world_state():
    """A vehicle, then a walker, put on the ego's route 10 m / 30 m ahead; the ego put 10 m before a junction."""
    from carlalite_env.env import LeaderboardLiteEnv
    from carlalite_env.world.world import EGO_LENGTH

    env = LeaderboardLiteEnv(split="train", route="Town01-train-00", traffic="busy", obs_keys=["speed"])
    env.reset(seed=0)
    w = env.world
    r, t = w.route, w.town
    conn = np.flatnonzero(t.lane_is_connector[r.lane])
    k0 = int(conn[0]) - 20  # 10 m before the route's first junction
    assert k0 > 0
    w.k = k0
    w.ego.position, w.ego.heading = r.xy[k0].copy(), float(r.heading[k0])
    assert world_junction_ahead_m(w) == pytest.approx(10.0, abs=0.01)
    w.traffic.xy[:] = w.traffic.xy.mean(0) + 1e4  # everyone far away
    w.walkers.xy[:] = w.walkers.xy.mean(0) + 1e4

    def scene():
        w._hazards_key = None  # hazards are cached per step
        return env._info({}, None)["scene"]

    for agents, key, half in ((w.traffic, "vehicle_ahead_m", 0.5 * w.traffic.length[0]),
                              (w.walkers, "walker_ahead_m", 0.0)):
        for metres, hazard in ((10.0, True), (30.0, False)):
            agents.xy[0] = r.xy[k0 + int(metres / 0.5)]
            sc = scene()
            assert sc[key] == pytest.approx(metres - 0.5 * EGO_LENGTH - half, abs=0.6)  # bumper to bumper
            assert is_hazard(sc["vehicle_ahead_m"], sc["walker_ahead_m"]) == hazard
        agents.xy[0] += 1e4
    assert scene()["vehicle_ahead_m"] == math.inf and scene()["walker_ahead_m"] == math.inf


# --------------------------------------------------------------------------------- store and the CLI


def test_store_commits_whole_drives_and_ignores_a_killed_writer(tmp_path):
    store = ProbeStore(tmp_path / "d", image_shape=(4, 6, 3))
    imgs = np.zeros((3, 4, 6, 3), np.uint8)
    assert store.add_drive("train", imgs, [frame(i) for i in range(3)]) == 0
    (tmp_path / "d" / "train" / "drive_000001.npy").write_bytes(b"half")  # its index never landed
    assert store.drives("train") == [0] and store.n_frames("train") == 3
    assert store.add_drive("train", imgs[:2], [frame(i, drive=1) for i in range(2)]) == 1
    assert store.n_frames("train") == 5 and [b.shape[0] for b in store.image_batches("train", batch_size=4)] == [4, 1]
    with pytest.raises(ValueError, match="domain"):
        store.add_drive("test", imgs, [frame(i) for i in range(3)])


def test_encoder_specs():
    from benchmarks.representation import EncoderSpec, parse_encoder_spec

    assert parse_encoder_spec("random") == EncoderSpec(name="random", method="random")
    assert parse_encoder_spec("dino=a/b.pth") == EncoderSpec(name="dino", method="dino", path="a/b.pth")
    assert parse_encoder_spec("frac=supervised:x.pth") == EncoderSpec(name="frac", method="supervised", path="x.pth")
    assert parse_encoder_spec("rnd=random") == EncoderSpec(name="rnd", method="random")
    assert parse_encoder_spec("random_bn") == EncoderSpec(name="random_bn", method="random", recalibrate_bn=True)
    assert parse_encoder_spec("r=random_bn") == EncoderSpec(name="r", method="random", recalibrate_bn=True)
    from agents.encoders import shipped_weights_path

    shipped = parse_encoder_spec("dino_supinit")  # a bare method: its shipped file
    assert shipped == EncoderSpec(name="dino_supinit", method="dino_supinit")
    assert Path(shipped.weights_path("resnet18")).resolve() == shipped_weights_path("dino_supinit", "resnet18")
    assert parse_encoder_spec("dino=a/b.pth").weights_path("resnet18") == "a/b.pth"
    for bad in ("sift", "frac=x.pth", "frac=sift:x.pth", "vpr="):
        with pytest.raises(ValueError, match="METHOD"):
            parse_encoder_spec(bad)


def test_gate_counts_probes_beyond_the_summed_spread():
    from benchmarks.representation import CLASSIFIERS, GATE_COLUMNS, gate

    control = {f"{c}_train_{s}": v for c in GATE_COLUMNS for s, v in (("mean", 0.5), ("std", 0.01))}
    row = dict(control)
    for c in CLASSIFIERS:
        row[f"{c}_train_mean"] = 0.6  # clears 0.5 by more than 0.01 + 0.01
    row["acc_r2_train_mean"] = 0.515  # inside the spread: not counted
    assert gate(row, control) == "fail (3/5)" and gate(row, control, CLASSIFIERS) == "pass (3/3)"
    assert gate(control, control) == "control" and gate(row, None).startswith("n/a")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """Collected by the CLI: 2 drives x 4 frames per domain, real env, busy traffic, the shipped coach."""
    from benchmarks.representation import main

    root = tmp_path_factory.mktemp("probe") / "data"
    args = ["collect", "--out", str(root), "--frame-skip", "2", "--max-drive-steps", "7"]
    main([*args, "--frames-per-domain", "8"])
    first = (root / "train" / "drive_000000.json").read_text()
    main([*args, "--frames-per-domain", "12"])  # resume: tops up with a new drive, keeps the old ones
    assert (root / "train" / "drive_000000.json").read_text() == first
    return root


def test_collected_frames_are_labelled_per_domain(tiny_data):
    from pretraining.splits import TEST_WEATHERS, TRAIN_TOWNS, TRAIN_WEATHERS

    store = ProbeStore(tiny_data)
    train, test = store.frames("train"), store.frames("test")
    assert len(train) == len(test) == 12 and store.drives("train") == [0, 1, 2]
    assert {f.town for f in train} == {"Town01", "Town03", "Town04"} and {f.split for f in train} == {"train"}
    assert all(f.town in TRAIN_TOWNS and f.weather in TRAIN_WEATHERS for f in train)
    assert {f.town for f in test} == {"Town02", "Town04", "Town05"} and all(f.weather in TEST_WEATHERS for f in test)
    assert {f.step for f in train} == {0, 2, 4, 6}
    assert all(-1 <= f.coach_acc <= 1 and -1 <= f.coach_steer <= 1 for f in train + test)
    assert next(store.image_batches("test", batch_size=64)).shape == (12, 72, 128, 3)


def test_table_cli_end_to_end(tiny_data, tiny_pool, tmp_path):
    from agents.encoders import make_encoder, save_encoder_checkpoint
    from benchmarks.representation import main

    ckpt = save_encoder_checkpoint(tmp_path / "sup.pth", encoder=make_encoder("random", seed=5), method="supervised")
    argv = ["table", "--data", str(tiny_data), "--encoder", "random", "--encoder", f"sup=supervised:{ckpt}",
            "--encoder", "random_bn", "--bn-pool", str(tiny_pool.root), "--encoder", "vpr",
            "--out", str(tmp_path / "res" / "representation")]
    main(argv)
    md = (tmp_path / "res" / "representation.md").read_text()
    assert md.startswith(f"<!-- made by: python -m benchmarks.representation {' '.join(argv)} -->")
    out = json.loads((tmp_path / "res" / "representation.json").read_text())
    assert [r["encoder"] for r in out["rows"]] == ["random", "sup", "random_bn", "vpr"]
    assert out["rows"][0]["gate"] == out["rows"][0]["gate_classification"] == "control"
    for r in out["rows"][1:]:
        assert r["gate"].startswith(("pass", "fail")) and r["gate"].endswith("/5)")
        assert r["gate_classification"].startswith(("pass", "fail")) and r["gate_classification"].endswith("/3)")
    assert out["rows"][2]["features"].startswith("random_bn-") and "`random_bn`" in md
    assert out["rows"][3]["path"].endswith("agents/encoder_weights/vpr_resnet18.pth")  # the shipped file
    assert (tmp_path / "res" / "representation.csv").read_text().startswith("encoder,method")
    assert len(list((tiny_data / "features").glob("*.pt"))) == 4  # cached per (encoder, data)
    main(argv)  # from the cache: the same table
    again = json.loads((tmp_path / "res" / "representation.json").read_text())
    assert json.dumps(again["rows"]) == json.dumps(out["rows"])


def test_random_bn_cache_key_follows_the_pool_records(tiny_pool, tmp_path):
    import shutil

    from benchmarks.representation import _pool_fingerprint

    copy = tmp_path / "copy"
    shutil.copytree(tiny_pool.root, copy)
    assert _pool_fingerprint(str(copy)) == _pool_fingerprint(str(tiny_pool.root))
    shard = sorted(copy.glob("shard_*.json"))[0]
    shard.write_text(shard.read_text() + "\n")  # other records: a rebuilt pool under the same folder name
    assert _pool_fingerprint(str(copy)) != _pool_fingerprint(str(tiny_pool.root))
    with pytest.raises(FileNotFoundError, match="pretraining.collect"):
        _pool_fingerprint(str(tmp_path / "none"))
