"""DAgger for the CILRS agent: disagreement frames only, beta mixing, resume after a kill, and a real-env smoke."""
import csv
import json
import runpy
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from agents.cilrs import CILRSConfig, load_cilrs
from agents.cilrs.dagger import (AutopilotExpert, CoachExpert, ConstantBeta, DaggerOptions, DaggerTrainer,
                                 LinearBeta, disagreement_mask, make_expert)
from agents.cilrs.data import FrameRecord
from agents.cilrs.data import FrameDataset, list_shards, read_shard_meta, round_dir, round_summary
from agents.cilrs.train import TrainOptions

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"




class FakeEnv(gym.Env):
    """Camera pixels and speed encode the step index t, so a kept frame says which step it came from."""

    def __init__(self, length=40):
        self.observation_space = spaces.Dict({"camera": spaces.Box(0, 255, (12, 20, 3), np.uint8),
                                              "speed": spaces.Box(0, np.inf, (1,), np.float32),
                                              "command": spaces.Discrete(6), "bev": spaces.Box(0, 1, (1,))})
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.length, self.executed, self.resets = length, [], []

    def _obs(self):
        return {"camera": np.full((12, 20, 3), self.t % 256, np.uint8), "speed": np.array([self.t], np.float32),
                "command": self.t % 6, "bev": np.zeros(1, np.float32)}

    def reset(self, *, seed=None, options=None):
        self.t = 0
        self.resets.append((seed, options))
        return self._obs(), {}

    def step(self, action):
        self.executed.append(np.asarray(action, np.float32))
        self.t += 1
        done = self.t >= self.length
        info = {"weather": "ClearNoon", "termination": "completed" if done else None,
                "metrics": {"route_completion": 100.0 * self.t / self.length}}
        return self._obs(), 0.0, done, False, info


class FakeExpert:
    name, obs_keys = "fake", ("bev",)

    def __init__(self, kill_after=None):
        self.calls, self.kill_after = 0, kill_after

    def label(self, env, obs):
        assert "bev" in obs  # the expert sees its own keys
        self.calls += 1
        if self.kill_after is not None and self.calls > self.kill_after:
            raise KeyboardInterrupt("simulated kill")
        return np.array([0.5, 0.0], np.float32)


class FakeAgent:
    """Disagrees with FakeExpert on acc at steps t % 3 == 0 (by 0.3 > 0.2) and on steer at t % 5 == 0 (0.2 > 0.1);
    elsewhere it is within both thresholds (0.1 on acc, 0.05 on steer)."""

    def __init__(self):
        self.seen_keys = set()

    def predict(self, obs, deterministic=True):
        self.seen_keys |= set(obs)
        t = int(obs["speed"][0])
        return np.array([0.5 + (0.3 if t % 3 == 0 else 0.1), 0.2 if t % 5 == 0 else 0.05], np.float32), None


def tiny_trainer(out, *, expert=None, rounds=1, env=None, trainer=None, **dagger):
    env = env or FakeEnv()
    opts = dict(rounds=rounds, demo_frames=30, dagger_steps=30, max_episode_steps=20) | dagger
    return DaggerTrainer(out_dir=out, model_config=CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), seed=0),
                         train_options=TrainOptions(epochs=1, batch_size=64, seed=0),
                         options=DaggerOptions(**opts), expert=expert or FakeExpert(), env_fn=lambda: env,
                         routes=["route-a", "route-b"], log=lambda s: None, **(trainer or {}))


def test_disagreement_rule():
    agent = np.array([[0.0, 0.0], [0.25, 0.0], [0.0, 0.15], [0.19, 0.09]])
    expert = np.zeros((4, 2))
    np.testing.assert_array_equal(disagreement_mask(agent, expert), [False, True, True, False])
    np.testing.assert_array_equal(disagreement_mask(agent, expert, steer_threshold=None), [False, True, False, False])


def test_beta_schedules():
    assert [ConstantBeta(0.3)(r) for r in range(3)] == [1.0, 0.3, 0.3]
    assert [LinearBeta(4)(r) for r in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]


def test_dagger_round_keeps_only_disagreement_frames_with_expert_labels(tmp_path):
    env = FakeEnv(length=40)
    trainer = tiny_trainer(tmp_path / "a", env=env, max_episode_steps=30)
    agent = FakeAgent()
    summary = trainer.collect_round(1, beta=0.0, agent=agent)  # the public call: one episode of 30 steps
    ds = FrameDataset(list_shards(round_dir(tmp_path / "a" / "data", 1)))
    kept_steps = sorted(int(c) for c in ds.gather(range(len(ds)))["camera"][:, 0, 0, 0])
    assert kept_steps == [t for t in range(30) if t % 3 == 0 or t % 5 == 0]
    batch = ds.gather(range(len(ds)))
    np.testing.assert_array_equal(batch["action"], np.tile([0.5, 0.0], (len(ds), 1)))  # the expert's labels
    np.testing.assert_allclose(batch["agent_action"][:, 0], [0.8 if t % 3 == 0 else 0.6 for t in kept_steps])
    assert summary["visited_steps"] == 30 and summary["frames_kept"] == len(kept_steps)
    assert summary["expert_steps"] == 0 and summary["episodes"] == 1
    assert agent.seen_keys == {"camera", "speed", "command"}  # the agent never sees the privileged keys
    assert all(e[0] != 0.5 for e in env.executed)  # beta = 0: the agent drove every step
    # beta = 1: the expert drives; still only the disagreement frames are kept
    env.executed.clear()
    summary = tiny_trainer(tmp_path / "b", env=env, max_episode_steps=30).collect_round(1, beta=1.0, agent=FakeAgent())
    assert summary["expert_steps"] == 30 and summary["frames_kept"] == len(kept_steps)
    np.testing.assert_array_equal(np.stack(env.executed), np.tile([0.5, 0.0], (30, 1)))


def test_the_old_import_paths_still_reach_the_experts_and_the_collection_rules():
    from agents.cilrs import collect, dagger, experts

    assert dagger.make_expert is experts.make_expert and dagger.EXPERT_CHOICES is experts.EXPERT_CHOICES
    assert dagger.CoachExpert is experts.CoachExpert and dagger.AutopilotExpert is experts.AutopilotExpert
    assert dagger.disagreement_mask is collect.disagreement_mask and dagger.ConstantBeta is collect.ConstantBeta
    assert dagger.LinearBeta is collect.LinearBeta


def test_lockstep_rounds_spend_the_same_step_budget(tmp_path):
    envs = iter([FakeEnv(length=40), FakeEnv(length=40)])
    trainer = DaggerTrainer(out_dir=tmp_path, model_config=CILRSConfig(method="random", arch="resnet18",
                                                                       image_size=(16, 24), seed=0),
                            train_options=TrainOptions(epochs=1, batch_size=64, seed=0),
                            options=DaggerOptions(rounds=0, demo_frames=50, max_episode_steps=20),
                            expert=FakeExpert(), env_fn=lambda: next(envs), routes=["route-a", "route-b"],
                            n_envs=2, log=lambda s: None)
    summary = trainer.collect_round(0)
    metas = [read_shard_meta(s) for s in list_shards(round_dir(tmp_path / "data", 0))]
    # two episodes of 20 at once, then two more share the 10 steps left: the budget is met exactly
    assert summary["visited_steps"] == 50 == sum(m["visited_steps"] for m in metas)
    assert [m["visited_steps"] for m in metas] == [20, 20, 5, 5] and summary["episodes"] == 4
    assert [m["termination"] for m in metas] == ["step_budget"] * 4


def test_coach_expert_labels_and_distillation_targets(tmp_path, rng):
    from agents.coach import Coach, CoachPolicy
    from test_coach_fakeenv import FakeDrivingEnv

    env = FakeDrivingEnv(obs_keys=["camera", "speed", "command", "bev", "measurements"])
    torch.manual_seed(0)
    coach = Coach(policy=CoachPolicy(env.observation_space, env.action_space, lambda _: 1e-4))
    expert = CoachExpert(coach)
    obs, _ = env.reset(seed=0)
    action = expert.label(env, obs)  # the full obs (camera too): the coach reads bev + measurements only
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    targets = expert.distill_targets(obs)
    assert targets["coach_alpha"].shape == (2,) and np.all(targets["coach_alpha"] > 0) and np.isfinite(targets["coach_value"])
    other = env.step(np.array([0.5, 0.1], np.float32))[0]
    batch = expert.distill_batch([obs, other])  # one forward for both: the two separate ones' values
    for j, o in enumerate((obs, other)):
        dist = coach.action_distribution(o)
        np.testing.assert_allclose(batch["coach_alpha"][j], dist["alpha"], rtol=1e-5)
        np.testing.assert_allclose(batch["coach_beta"][j], dist["beta"], rtol=1e-5)
        np.testing.assert_allclose(batch["coach_value"][j], coach.value(o), rtol=1e-5, atol=1e-6)
    frame = {"camera": obs["camera"], "speed": 1.0, "command": 2, "action": action, "agent_action": action, **targets}
    assert FrameRecord.from_frames([frame, frame], (144, 256, 3)).has_coach_targets
    assert isinstance(make_expert("auto", str(tmp_path / "none.zip"), log=lambda s: None), AutopilotExpert)
    with pytest.raises(FileNotFoundError):
        make_expert("coach", str(tmp_path / "none.zip"))


def test_round_zero_keeps_every_expert_frame(tmp_path):
    trainer = tiny_trainer(tmp_path)
    summary = trainer.collect_round(0, beta=1.0)
    assert summary["visited_steps"] == 30 and summary["frames_kept"] == 30 and summary["episodes"] == 2  # 20 + 10
    metas = [read_shard_meta(s) for s in list_shards(round_dir(tmp_path / "data", 0))]
    assert [m["visited_steps"] for m in metas] == [20, 10] and all(m["route"] in ("route-a", "route-b") for m in metas)
    assert np.isnan(FrameDataset.from_rounds(tmp_path / "data", [0]).gather([0])["agent_action"]).all()


def test_resume_after_a_kill_redoes_nothing(tmp_path):
    # run 1: round 0 completes (30 expert calls), then the process "dies" 25 steps into round 1
    with pytest.raises(KeyboardInterrupt):
        tiny_trainer(tmp_path, expert=FakeExpert(kill_after=55)).run()
    a0 = tmp_path / "agents" / "round_00" / "agent.pt"
    assert a0.is_file() and round_summary(tmp_path / "data", 1) is None
    assert not (a0.parent / "train_state.pt").exists()  # Adam's state goes once the round's agent is written
    done_r1 = list_shards(round_dir(tmp_path / "data", 1))
    assert [read_shard_meta(s)["visited_steps"] for s in done_r1] == [20]  # the first round-1 episode is whole
    stamps = {p: p.stat().st_mtime_ns for p in [a0, *done_r1, *list_shards(round_dir(tmp_path / "data", 0))]}
    # run 2, same options: only the rest of round 1 (10 steps) is driven, then round 1 trains
    expert = FakeExpert()
    agents = tiny_trainer(tmp_path, expert=expert).run()
    assert expert.calls == 10
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert [p.name for p in agents] == ["agent.pt", "agent.pt"] and agents[1].parent.name == "round_01"
    with open(tmp_path / "dagger_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["round"]) for r in rows] == [0, 1] and int(rows[1]["train_frames"]) == 30 + int(rows[1]["frames_kept"])
    # run 3: everything is done; nothing runs. A changed option is refused.
    expert = FakeExpert()
    tiny_trainer(tmp_path, expert=expert).run()
    assert expert.calls == 0
    with pytest.raises(ValueError, match="acc_threshold"):
        tiny_trainer(tmp_path, acc_threshold=0.3).run()
    # an options field added after the run started reads as its default: the run still resumes
    saved = json.loads((tmp_path / "options.json").read_text())
    del saved["model"]["freeze"]
    (tmp_path / "options.json").write_text(json.dumps(saved))
    tiny_trainer(tmp_path).run()


def test_example_smoke_on_the_real_env(tmp_path):
    """examples/train_cilrs_dagger.py at tiny size: round 0 + 1 DAgger round, autopilot expert, real env."""
    mod = runpy.run_path(str(EXAMPLES / "train_cilrs_dagger.py"))
    o = mod["parse_options"](["--preset", "smoke", "--out", str(tmp_path), "--rounds", "1", "--demo-frames", "24",
                              "--dagger-steps", "16", "--max-episode-steps", "12", "--epochs", "1",
                              "--image-size", "32", "--store-size", "32", "--expert", "autopilot"])
    route = "Town01-train-00"  # one town: each new town costs a ~2 s load
    trainer = mod["build_trainer"](o, log=lambda s: None, routes=[route])
    assert isinstance(trainer.expert, AutopilotExpert) and "bev" not in trainer.obs_keys
    agents = trainer.run()
    assert [p.parent.name for p in agents] == ["round_00", "round_01"] and all(p.is_file() for p in agents)
    assert round_summary(tmp_path / "data", 0)["frames_kept"] == 24
    assert round_summary(tmp_path / "data", 1)["visited_steps"] == 16
    ds = FrameDataset.from_rounds(tmp_path / "data", [0])
    assert ds.camera_shape == (32, 57, 3)
    env = gym.make("LeaderboardLite-v0", split="train", obs_keys=["camera", "speed", "command"])
    obs, _ = env.reset(seed=0, options={"route": route})
    action, _ = load_cilrs(agents[1]).predict(obs)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)


def test_example_drive_preset_covers_routes_with_noise_and_a_spatial_agent_that_keeps_the_rule(tmp_path):
    """The default preset (docs/cilrs.md's recipe) at tiny size: round 0 drives the routes in turn with recovery
    noise, later rounds without; its agent reads f_E's un-pooled map and acts with the standstill rule."""
    from agents.cilrs.data import list_shards, read_shard_meta, round_dir
    from agents.cilrs.recovery import RecoveryNoiseWrapper

    mod = runpy.run_path(str(EXAMPLES / "train_cilrs_dagger.py"))
    o = mod["parse_options"](["--out", str(tmp_path), "--method", "random", "--rounds", "0", "--demo-frames", "16",
                              "--n-envs", "2", "--epochs", "1", "--batch-size", "8", "--image-size", "32",
                              "--store-size", "32", "--expert", "autopilot"])
    assert o.preset == "drive" and o.mode == "frozen" and o.pool == "spatial" and o.demo_cover and o.demo_noise
    assert o.retrain == "finetune" and o.brake_share == 0.32
    routes = ["Town01-train-00", "Town01-train-01"]
    trainer = mod["build_trainer"](o, log=lambda s: None, routes=routes)
    assert trainer.brake_share == 0.32 and trainer.training_options(1).epochs == 3 and \
        trainer.training_options(1).lr == 3e-5 and trainer.training_options(0).epochs == 1 and \
        trainer.training_options(1).restart_share == 0.5 and trainer.training_options(0).restart_share == 0
    demo_env, later_env = trainer.make_env(0), trainer.make_env(1)
    assert isinstance(demo_env, RecoveryNoiseWrapper) and not isinstance(later_env, RecoveryNoiseWrapper)
    demo_env.close(), later_env.close()
    (agent,) = trainer.run()
    metas = [read_shard_meta(s) for s in list_shards(round_dir(tmp_path / "data", 0))]
    assert sorted(m["route"] for m in metas) == routes  # episode e drives routes[e % 2], not a random draw
    model = load_cilrs(agent)
    assert model.config.pool == "spatial" and model.config.standstill_rule
    assert model.config.overspeed_margin is None and model.config.restart_after_s is None  # the rounds drive without
    (scored,) = mod["scoring_copies"](o, [agent])  # ... and the agent is scored with them: agent_scored.pt beside it
    assert scored == agent.with_name("agent_scored.pt")
    assert (load_cilrs(scored).config.overspeed_margin, load_cilrs(scored).config.restart_after_s) == (2.0, 20.0)


def test_noise_in_the_agents_rounds_is_an_option_with_its_own_peak_and_round_zero_keeps_its_own(tmp_path):
    """--dagger-noise-peak LO HI: rounds >= 1 drive with recovery noise of that peak; round 0's noise (demo_noise)
    keeps RecoveryNoise's defaults; one value, or LO > HI, is refused with the valid form."""
    from agents.cilrs.recovery import RecoveryNoise, RecoveryNoiseWrapper

    mod = runpy.run_path(str(EXAMPLES / "train_cilrs_dagger.py"))
    o = mod["parse_options"](["--out", str(tmp_path), "--method", "random", "--dagger-noise-peak", "0.2", "0.5",
                              "--image-size", "32", "--store-size", "32", "--expert", "autopilot"])
    trainer = mod["build_trainer"](o, log=lambda s: None, routes=["Town01-train-00"])
    assert trainer.options.dagger_noise_peak == (0.2, 0.5)
    demo_env, later_env = trainer.make_env(0), trainer.make_env(1)
    assert isinstance(demo_env, RecoveryNoiseWrapper) and isinstance(later_env, RecoveryNoiseWrapper)
    assert demo_env.noise == RecoveryNoise(seed=0) and later_env.noise.steer_peak == (0.2, 0.5)
    demo_env.close(), later_env.close()
    assert DaggerOptions().recovery_noise(1) is None and DaggerOptions().recovery_noise(0) is None
    with pytest.raises(ValueError, match="LO HI"):
        mod["build_trainer"](mod["parse_options"](["--out", str(tmp_path), "--dagger-noise-peak", "0.2"]))
    with pytest.raises(ValueError, match="steer_peak"):
        DaggerOptions(dagger_noise_peak=(0.5, 0.2))


def test_a_branch_shares_the_collected_rounds_and_trains_them_again_without_driving(tmp_path):
    """tools/dagger_branch.py: rounds 0..K of a finished run shared, agents 0..K-1 copied; the branch retrains
    agent K (here: fine-tuned from agent 0) and collects nothing."""
    branch = runpy.run_path(str(EXAMPLES.parent / "tools" / "dagger_branch.py"))["branch"]
    tiny_trainer(tmp_path / "a").run()
    with pytest.raises(FileNotFoundError, match="round 2"):
        branch(tmp_path / "a", 2, tmp_path / "x")
    out = branch(tmp_path / "a", 1, tmp_path / "b")
    assert (out / "data" / "round_01").is_symlink() and not (out / "agents" / "round_01").exists()
    with pytest.raises(FileExistsError):
        branch(tmp_path / "a", 1, out)
    expert = FakeExpert()
    paths = tiny_trainer(out, expert=expert, retrain="finetune").run()
    assert expert.calls == 0 and all(p.is_file() for p in paths)
    assert [p.parent.name for p in paths] == ["round_00", "round_01"] and paths[0].read_bytes() == \
        (tmp_path / "a" / "agents" / "round_00" / "agent.pt").read_bytes()
    rows = list(csv.DictReader(open(out / "dagger_log.csv")))
    assert [int(r["round"]) for r in rows] == [0, 1]
    # the frame selection and the fine-tune's training are options of the run: a resume with others is refused
    with pytest.raises(ValueError, match="brake_share"):
        tiny_trainer(out, retrain="finetune", trainer={"brake_share": 0.3}).run()
    with pytest.raises(ValueError, match="finetune.epochs"):
        tiny_trainer(out, retrain="finetune", trainer={"finetune_options": TrainOptions(epochs=2)}).run()
