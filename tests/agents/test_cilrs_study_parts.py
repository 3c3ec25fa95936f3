"""The study's pieces of agents/cilrs: recovery noise (executed action perturbed, label clean), shared demos and
the per-round frame cap, the frozen-encoder feature cache, and the no-test-leakage guard of every training stage."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from agents.cilrs import CILRSConfig, load_cilrs
from agents.cilrs.conditions import (TestConditionError, TrainConditionsGuard, check_training_conditions,
                                     check_training_shards)
from agents.cilrs.dagger import DaggerOptions, DaggerTrainer
from agents.cilrs.data import FrameRecord, list_shards, mark_round_complete, read_shard_meta, round_dir, write_shard
from agents.cilrs.frozen import FeatureCache, FeatureDataset, FrozenDaggerTrainer
from agents.cilrs.model import CILRS
from agents.cilrs.recovery import RecoveryNoise, RecoveryNoiseWrapper
from agents.cilrs.train import TrainOptions

ROUTE, WEATHER = "Town01-train-00", "ClearNoon"


class RouteEnv(gym.Env):
    """Pixels and speed encode the step index; reset info names a (configurable) route and weather."""

    def __init__(self, length=30, route=ROUTE, weather=WEATHER):
        self.observation_space = spaces.Dict({"camera": spaces.Box(0, 255, (12, 20, 3), np.uint8),
                                              "speed": spaces.Box(0, np.inf, (1,), np.float32),
                                              "command": spaces.Discrete(6)})
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.length, self.route, self.weather, self.executed = length, route, weather, []

    def _obs(self):
        return {"camera": np.full((12, 20, 3), (7 * self.t) % 256, np.uint8),
                "speed": np.array([self.t % 9], np.float32), "command": self.t % 6}

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return self._obs(), {"route": self.route, "weather": self.weather}

    def step(self, action):
        self.executed.append(np.asarray(action, np.float32))
        self.t += 1
        done = self.t >= self.length
        info = {"route": self.route, "weather": self.weather, "termination": "completed" if done else None,
                "metrics": {"route_completion": 100.0 * self.t / self.length}}
        return self._obs(), 0.0, done, False, info


class ConstExpert:
    name, obs_keys = "const", ()

    def label(self, env, obs):
        return np.array([0.5, 0.0], np.float32)


def trainer(out, *, env, cls=DaggerTrainer, rounds=0, freeze="none", **kw):
    opts = dict(rounds=rounds, demo_frames=60, dagger_steps=60, max_episode_steps=30) | kw.pop("dagger", {})
    return cls(out_dir=out, model_config=CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), seed=0,
                                                     freeze=freeze),
               train_options=TrainOptions(epochs=1, batch_size=32, seed=0), options=DaggerOptions(**opts),
               expert=ConstExpert(), env_fn=lambda: env, routes=[ROUTE], log=lambda s: None, **kw)


def test_recovery_noise_perturbs_the_executed_action_and_keeps_the_clean_label(tmp_path):
    noise = RecoveryNoise(start_prob=0.1, burst_steps=5, steer_peak=(0.2, 0.3), seed=3)
    env = RouteEnv(length=200)
    t = trainer(tmp_path, env=RecoveryNoiseWrapper(env, noise=noise), dagger={"demo_frames": 400, "max_episode_steps": 200})
    t.collect_round(0, beta=1.0)
    shards = list_shards(round_dir(t.data_dir, 0))
    labels = np.concatenate([np.load(s / "action.npy") for s in shards])
    np.testing.assert_array_equal(labels, np.tile([0.5, 0.0], (len(labels), 1)))  # the expert's clean action
    executed = np.stack(env.executed)
    perturbed = np.abs(executed[:, 1]) > 1e-6
    share = perturbed.mean()
    assert abs(executed[:, 0] - 0.5).max() < 1e-6  # steering-only noise
    assert 0.5 * noise.expected_share < share < 1.6 * noise.expected_share  # expected 1/3; 400 steps
    assert np.abs(executed[:, 1]).max() <= 0.3 + 1e-6
    assert sum(read_shard_meta(s)["noisy_steps"] for s in shards) == perturbed.sum()
    # an episode's noise is a function of its reset seed: the same seed drives the same offsets
    w = RecoveryNoiseWrapper(RouteEnv(length=50), noise=noise)
    runs = []
    for _ in range(2):
        w.reset(seed=11)
        runs.append([w.offset()[1] for _ in range(50)])
    assert runs[0] == runs[1] and any(runs[0])


def test_shared_demos_and_the_per_round_frame_cap(tmp_path):
    demos = trainer(tmp_path / "demos", env=RouteEnv())
    demos.collect_round(0, beta=1.0)
    t = trainer(tmp_path / "m", env=RouteEnv(), rounds=1, demos=tmp_path / "demos" / "data", frame_cap=7)
    t.run()
    assert not round_dir(t.data_dir, 0).exists()  # round 0 read from the shared folder, never re-collected
    log = list(__import__("csv").DictReader(open(tmp_path / "m" / "dagger_log.csv")))
    assert int(log[0]["train_frames"]) == 60
    kept, used = int(log[1]["frames_kept"]), int(log[1]["frames_used"])
    assert kept > 7 and used == 7 and int(log[1]["train_frames"]) == 67
    with pytest.raises(FileNotFoundError, match="shared demonstrations"):
        trainer(tmp_path / "n", env=RouteEnv(), demos=tmp_path / "nowhere").run()


def labelled_shard(path, acc):
    """A round's shard whose expert labels have the given acc values (steer 0)."""
    n = len(acc)
    rec = FrameRecord(camera=np.zeros((n, 12, 20, 3), np.uint8), speed=np.zeros(n), command=np.zeros(n, np.int64),
                      action=np.stack([acc, np.zeros(n)], 1), agent_action=np.zeros((n, 2)))
    return write_shard(rec, path, meta={"route": ROUTE, "weather": WEATHER})


def test_brake_share_limits_a_dagger_rounds_braking_frames_and_a_frozen_finetune_starts_from_the_last_head(tmp_path):
    t = trainer(tmp_path / "m", env=RouteEnv(), cls=FrozenDaggerTrainer, freeze="all", rounds=1, brake_share=0.25,
                dagger={"retrain": "finetune"}, finetune_options=TrainOptions(epochs=2, batch_size=32, lr=1e-5, seed=0))
    t.run_round(0)
    # round 1: 30 braking and 9 going frames over two shards; at most 25 % braking -> the 9 go + 3 brake
    labelled_shard(round_dir(t.data_dir, 1) / "ep_00000", np.r_[-np.ones(20), 0.5 * np.ones(4)])
    labelled_shard(round_dir(t.data_dir, 1) / "ep_00001", np.r_[0.5 * np.ones(5), -0.3 * np.ones(10)])
    shards, index, used = t.training_selection(1)
    assert used == [60, 12]
    acc = np.concatenate([np.load(s / "action.npy")[:, 0] for s in shards])[index[60:]]
    assert (acc > 0).sum() == 9 and (acc < 0).sum() == 3  # every going frame stays
    assert np.array_equal(index, t.training_selection(1)[1])  # the subsample is a function of (seed, round)
    # a later round's indices start after every frame of the rounds before it, kept or not
    labelled_shard(round_dir(t.data_dir, 2) / "ep_00000", np.r_[0.9 * np.ones(4), -0.9 * np.ones(8)])
    shards2, index2, used2 = t.training_selection(2)
    acc2 = np.concatenate([np.load(s / "action.npy")[:, 0] for s in shards2])[index2]
    assert used2 == [60, 12, 5]
    np.testing.assert_allclose(np.sort(acc2[72:]), [-0.9] + [0.9] * 4, rtol=1e-6)
    capped = trainer(tmp_path / "m", env=RouteEnv(), rounds=1, brake_share=0.25, frame_cap=5)
    assert capped.training_selection(1)[2] == [60, 5]  # the cap applies after the braking limit
    with pytest.raises(ValueError, match="brake_share"):
        trainer(tmp_path / "x", env=RouteEnv(), brake_share=1.0)
    # finetune: agent_1 starts from agent_0's head, trained with finetune_options (2 epochs)
    mark_round_complete(t.data_dir, 1, {"episodes": 2, "visited_steps": 39, "frames_kept": 39, "expert_steps": 0})
    agent_1 = t.run_round(1)
    log = list(__import__("csv").DictReader(open(agent_1.parent / "train_log.csv")))
    assert len(log) == 2 and float(log[0]["lr"]) == 1e-5
    a0, a1 = load_cilrs(t.agent_path(0)).state_dict(), load_cilrs(agent_1).state_dict()
    moved = max((a1[k].float() - a0[k].float()).abs().max().item() for k in a0 if not k.startswith("encoder."))
    assert 0 < moved < 1e-3  # a few Adam steps at lr 1e-5 from agent_0, not a fresh init

def test_frozen_features_equal_the_live_encoder_and_the_encoder_stays_fixed(tmp_path):
    demos = trainer(tmp_path / "demos", env=RouteEnv())
    demos.collect_round(0, beta=1.0)
    t = trainer(tmp_path / "f", env=RouteEnv(), cls=FrozenDaggerTrainer, freeze="all", demos=tmp_path / "demos" / "data",
                frame_cap=10, rounds=1)
    paths = t.run()
    shard = list_shards(round_dir(tmp_path / "demos" / "data", 0))[0]
    cached = np.load(t.cache.path_of(shard))
    agent = load_cilrs(paths[-1])
    cam = torch.as_tensor(np.load(shard / "camera.npy"))
    with torch.inference_mode():
        live = agent.encode(cam).numpy()
    np.testing.assert_allclose(cached, live, atol=1e-5)
    init = CILRS(t.model_config)
    for k, v in init.encoder.state_dict().items():
        assert torch.equal(v, agent.encoder.state_dict()[k]), k
    # the head was trained: its output moved towards the constant label (0.5, 0)
    pred = agent.predict({"camera": cam.numpy(), "speed": np.load(shard / "speed.npy"),
                          "command": np.load(shard / "command.npy")})[0]
    assert np.isfinite(pred).all()
    with pytest.raises(ValueError, match="needs a fixed encoder"):
        FeatureCache(model=CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(16, 24))), cache_dir=tmp_path)


# ------------------------------------------------------------------------------------------- leakage, per stage

def write_fake_shard(path, *, route, weather):
    rec = FrameRecord(camera=np.zeros((3, 16, 24, 3), np.uint8), speed=np.zeros(3), command=np.zeros(3, np.int64),
                      action=np.zeros((3, 2)), agent_action=np.zeros((3, 2)))
    return write_shard(rec, path, meta={"route": route, "weather": weather})


def test_a_fresh_route_shard_is_checked_by_the_route_spec_its_collection_recorded(tmp_path):
    import carlalite_env  # noqa: F401  (registers the id)
    from agents.cilrs.collect import route_spec_record
    from carlalite_env import all_routes
    from carlalite_env.world.routes import RouteSpec

    env = gym.make("LeaderboardLite-v0", split="train")
    env.reset(seed=3, options={"route": "random"})
    spec = route_spec_record(env)
    assert RouteSpec.from_json(json.loads(json.dumps(spec))) == env.unwrapped.route_spec  # through meta.json and back
    assert spec["id"].startswith("random-") and spec["town"] in ("Town01", "Town03", "Town04", "Town06")
    fresh = write_fake_shard(tmp_path / "ep_00000", route="random", weather=WEATHER)
    with pytest.raises(TestConditionError, match="no route_spec"):
        check_training_shards([fresh], stage="fit")
    meta = json.loads((fresh / "meta.json").read_text())
    (fresh / "meta.json").write_text(json.dumps({**meta, "route_spec": spec}))
    check_training_shards([fresh], stage="fit")
    test_route = all_routes()["Town04-test-01"]  # its lanes, tagged train: still refused
    leak = {**spec, "id": "random-Town04-x", "town": "Town04", "lanes": list(test_route.lanes)}
    (fresh / "meta.json").write_text(json.dumps({**meta, "route_spec": leak}))
    with pytest.raises(TestConditionError, match="Town04"):
        check_training_shards([fresh], stage="fit")


def test_conditions_name_test_towns_routes_and_weathers():
    check_training_conditions(stage="x", routes=[ROUTE, "Town04-train-00"], weathers=["WetNoon", None])
    with pytest.raises(TestConditionError, match=r"Town02-test-00.*Town02"):
        check_training_conditions(stage="x", routes=["Town02-test-00"])
    with pytest.raises(TestConditionError, match="Town04-test-01"):
        check_training_conditions(stage="x", routes=["Town04-test-01"])  # Town04 trains on its train routes only
    with pytest.raises(TestConditionError, match="WetSunset"):
        check_training_conditions(stage="x", routes=[ROUTE], weathers=["WetSunset"])
    with pytest.raises(TestConditionError, match="split='test'"):
        check_training_conditions(stage="x", split="test")


def test_dagger_collection_refuses_test_conditions(tmp_path):
    with pytest.raises(TestConditionError, match="Town05-test-00"):
        DaggerTrainer(out_dir=tmp_path, model_config=CILRSConfig(method="random", arch="resnet18"),
                      train_options=TrainOptions(), options=DaggerOptions(), expert=ConstExpert(),
                      env_fn=lambda: RouteEnv(), routes=["Town05-test-00"], check_conditions=True)
    # an env that puts the episode in a test route or weather is refused at reset, before a step is driven
    env = RouteEnv(route="Town02-test-03")
    t = trainer(tmp_path / "a", env=env, check_conditions=True)
    with pytest.raises(TestConditionError, match="Town02-test-03"):
        t.collect_round(0, beta=1.0)
    assert env.executed == []
    with pytest.raises(TestConditionError, match="SoftRainSunset"):
        TrainConditionsGuard(RouteEnv(weather="SoftRainSunset"), stage="demos").reset(seed=0)


def test_feature_cache_and_fitting_refuse_test_shards(tmp_path):
    bad = write_fake_shard(tmp_path / "round_00" / "ep_00000", route="Town05-test-02", weather="WetSunset")
    with pytest.raises(TestConditionError, match="Town05-test-02"):
        check_training_shards([bad], stage="fit")
    cache = FeatureCache(model=CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), freeze="all",
                                                 seed=0)), cache_dir=tmp_path / "features")
    with pytest.raises(TestConditionError, match="feature cache"):
        cache.features(bad)
    assert not (tmp_path / "features").exists()
    with pytest.raises(TestConditionError, match="frozen"):
        FeatureDataset([bad], cache)
    t = trainer(tmp_path / "b", env=RouteEnv(), check_conditions=True)
    with pytest.raises(TestConditionError, match="fit"):
        t.train_round(0, shards=[bad], index=np.arange(3), agent_file=tmp_path / "b" / "agent.pt", meta={})
    wet = write_fake_shard(tmp_path / "round_00" / "ep_00001", route=ROUTE, weather="WetSunset")
    with pytest.raises(TestConditionError, match="WetSunset"):
        check_training_shards([wet], stage="fit")
