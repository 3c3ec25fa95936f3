"""Every obs_keys choice gives observations that conform to the observation space."""
import itertools

import gymnasium as gym
import numpy as np
import pytest

import carlalite_env

SUBSETS = [list(c) for n in (1, 2, 5) for c in itertools.combinations(carlalite_env.OBS_KEYS, n)]


@pytest.mark.parametrize("keys", SUBSETS, ids=lambda k: "+".join(k))
def test_observations_conform_to_the_space(keys):
    env = gym.make("LeaderboardLite-v0", obs_keys=keys, traffic="regular")
    obs, _ = env.reset(seed=0)
    assert set(obs) == set(keys) == set(env.observation_space.spaces)
    assert env.observation_space.contains(obs)
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)


def test_vector_envs_accept_the_dict_observation():
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    def make(seed):
        # "module:id" makes a spawned worker import the package that registers the id
        return lambda: gym.make("carlalite_env:LeaderboardLite-v0", obs_keys=["bev", "measurements", "speed", "command"],
                                traffic="regular")

    for cls in (DummyVecEnv, SubprocVecEnv):
        venv = cls([make(0), make(1)])
        obs = venv.reset()
        assert obs["bev"].shape == (2, 15, 96, 96)
        obs, r, d, info = venv.step(np.zeros((2, 2), np.float32))
        assert obs["measurements"].shape == (2, len(carlalite_env.MEASUREMENT_FIELDS))
        venv.close()


def test_rgb_array_render_and_record_video(tmp_path):
    from gymnasium.wrappers import RecordVideo

    env = gym.make("LeaderboardLite-v0", obs_keys=["speed"], render_mode="rgb_array", traffic="regular")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    env = RecordVideo(env, str(tmp_path), episode_trigger=lambda e: True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def test_human_render_opens_a_pygame_window():
    env = gym.make("LeaderboardLite-v0", obs_keys=["speed"], render_mode="human", traffic="regular")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert env.unwrapped._viewer is not None
    env.close()


def test_the_env_shows_its_sensors_read_only():
    from carlalite_env.env import LeaderboardLiteEnv

    env = LeaderboardLiteEnv(split="train", route="Town01-train-00", obs_keys=["bev", "speed"])
    obs, _ = env.reset(seed=0)
    assert set(env.sensors) == {"bev"}
    assert np.array_equal(env.sensors["bev"].observe(env.world), obs["bev"])
    with pytest.raises(TypeError):
        env.sensors["camera"] = object()
