"""Fine-tuning the cloned coach with PPO (agents/coach/ppo.py CoachPPO, agents/coach/curve.py): the critic
warm-up, the decaying anchor to the starting policy and its rebuild on resume, Roach's exploration term, the learning
curve, and the options' errors. Tiny runs on the fake env (64-step rollouts, 2 epochs)."""

import json
import math
import runpy
from dataclasses import replace as dataclasses_replace
from pathlib import Path

import gymnasium as gym
import numpy as np

import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from agents.coach.curve import append_row, read_curve
from agents.coach.policy import CoachPolicy
from agents.coach.train import (ANCHOR_FILE, EXPLORE_SUGGEST, EXPLORE_TARGETS, CoachTrainOptions, list_checkpoints,
                                train, train_env_kwargs)
from carlalite_env.cli import parse_config
from test_coach_fakeenv import FakeDrivingEnv

REPO = Path(__file__).resolve().parents[2]
EPISODE = 5
INFRACTION_ENV_ID = "CoachFakeInfraction-v0"


class InfractionFakeEnv(FakeDrivingEnv):
    """The fake env whose episodes end terminated by ``reason`` (info["termination"]), with LeaderboardLite's
    info["metrics"] at every step."""

    def __init__(self, *, reason="vehicle_blocked", **kwargs):
        super().__init__(**kwargs)
        self.reason = reason

    def step(self, action):
        obs, reward, _, _, info = super().step(action)
        done = self.t >= self.episode_steps
        metrics = dict(route_completion=80.0, success=False, driving_score=40.0, infractions={"red_light": 1})
        return obs, reward, done, False, dict(info, termination=self.reason if done else None, metrics=metrics)


if INFRACTION_ENV_ID not in gym.registry:
    gym.register(INFRACTION_ENV_ID, entry_point=InfractionFakeEnv, kwargs=dict(episode_steps=EPISODE))


def options(out, **kwargs):
    base = dict(out=str(out), env_id=INFRACTION_ENV_ID, vec_env="lockstep", n_envs=2, n_steps=32, batch_size=64,
                n_epochs=2, checkpoint_every=64, keep_checkpoints=3, progress=False, precision="fp32", target_kl=0.0)
    return CoachTrainOptions(**dict(base, **kwargs))


@pytest.fixture(scope="module")
def start_weights(tmp_path_factory):
    """A starting policy's state dict (as init_from reads one): not the trainer's own fresh init."""
    env = FakeDrivingEnv()
    with th.random.fork_rng():
        th.manual_seed(123)
        policy = CoachPolicy(env.observation_space, env.action_space, lambda _: 1e-4)
    path = tmp_path_factory.mktemp("start") / "start.pth"
    state = policy.state_dict()
    th.save(state, path)
    return path, {k: v.clone() for k, v in state.items()}


def fake_obs(n=4):
    """A batch of the fake env's observations as tensors (the rollout buffer's layout)."""
    obs = [FakeDrivingEnv().reset(seed=s)[0] for s in range(n)]
    return {k: th.as_tensor(np.stack([o[k] for o in obs])) for k in obs[0]}


class Snapshots(BaseCallback):
    """At each rollout start (right after an update): the policy's weights and the logger's train/ values."""

    def __init__(self):
        super().__init__()
        self.weights, self.logged, self.start_kl = {}, {}, None

    def _on_training_start(self):
        if self.model.anchor_policy is not None:
            self.start_kl = self.model.anchor_kl(fake_obs())

    def _on_rollout_start(self):
        step = self.model.num_timesteps
        self.weights[step] = {k: v.detach().clone() for k, v in self.model.policy.state_dict().items()}
        self.logged[step] = {k: v for k, v in self.model.logger.name_to_value.items() if k.startswith("train/")}

    def _on_step(self):
        return True


def is_value_head(key):
    return key.startswith(("mlp_extractor.value_net.", "value_net."))


def test_critic_warmup_leaves_the_actor_bit_identical_and_trains_the_value_head(tmp_path, start_weights):
    path, start = start_weights
    snaps = Snapshots()
    model = train(options(tmp_path / "run", total_steps=128, init_from=str(path), critic_warmup_steps=64),
                  callbacks=[snaps])
    warmed, final = snaps.weights[64], model.policy.state_dict()
    for key, value in start.items():
        if is_value_head(key):
            assert not th.equal(warmed[key], value), key
        else:
            assert th.equal(warmed[key], value), key  # the extractor (shared) and the actor: not a bit moved
    assert snaps.logged[64]["train/critic_warmup"] == 1.0
    # The update of the rollout that starts at 64 is past the warm-up: the actor trains.
    assert model.logger.name_to_value["train/critic_warmup"] == 0.0
    assert not th.equal(final["action_net.alpha_net.weight"], start["action_net.alpha_net.weight"])
    assert not th.equal(final["features_extractor.cnn.0.weight"], start["features_extractor.cnn.0.weight"])


def test_anchor_starts_at_zero_kl_decays_and_resume_rebuilds_it_from_the_start(tmp_path, start_weights):
    path, start = start_weights
    out = tmp_path / "run"
    snaps = Snapshots()
    fresh = options(out, total_steps=128, init_from=str(path), anchor_coef=0.5, anchor_decay_steps=128)
    model = train(fresh, callbacks=[snaps])
    saved = th.load(out / ANCHOR_FILE, weights_only=True)
    for key, value in start.items():  # the anchor is the starting policy, bit for bit
        assert th.equal(saved[key], value) and th.equal(model.anchor_policy.state_dict()[key], value), key
    assert snaps.start_kl.shape == (4,) and snaps.start_kl.abs().max() < 1e-6  # KL(pi_start || pi) = 0 at the start
    # w(t) = 0.5 x max(0, 1 - t / 128): the update at 64 env steps weighs it 0.25, the one at 128 nothing.
    assert [model.anchor_weight(t) for t in (0, 64, 128, 1000)] == [0.5, 0.25, 0.0, 0.0]
    assert snaps.logged[64]["train/anchor_coef"] == 0.25 and model.logger.name_to_value["train/anchor_coef"] == 0.0
    assert 0 <= snaps.logged[64]["train/anchor_kl"] < 0.01  # two small Adam steps from the start
    assert model.anchor_kl(fake_obs()).min() > 0  # trained: the policy has left the anchor
    model.critic_warmup_steps = 64  # the decay starts after the critic warm-up
    assert [model.anchor_weight(t) for t in (64, 128, 192)] == [0.5, 0.25, 0.0]

    # As if killed before its last checkpoint: resume from 64 steps; the anchor is the start again, not step 64.
    list_checkpoints(out)[-1].unlink()
    bytes_before = (out / ANCHOR_FILE).read_bytes()
    resumed = train(options(out, total_steps=192, resume=True))
    assert resumed.num_timesteps == 192 and resumed.anchor_coef == 0.5 and resumed.anchor_decay_steps == 128
    assert (out / ANCHOR_FILE).read_bytes() == bytes_before
    for key, value in start.items():
        assert th.equal(resumed.anchor_policy.state_dict()[key], value), key
    (out / ANCHOR_FILE).unlink()  # a fresh clone given only the checkpoints: rebuilt from the first run's init_from
    again = train(options(out, total_steps=256, resume=True))
    for key, value in start.items():
        assert th.equal(again.anchor_policy.state_dict()[key], value), key
    (out / ANCHOR_FILE).unlink()
    first = json.loads((out / "options.json").read_text())
    (out / "options.json").write_text(json.dumps({**first, "init_from": str(tmp_path / "gone.pth")}))
    # and without the first run's init_from either: a clear error
    with pytest.raises(FileNotFoundError, match="anchor_policy.pth is missing"):
        train(options(out, total_steps=320, resume=True))


def test_anchor_from_other_weights(tmp_path, start_weights):
    # init_from a fresh policy, anchored to start_weights: the anchor file is start_weights, not the starting policy.
    path, start = start_weights
    out = tmp_path / "run"
    model = train(options(out, total_steps=64, anchor_coef=0.5, anchor_from=str(path)))
    saved = th.load(out / ANCHOR_FILE, weights_only=True)
    for key, value in start.items():
        assert th.equal(saved[key], value) and th.equal(model.anchor_policy.state_dict()[key], value), key
    assert json.loads((out / "options.json").read_text())["anchor_from"] == str(path)
    with pytest.raises(FileNotFoundError, match="anchor_from"):
        options(tmp_path / "bad", anchor_from=str(tmp_path / "missing.pth"))


def test_infraction_weight_reaches_the_train_envs_reward(tmp_path):
    from carlalite_env.config import make_config

    assert make_config(**train_env_kwargs(options(tmp_path)))["reward"]["w_infraction"] == 0.0  # Roach's reward
    weighted = make_config(**train_env_kwargs(options(tmp_path, infraction_weight=100.0)))["reward"]
    assert weighted["w_infraction"] == 100.0 and weighted["w_terminal"] == 1.0
    with pytest.raises(ValueError, match="infraction_weight"):
        options(tmp_path, infraction_weight=-1.0)


def test_anchor_at_weight_zero_is_sb3s_own_update(tmp_path, start_weights):
    # The fine-tune update mirrors SB3's PPO.train: with the anchor's weight 0 at every update, the same weights.
    path, _ = start_weights
    plain = train(options(tmp_path / "plain", total_steps=64, init_from=str(path)))
    anchored = train(options(tmp_path / "anchored", total_steps=64, init_from=str(path), anchor_coef=1.0,
                             anchor_decay_steps=1))
    assert anchored.logger.name_to_value["train/anchor_coef"] == 0.0 and "train/anchor_kl" in \
        anchored.logger.name_to_value
    for key, value in plain.policy.state_dict().items():
        assert th.equal(anchored.policy.state_dict()[key], value), key


def test_exploration_term_marks_the_steps_before_an_infraction_with_roachs_target(tmp_path):
    model = train(options(tmp_path / "run", total_steps=64, explore_coef=0.05, explore_steps=3))
    mask, alpha, beta = (model._explore[k] for k in ("mask", "alpha", "beta"))
    assert mask.shape == (32, 2, 2)
    # Episodes of 5 steps end at steps 4, 9, ..., 29 of the rollout ("vehicle_blocked"): their last 3 steps get
    # Roach's "go" on acc, Beta(alpha 2.5, beta 1); steer gets nothing.
    marked = np.array([t % EPISODE >= EPISODE - 3 and t < 30 for t in range(32)], np.float32)
    np.testing.assert_array_equal(mask[:, :, 0], np.stack([marked, marked], axis=1))
    assert not mask[:, :, 1].any()
    assert (alpha[mask[:, :, 0] > 0, 0] == 2.5).all() and (beta[mask[:, :, 0] > 0, 0] == 1.0).all()
    logged = model.logger.name_to_value
    assert logged["train/explore_share"] == pytest.approx(18 / 32) and logged["train/explore_loss"] > 0


def test_exploration_suggestions_name_the_envs_termination_reasons():
    from carlalite_env.env import SEVERE

    reasons = set(SEVERE) | {"stop_infraction", "lateral_deviation", "route_dev", "vehicle_blocked"}
    assert set(EXPLORE_SUGGEST) == reasons and set(EXPLORE_SUGGEST.values()) <= set(EXPLORE_TARGETS)
    assert EXPLORE_TARGETS["go"] == (0, 2.5, 1.0) and EXPLORE_TARGETS["stop"] == (0, 1.0, 1.5)  # Roach's


def test_learning_curve_rows_png_tensorboard_and_resume(tmp_path):
    out = tmp_path / "run"
    train(options(out, total_steps=128, eval_every=64, eval_routes=("a", "b")))
    rows = read_curve(out / "curve.csv")
    assert [r["num_timesteps"] for r in rows] == [0, 64, 128]  # the start, each multiple, the end
    assert all(r["episodes"] == 2 and r["success"] == 0 and r["driving_score"] == 40 and r["route_completion"] == 80
               and r["inf_red_light"] == 2 for r in rows)
    assert math.isnan(rows[0]["term_speed"]) and rows[1]["term_speed"] < 0  # reward terms of the rollout before
    assert rows[1]["ends_vehicle_blocked"] == 12  # 64 steps of 2 envs, 5-step episodes
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from agents.coach.coach_file import load_coach_file

    kept = sorted((out / "curve_policies").iterdir())  # each point's policy, so the best can be scored
    assert [p.name for p in kept] == [f"step_{t:09d}.zip" for t in (0, 64, 128)]
    load_coach_file(kept[-1])
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(next((out / "tensorboard").iterdir()))).Reload()
    assert [e.step for e in events.Scalars("eval/driving_score")] == [0, 64, 128]

    list_checkpoints(out)[-1].unlink()  # killed before its last checkpoint: resume from 64
    train(options(out, total_steps=192, resume=True, eval_every=64, eval_routes=("a", "b")))
    assert [r["num_timesteps"] for r in read_curve(out / "curve.csv")] == [0, 64, 128, 192]
    assert len(open(out / "curve.csv").read().splitlines()) == 1 + 5  # appended only: the lost 128 stays in the file

    main = runpy.run_path(str(REPO / "tools" / "coach_curve.py"))["main"]
    png = main([str(out / "curve.csv"), "--out", str(tmp_path / "curve.png")])
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_read_curve_lets_a_resumed_run_replace_the_lost_rows(tmp_path):
    csv = tmp_path / "curve.csv"
    for step, ds in ((0, 1.0), (64, 2.0), (128, 3.0), (64, 4.0)):
        append_row(csv, {"num_timesteps": step, "driving_score": ds})
    assert [(r["num_timesteps"], r["driving_score"]) for r in read_curve(csv)] == [(0, 1.0), (64, 4.0)]
    append_row(csv, {"num_timesteps": 128, "driving_score": 5.0, "term_r_speed": 0.5})  # the header grows
    rows = read_curve(csv)
    assert rows[-1]["term_r_speed"] == 0.5 and math.isnan(rows[0]["term_r_speed"])


def test_fine_tune_options_reject_bad_values_naming_the_valid_ones(tmp_path):
    for name in ("critic_warmup_steps", "anchor_decay_steps", "eval_every", "anchor_coef", "explore_coef"):
        with pytest.raises(ValueError, match=f"{name} must be >= 0"):
            options(tmp_path, **{name: -1})
    with pytest.raises(ValueError, match="explore_steps must be >= 1"):
        options(tmp_path, explore_steps=0)
    with pytest.raises(ValueError, match="dist_type='beta'"):
        options(tmp_path, explore_coef=0.05, dist_type="gaussian")
    with pytest.raises(ValueError, match="learning_rate must be >= 0"):
        options(tmp_path, learning_rate=-1e-5)
    with pytest.raises(ValueError, match="eval_routes"):
        options(tmp_path, eval_every=64, eval_routes=())
    with pytest.raises(ValueError, match="not train routes; valid: Town01-train-00"):
        options(tmp_path, env_id="LeaderboardLite-v0", eval_every=64, eval_routes=("Town01-test-00",))
    parsed = parse_config(CoachTrainOptions, prog="x", description="", argv=[
        "--critic-warmup-steps", "40960", "--anchor-coef", "0.1", "--anchor-decay-steps", "1000000",
        "--explore-coef", "0.05", "--eval-every", "50000", "--eval-routes", "Town01-train-01", "Town04-train-06"])
    assert (parsed.critic_warmup_steps, parsed.anchor_coef, parsed.explore_coef) == (40960, 0.1, 0.05)
    assert parsed.eval_routes == ("Town01-train-01", "Town04-train-06")


def test_a_stage_carries_a_run_to_a_fresh_folder_with_its_weights_steps_anchor_and_curve(tmp_path, start_weights):
    from agents.coach.coach_file import load_coach_file
    from agents.coach.stage import main as stage_main
    from agents.coach.stage import read_stage

    path, start = start_weights
    run = options(tmp_path / "run", total_steps=128, init_from=str(path), anchor_coef=0.5, anchor_decay_steps=256,
                  eval_every=64, eval_routes=("a", "b"))
    model = train(run)
    stage = stage_main(["export", str(tmp_path / "run"), str(tmp_path / "stage")])
    assert read_stage(stage)["num_timesteps"] == 128 and (stage / "tensorboard").is_dir()
    exported = load_coach_file(stage / "policy.zip").state_dict()
    for key, value in model.policy.state_dict().items():
        assert th.equal(exported[key], value), key

    class FirstRollout(BaseCallback):  # the weights and step count the continued run starts from
        def _on_training_start(self):
            self.steps = self.model.num_timesteps
            self.state = {k: v.clone() for k, v in self.model.policy.state_dict().items()}

        def _on_step(self):
            return True

    first = FirstRollout()
    fresh = tmp_path / "fresh"  # a fresh clone: no checkpoint, no anchor file, only the committed stage
    again = train(dataclasses_replace(run, out=str(fresh), total_steps=192, from_stage=str(stage)), callbacks=[first])
    assert first.steps == 128 and again.num_timesteps == 192
    for key, value in exported.items():
        assert th.equal(first.state[key], value), key
    for key, value in start.items():  # the anchor is still the first run's starting policy (its init_from)
        assert th.equal(again.anchor_policy.state_dict()[key], value), key
    assert [r["num_timesteps"] for r in read_curve(fresh / "curve.csv")] == [0, 64, 128, 192]
    with pytest.raises(ValueError, match="learning_rate"):  # other training options than the stage's: refused
        train(dataclasses_replace(run, out=str(tmp_path / "other"), from_stage=str(stage), learning_rate=3e-4))
    with pytest.raises(FileNotFoundError, match="not a coach PPO stage"):
        train(dataclasses_replace(run, out=str(tmp_path / "none"), from_stage=str(tmp_path / "run")))
