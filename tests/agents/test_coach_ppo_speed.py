"""The coach's PPO throughput levers: the lockstep VecEnv (SB3's contract, the transitions of envs stepped alone),
run-time precision and layout, the speed options, and SB3's own PPO.load of a checkpoint. Resuming after a kill,
on lockstep workers too: test_coach.py test_example_script_killed_mid_run_resumes_from_its_last_checkpoint."""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from agents.coach.policy import BevMeasurementsExtractor, CoachPolicy
from agents.coach.precision import set_compute
from agents.coach.train import CoachTrainOptions, PhaseTimes, list_checkpoints, make_env_fn, train
from agents.coach.vec_env import LockstepVecEnv
from agents.hardware import bf16_units, resolve_precision
from test_coach_fakeenv import FAKE_ENV_ID, FakeDrivingEnv

EPISODE = 5  # fake-env steps per episode: a 12-step test crosses two auto-resets


def fake_fns(n, episode_steps=EPISODE):
    return [lambda: Monitor(FakeDrivingEnv(episode_steps=episode_steps)) for _ in range(n)]


def tiny_options(out, **kwargs):
    base = dict(out=str(out), env_id=FAKE_ENV_ID, vec_env="lockstep", n_envs=2, n_steps=32, batch_size=64,
                n_epochs=2, checkpoint_every=64, keep_checkpoints=2, progress=False)
    return CoachTrainOptions(**dict(base, **kwargs))


def alone(env_fn, seed, actions):
    """One env stepped by itself, reset as a VecEnv does: the reference transitions."""
    env = env_fn()
    obs, _ = env.reset(seed=seed)
    steps = [(obs, None, None, None)]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        terminal = obs if done else None
        if done:
            obs, _ = env.reset()
        steps.append((obs, reward, done, terminal))
    env.close()
    return steps


def assert_obs_equal(a, b):
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def check_against_alone(venv, env_fns, seed, n_steps, rng):
    actions = rng.uniform(-1, 1, (n_steps, venv.num_envs, 2)).astype(np.float32)
    refs = [alone(fn, seed + i, actions[:, i]) for i, fn in enumerate(env_fns)]
    assert venv.seed(seed) == [seed + i for i in range(venv.num_envs)]
    obs = venv.reset()
    for i, ref in enumerate(refs):
        assert_obs_equal({k: v[i] for k, v in obs.items()}, ref[0][0])
    for t in range(n_steps):
        venv.step_async(actions[t])
        obs, rewards, dones, infos = venv.step_wait()
        assert rewards.shape == dones.shape == (venv.num_envs,) and len(infos) == venv.num_envs
        for i, ref in enumerate(refs):
            ref_obs, ref_reward, ref_done, ref_terminal = ref[t + 1]
            assert_obs_equal({k: v[i] for k, v in obs.items()}, ref_obs)
            assert rewards[i] == pytest.approx(ref_reward) and dones[i] == ref_done
            if ref_done:
                assert_obs_equal(infos[i]["terminal_observation"], ref_terminal)
            else:
                assert "terminal_observation" not in infos[i]


# --- the lockstep VecEnv ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("workers", [0, 2])
def test_lockstep_follows_the_vec_env_contract(workers, rng):
    venv = LockstepVecEnv(fake_fns(3), workers=workers)
    try:
        assert venv.num_envs == 3 and venv.observation_space == FakeDrivingEnv().observation_space
        obs = venv.reset()
        assert {k: v.shape for k, v in obs.items()} == {"bev": (3, 15, 96, 96), "measurements": (3, 8),
                                                        "speed": (3, 1), "command": (3,)}
        for t in range(EPISODE):
            obs, rewards, dones, infos = venv.step(rng.uniform(-1, 1, (3, 2)).astype(np.float32))
        assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)  # the fake env truncates at EPISODE
        assert all(set(i["terminal_observation"]) == set(obs) for i in infos)
        assert all("episode" in i for i in infos)  # Monitor's episode record travels with the info
        held = obs["bev"].copy()
        venv.step(np.zeros((3, 2), np.float32))
        np.testing.assert_array_equal(obs["bev"], held)  # returned observations are copies, not the buffers
        assert venv.env_method("get_wrapper_attr", "episode_steps") == [EPISODE] * 3
        venv.set_attr("tag", "all")
        venv.set_attr("tag", "last", indices=[2])
        assert venv.get_attr("tag", indices=[2, 0]) == ["last", "all"]  # in the order asked
        assert venv.env_is_wrapped(Monitor) == [True] * 3
        assert venv.render_mode is None
        with pytest.warns(UserWarning, match="rgb_array"):
            assert venv.get_images() == [None] * 3
        with pytest.raises(IndexError, match="out of range"):
            venv.get_attr("tag", indices=[3])
    finally:
        venv.close()
    venv.close()  # closing twice is harmless


@pytest.mark.parametrize("workers", [0, 2])
def test_lockstep_gives_the_transitions_of_each_env_stepped_alone(workers, rng):
    fns = fake_fns(3)
    venv = LockstepVecEnv(fns, workers=workers)
    try:
        check_against_alone(venv, fns, seed=7, n_steps=2 * EPISODE + 2, rng=rng)
    finally:
        venv.close()
    dummy = DummyVecEnv(fns)  # SB3's own in-process VecEnv agrees with the same reference
    check_against_alone(dummy, fns, seed=7, n_steps=2 * EPISODE + 2, rng=np.random.default_rng(0))


def test_lockstep_on_the_real_env_gives_the_transitions_of_each_env_stepped_alone(rng):
    # Envs sharing a process must not share state (caches, RNGs): each must drive as if it were alone.
    pytest.importorskip("carlalite_env")
    from agents.coach.train import TRAIN_ENV_KWARGS

    fns = [make_env_fn("LeaderboardLite-v0", seed=i, env_kwargs=TRAIN_ENV_KWARGS) for i in range(2)]
    for workers in (0, 1):
        venv = LockstepVecEnv(fns, workers=workers)
        try:
            check_against_alone(venv, fns, seed=11, n_steps=30, rng=np.random.default_rng(workers))
        finally:
            venv.close()


def test_lockstep_rejects_bad_worker_counts_and_reports_a_failing_worker():
    with pytest.raises(ValueError, match=r"workers must be in 0\.\.2"):
        LockstepVecEnv(fake_fns(2), workers=3)
    venv = LockstepVecEnv(fake_fns(2), workers=1)
    try:
        with pytest.raises(RuntimeError, match="worker failed"):
            venv.env_method("no_such_method")
        assert venv.env_method("get_wrapper_attr", "episode_steps") == [EPISODE] * 2  # the worker keeps serving
    finally:
        venv.close()


# --- precision and layout ---------------------------------------------------------------------------------------

def test_auto_precision_follows_the_cpus_bf16_units():
    # agents.hardware resolves "auto" from the CPU's flags (tests/agents/test_hardware.py); the policy follows it.
    policy = CoachPolicy(FakeDrivingEnv().observation_space, FakeDrivingEnv().action_space, lambda _: 1e-4)
    resolved = set_compute(policy, precision="auto")
    assert resolved == resolve_precision("auto") == ("bf16" if bf16_units() else "fp32")
    expected = th.bfloat16 if resolved == "bf16" else None
    assert policy.features_extractor.autocast_dtype is expected
    with pytest.raises(ValueError, match="'auto', 'fp32', 'bf16'"):
        set_compute(policy, precision="fp16")


def test_channels_last_keeps_the_features_and_bf16_stays_close_to_them(rng):
    space = FakeDrivingEnv().observation_space
    th.manual_seed(0)
    extractor = BevMeasurementsExtractor(space)
    obs = {"bev": th.as_tensor(rng.integers(0, 256, (4, 15, 96, 96)), dtype=th.float32) / 255,
           "measurements": th.as_tensor(rng.normal(size=(4, 8)), dtype=th.float32)}
    with th.no_grad():
        reference = extractor(obs)
        extractor.set_compute(channels_last=True)
        assert extractor.cnn[0].weight.is_contiguous(memory_format=th.channels_last)
        th.testing.assert_close(extractor(obs), reference, rtol=1e-4, atol=1e-5)
        extractor.set_compute(autocast_dtype=th.bfloat16, channels_last=True)
        half = extractor(obs)
    assert half.dtype == th.float32  # the heads and the Beta distribution get float32
    assert (half - reference).norm() < 0.05 * reference.norm()  # bf16 keeps ~3 significant digits a layer


# --- the options and the trainer --------------------------------------------------------------------------------

def test_speed_options_reject_bad_values_naming_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="'subproc', 'dummy', 'lockstep'"):
        tiny_options(tmp_path, vec_env="threads")
    with pytest.raises(ValueError, match="'auto', 'fp32', 'bf16'"):
        tiny_options(tmp_path, precision="half")
    with pytest.raises(ValueError, match=r"workers must be in 0\.\.n_envs=2"):
        tiny_options(tmp_path, workers=3)
    with pytest.raises(ValueError, match="lockstep"):
        tiny_options(tmp_path, vec_env="dummy", workers=1)
    with pytest.raises(ValueError, match="0 to turn it off"):
        tiny_options(tmp_path, target_kl=-1.0)


def test_lockstep_bf16_run_times_its_phases_and_loads_with_sb3_ppo_load(tmp_path):
    out = tmp_path / "run"
    phases = PhaseTimes()
    model = train(tiny_options(out, total_steps=192, precision="auto", channels_last=True, target_kl=0.0),
                  callbacks=[phases])
    assert model.num_timesteps == 192 and len(phases.rows) == 3
    assert all(r["epochs"] == 2 and r["collect_s"] > 0 and r["update_s"] > 0 for r in phases.rows)  # target_kl off
    rates = phases.rates(skip=1)
    assert rates["env_steps"] == 128 and 0 < rates["overall_steps_per_s"] < rates["collect_steps_per_s"]
    # SB3's own PPO (not the trainer's subclass) loads the checkpoint; both compute in fp32, contiguous.
    loaded = PPO.load(list_checkpoints(out)[-1], device="cpu")
    assert type(loaded) is PPO
    for extractor in (loaded.policy.features_extractor, model.policy.features_extractor):
        assert extractor.autocast_dtype is None and not extractor.channels_last
    for key, value in model.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[key], value, rtol=0, atol=0, msg=key)
    obs = FakeDrivingEnv().reset(seed=3)[0]
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0],
                               rtol=1e-5, atol=1e-6)
