"""Tests of the Roach-like coach: Beta distribution (oracle: scipy), policy, file formats, training."""
import io
import json
import os
import pickle
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from scipy import stats
from stable_baselines3 import PPO
from stable_baselines3.common.preprocessing import is_image_space, preprocess_obs
from stable_baselines3.common.vec_env import DummyVecEnv

from agents.coach import DEFAULT_COACH_PATH, BetaDistribution, BevMeasurementsExtractor, Coach, CoachPolicy, load_coach
from agents.coach.distributions import BetaHead
from agents.coach.train import CoachTrainOptions, export_checkpoint, list_checkpoints, train
from test_coach_fakeenv import FAKE_ENV_ID, FakeDrivingEnv

REPO = Path(__file__).resolve().parents[2]
ACTION_SPACE = spaces.Box(-1.0, 1.0, (2,), np.float32)




@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="module")
def obs_space():
    return FakeDrivingEnv().observation_space


def make_policy(obs_space, **kwargs):
    th.manual_seed(0)
    return CoachPolicy(obs_space, ACTION_SPACE, lambda _: 1e-4, **kwargs)


def batch_obs(obs_space, n, rng, extra_camera=False):
    obs = {
        "bev": rng.integers(0, 256, (n, *obs_space["bev"].shape), dtype=np.uint8),
        "measurements": rng.normal(size=(n, 8)).astype(np.float32),
        "speed": np.abs(rng.normal(size=(n, 1))).astype(np.float32),
        "command": rng.integers(0, 6, n),
    }
    if extra_camera:
        obs["camera"] = rng.integers(0, 256, (n, 144, 256, 3), dtype=np.uint8)
    return obs


# --- Beta distribution: oracle tests against scipy.stats.beta on the [-1, 1] box -----------------------

def beta_params(rng, n=64, low=0.2, high=8.0):
    return th.tensor(rng.uniform(low, high, (n, 2))), th.tensor(rng.uniform(low, high, (n, 2)))


def scipy_box_beta(alpha, beta):
    # x ~ Beta(alpha, beta) on (0, 1), a = 2x - 1: scipy's loc=-1, scale=2.
    return stats.beta(alpha.numpy(), beta.numpy(), loc=-1.0, scale=2.0)


def test_beta_log_prob_is_the_density_on_the_action_box(rng):
    alpha, beta = beta_params(rng)
    actions = th.tensor(rng.uniform(-0.999, 0.999, (64, 2)))
    dist = BetaDistribution(2).proba_distribution(alpha, beta)
    expected = scipy_box_beta(alpha, beta).logpdf(actions.numpy()).sum(axis=1)
    np.testing.assert_allclose(dist.log_prob(actions).numpy(), expected, rtol=1e-6, atol=1e-8)


def test_beta_entropy_matches_scipy_on_the_action_box(rng):
    alpha, beta = beta_params(rng)
    dist = BetaDistribution(2).proba_distribution(alpha, beta)
    np.testing.assert_allclose(dist.entropy().numpy(), scipy_box_beta(alpha, beta).entropy().sum(axis=1), rtol=1e-6)


def test_beta_mode_is_the_density_peak(rng):
    alpha, beta = beta_params(rng, n=16, low=1.05, high=8.0)
    mode = BetaDistribution(2).proba_distribution(alpha, beta).mode()
    np.testing.assert_allclose(mode.numpy(), 2 * (alpha - 1) / (alpha + beta - 2) - 1, rtol=1e-6)
    grid = np.linspace(-1, 1, 20001)[:, None, None]
    peak = grid[np.argmax(scipy_box_beta(alpha, beta).pdf(grid), axis=0), 0, 0]
    np.testing.assert_allclose(mode.numpy(), peak, atol=2e-4)


def test_beta_mode_without_an_interior_peak_follows_roach():
    # alpha <= 1 < beta peaks at a = -1; beta <= 1 < alpha at a = +1; both <= 1: the mean.
    alpha = th.tensor([[0.5, 3.0], [0.8, 0.5]])
    beta = th.tensor([[3.0, 0.5], [0.4, 0.5]])
    mode = BetaDistribution(2, min_concentration=0.0).proba_distribution(alpha, beta).mode()
    np.testing.assert_allclose(mode.numpy(), [[-1.0, 1.0], [2 * 0.8 / 1.2 - 1, 0.0]], rtol=1e-6)


def test_beta_samples_stay_inside_the_box_with_finite_log_prob():
    th.manual_seed(0)
    # Extreme concentrations pile samples up against the ends of the box.
    alpha = th.tensor([[0.05, 50.0]]).repeat(5000, 1)
    beta = th.tensor([[50.0, 0.05]]).repeat(5000, 1)
    dist = BetaDistribution(2, min_concentration=0.0).proba_distribution(alpha, beta)
    actions = dist.sample()
    assert actions.dtype == th.float32 and actions.min() >= -1.0 and actions.max() <= 1.0
    assert th.isfinite(dist.log_prob(actions)).all()
    assert th.isfinite(dist.log_prob(th.tensor([[-1.0, 1.0], [1.0, -1.0]]).repeat(2500, 1))).all()


def test_beta_params_api_is_consistent(rng):
    alpha, beta = beta_params(rng, n=8)
    dist = BetaDistribution(2)
    actions, log_prob = dist.log_prob_from_params(alpha, beta)
    assert th.allclose(log_prob, dist.log_prob(actions))
    assert th.equal(dist.actions_from_params(alpha, beta, deterministic=True), dist.mode())
    assert th.equal(dist.alpha, alpha) and th.equal(dist.beta, beta)


def test_beta_head_is_unimodal_and_gradients_reach_alpha_and_beta():
    th.manual_seed(0)
    dist = BetaDistribution(2)
    head = dist.proba_distribution_net(latent_dim=16)
    assert isinstance(head, BetaHead)
    alpha, beta = head(10 * th.randn(32, 16))
    assert (alpha > 1).all() and (beta > 1).all()  # softplus + 1
    dist.proba_distribution(alpha, beta)
    loss = -dist.log_prob(th.rand(32, 2) * 2 - 1).mean() - dist.entropy().mean()
    loss.backward()
    for net in (head.alpha_net, head.beta_net):
        assert net.weight.grad is not None and net.weight.grad.abs().sum() > 0


# --- extractor and policy -------------------------------------------------------------------------------

def test_sb3_treats_the_15_channel_bev_as_a_channel_first_image(obs_space):
    # is_image_space checks channels only on request, so SB3 divides the BEV by 255 for us.
    assert is_image_space(obs_space["bev"]) and not is_image_space(obs_space["bev"], check_channels=True)
    bev = th.full((1, 15, 96, 96), 255, dtype=th.uint8)
    assert preprocess_obs({"bev": bev}, spaces.Dict(bev=obs_space["bev"]))["bev"].max() == 1.0
    assert not BevMeasurementsExtractor(obs_space).scale_bev


def test_extractor_sizes_itself_and_pads_small_bevs(obs_space):
    assert BevMeasurementsExtractor(obs_space).n_flatten == 256 * 3 * 3
    with pytest.raises(ValueError, match="padding"):
        BevMeasurementsExtractor(obs_space, padding="none")  # Roach's valid convs collapse at 96 px
    roach = spaces.Dict(bev=spaces.Box(0, 255, (15, 192, 192), np.uint8), measurements=obs_space["measurements"])
    assert BevMeasurementsExtractor(roach, padding="none").n_flatten == 256 * 2 * 2  # Roach's 192 px stack
    with pytest.raises(ValueError, match="measurements"):
        BevMeasurementsExtractor(spaces.Dict(bev=obs_space["bev"]))


def test_extractor_and_policy_ignore_extra_keys(obs_space, rng):
    policy = make_policy(obs_space)
    obs = batch_obs(obs_space, 3, rng, extra_camera=True)
    tensors = {k: th.as_tensor(obs[k]).float() / (255.0 if k == "bev" else 1.0) for k in ("bev", "measurements")}
    with th.no_grad():
        base = policy.features_extractor(tensors)
        noisy = policy.features_extractor(dict(tensors, camera=th.zeros(3, 1), speed=th.ones(3, 1)))
    assert th.equal(base, noisy)
    actions, _ = policy.predict(obs, deterministic=True)  # the env's full obs, camera included
    sub = {k: obs[k] for k in ("bev", "measurements", "speed", "command")}
    assert np.array_equal(actions, policy.predict(sub, deterministic=True)[0])


@pytest.mark.parametrize("dist_type", ["beta", "gaussian"])
def test_policy_sb3_contract(obs_space, rng, dist_type):
    policy = make_policy(obs_space, dist_type=dist_type)
    obs = batch_obs(obs_space, 4, rng)
    actions, state = policy.predict(obs, deterministic=True)
    assert actions.shape == (4, 2) and state is None and ACTION_SPACE.contains(actions[0])
    single = {k: v[0] for k, v in obs.items()}
    assert policy.predict(single, deterministic=True)[0].shape == (2,)
    tensors, _ = policy.obs_to_tensor(obs)
    values, log_prob, entropy = policy.evaluate_actions(tensors, th.as_tensor(actions))
    assert values.shape == (4, 1) and log_prob.shape == (4,) and entropy.shape == (4,)
    assert policy.predict_values(tensors).shape == (4, 1)
    if dist_type == "beta":
        with th.no_grad():
            mode = policy.get_distribution(tensors).mode()
        np.testing.assert_allclose(actions, mode.numpy(), rtol=1e-6)
        with pytest.raises(ValueError, match="Box"):
            CoachPolicy(obs_space, spaces.Box(0.0, 1.0, (2,), np.float32), lambda _: 1e-4)
    with pytest.raises(ValueError, match="beta"):
        make_policy(obs_space, dist_type="categorical")


# --- PPO checkpoints and the safe coach file ------------------------------------------------------------

@pytest.fixture(scope="module")
def trained_ppo():
    venv = DummyVecEnv([lambda: FakeDrivingEnv()])
    model = PPO(CoachPolicy, venv, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    return model


def test_ppo_save_load_round_trip_gives_identical_actions(trained_ppo, obs_space, rng, tmp_path):
    trained_ppo.save(tmp_path / "ppo.zip")
    loaded = PPO.load(tmp_path / "ppo.zip", device="cpu")
    assert isinstance(loaded.policy, CoachPolicy) and loaded.num_timesteps == trained_ppo.num_timesteps
    obs = batch_obs(obs_space, 5, rng)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], trained_ppo.predict(obs, deterministic=True)[0])


def test_coach_file_round_trip(trained_ppo, obs_space, rng, tmp_path):
    coach = Coach(policy=trained_ppo.policy)
    path = coach.save(tmp_path / "coach.zip")
    with zipfile.ZipFile(path) as archive:
        assert sorted(archive.namelist()) == ["config.json", "policy.pth"]
        config = json.loads(archive.read("config.json"))
        th.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
    assert sorted(config["observation_space"]["spaces"]) == ["bev", "measurements"]
    loaded = load_coach(path)
    obs = batch_obs(obs_space, 6, rng, extra_camera=True)
    np.testing.assert_array_equal(loaded.predict(obs)[0], coach.predict(obs)[0])
    dist, dist_loaded = coach.action_distribution(obs), loaded.action_distribution(obs)
    assert sorted(dist_loaded) == ["alpha", "beta"] and dist_loaded["alpha"].shape == (6, 2)
    np.testing.assert_array_equal(dist_loaded["alpha"], dist["alpha"])
    np.testing.assert_array_equal(loaded.value(obs), coach.value(obs))
    single = {k: v[0] for k, v in obs.items()}
    assert isinstance(loaded.value(single), float) and loaded.action_distribution(single)["beta"].shape == (2,)


def test_gaussian_coach_file_round_trip(obs_space, rng, tmp_path):
    coach = Coach(policy=make_policy(obs_space, dist_type="gaussian"))
    loaded = load_coach(coach.save(tmp_path / "gaussian.zip"))
    assert loaded.dist_type == "gaussian"
    obs = batch_obs(obs_space, 2, rng)
    params = loaded.action_distribution(obs)
    assert sorted(params) == ["mean", "std"]
    np.testing.assert_array_equal(params["mean"], coach.action_distribution(obs)["mean"])
    with pytest.raises(KeyError, match="bev"):
        loaded.predict({"measurements": obs["measurements"]})


class _Trap:
    ran = False

    def __reduce__(self):
        return (_spring, ())


def _spring():
    _Trap.ran = True


def _rewrite(src, dst, **entries):
    with zipfile.ZipFile(src) as archive:
        content = {name: archive.read(name) for name in archive.namelist()}
    content.update(entries)
    content = {k: v for k, v in content.items() if v is not None}
    with zipfile.ZipFile(dst, "w") as archive:
        for name, data in content.items():
            archive.writestr(name, data)
    return dst


def test_corrupt_or_mismatched_coach_files_raise_clear_errors(trained_ppo, tmp_path):
    good = Coach(policy=trained_ppo.policy).save(tmp_path / "good.zip")
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a valid coach file"):
        load_coach(tmp_path / "junk.zip")
    with pytest.raises(ValueError, match="needs config.json and policy.pth"):
        load_coach(_rewrite(good, tmp_path / "noweights.zip", **{"policy.pth": None}))
    trained_ppo.save(tmp_path / "ppo.zip")
    with pytest.raises(ValueError, match="PPO.save checkpoint"):
        load_coach(tmp_path / "ppo.zip")

    state = th.load(io.BytesIO(zipfile.ZipFile(good).read("policy.pth")), weights_only=True)
    key = "value_net.weight"
    bad = dict(state, **{key: th.zeros(1, 3), "extra.weight": th.zeros(1)})
    del bad["action_net.alpha_net.bias"]
    buf = io.BytesIO()
    th.save(bad, buf)
    with pytest.raises(ValueError) as err:
        load_coach(_rewrite(good, tmp_path / "shapes.zip", **{"policy.pth": buf.getvalue()}))
    for name in (key, "extra.weight", "action_net.alpha_net.bias"):
        assert name in str(err.value)

    with pytest.raises(ValueError, match="not a plain state dict"):
        load_coach(_rewrite(good, tmp_path / "trap.zip", **{"policy.pth": pickle.dumps({"w": _Trap()})}))
    assert not _Trap.ran  # nothing from the file was executed

    config = json.loads(zipfile.ZipFile(good).read("config.json"))
    config["policy_kwargs"]["features_extractor_class"] = "os.system"
    with pytest.raises(ValueError, match="unknown policy_kwargs"):
        load_coach(_rewrite(good, tmp_path / "config.zip", **{"config.json": json.dumps(config)}))


def test_missing_coach_file_names_the_path_and_the_training_command(tmp_path):
    with pytest.raises(FileNotFoundError, match="agents.coach.bc collect"):
        load_coach(tmp_path / "absent.zip")
    assert DEFAULT_COACH_PATH.parts[-3:] == ("coach", "checkpoints", "coach.zip")


# --- training: tiny PPO runs, checkpoints, resume, the example script ----------------------------------

def tiny_options(out, **kwargs):
    base = dict(out=str(out), env_id=FAKE_ENV_ID, vec_env="dummy", n_envs=1, n_steps=64, batch_size=64,
                n_epochs=2, checkpoint_every=64, keep_checkpoints=2, progress=False)
    return CoachTrainOptions(**dict(base, **kwargs))


def test_tiny_ppo_run_checkpoints_and_resumes(tmp_path):
    out = tmp_path / "run"
    model = train(tiny_options(out, total_steps=192))
    assert model.num_timesteps == 192
    assert model.env.envs[0].unwrapped.make_kwargs["split"] == "train"  # the train split only
    assert [p.name for p in list_checkpoints(out)] == ["step_000000128.zip", "step_000000192.zip"]
    assert (out / "tensorboard").is_dir()
    with pytest.raises(FileExistsError, match="--resume"):
        train(tiny_options(out, total_steps=512))
    resumed = train(tiny_options(out, total_steps=256, resume=True, export=str(tmp_path / "coach.zip")))
    assert resumed.num_timesteps == 256 and resumed._n_updates > model._n_updates
    assert list_checkpoints(out)[-1].name == "step_000000256.zip"
    obs = FakeDrivingEnv().reset(seed=0)[0]
    exported = load_coach(tmp_path / "coach.zip").predict(obs)[0]
    np.testing.assert_array_equal(exported, resumed.predict(obs, deterministic=True)[0])
    converted = export_checkpoint(str(list_checkpoints(out)[-1]), str(tmp_path / "converted.zip"))
    np.testing.assert_array_equal(load_coach(converted).predict(obs)[0], exported)


def test_train_options_reject_bad_values(tmp_path):
    with pytest.raises(ValueError, match="subproc"):
        tiny_options(tmp_path, vec_env="threads")
    with pytest.raises(ValueError, match="n_steps"):
        tiny_options(tmp_path, n_steps=0)


@pytest.mark.parametrize("vec_env_args", [[], ["--vec-env", "lockstep", "--workers", "1"]], ids=["subproc", "lockstep"])
def test_example_script_killed_mid_run_resumes_from_its_last_checkpoint(tmp_path, capsys, vec_env_args):
    # examples/train_coach.py on 2 envs (2 subprocesses, or 1 lockstep worker holding both), SIGKILLed with its
    # env processes once a checkpoint exists, then resumed in-process on one env.
    out, env_id = tmp_path / "run", f"test_coach_fakeenv:{FAKE_ENV_ID}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), str(REPO)]))
    cmd = [sys.executable, str(REPO / "examples" / "train_coach.py"), "--env-id", env_id, "--n-envs", "2",
           "--n-steps", "32", "--batch-size", "64", "--n-epochs", "1", "--total-steps", "100000",
           "--checkpoint-every", "64", "--out", str(out), "--no-progress", *vec_env_args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not list_checkpoints(out) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the script, its forkserver and env workers
        _, stderr = proc.communicate()
    assert list_checkpoints(out), stderr.decode()[-2000:]
    step = int(list_checkpoints(out)[-1].stem.split("_")[1])
    resumed = train(tiny_options(out, env_id=env_id, total_steps=step + 64, resume=True))
    printed = capsys.readouterr().out
    assert f"resuming from {list_checkpoints(out)[0].parent}" in printed and "env steps/s" in printed
    assert resumed.num_timesteps == step + 64  # counting went on from the checkpoint, one env now
    assert sorted(os.listdir(out / "tensorboard")) == ["ppo_0"]  # the same TensorBoard run continues


def _real_env_or_skip():
    try:
        import carlalite_env  # noqa: F401

        env = gym.make("LeaderboardLite-v0", obs_keys=["bev", "measurements"])
        env.reset(seed=0)
        env.step(env.action_space.sample())
        return env
    except Exception as err:  # the env is being written in parallel
        pytest.skip(f"LeaderboardLite-v0 not available yet: {err!r}")


def test_tiny_ppo_run_on_the_real_env():
    env = _real_env_or_skip()
    model = PPO(CoachPolicy, DummyVecEnv([lambda: env]), n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    obs, _ = env.reset(seed=0)
    action = Coach(policy=model.policy).predict(obs)[0]
    assert env.action_space.contains(action)
