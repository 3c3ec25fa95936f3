"""Fixtures for the pre-training tests: a seeded rng, a tiny synthetic pool, a fake LeaderboardLite env."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from pretraining.synthetic import make_synthetic_pool


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)  # two tests' worth of work on a 2-core machine stays predictable
    torch.manual_seed(0)


@pytest.fixture
def tiny_pool(tmp_path):
    """6 drives x 24 frames of 32x32 round a loop (revisits across drives), 4 train weathers."""
    return make_synthetic_pool(tmp_path / "pool", n_episodes=6, frames_per_episode=24, image_size=(32, 32),
                               radius_m=12.0, step_m=1.0, shard_size=32, rng=np.random.default_rng(0))


class FakeLeaderboardEnv(gym.Env):
    """The env contract's spaces and info keys; ``town``/``weather`` echo what it was made with."""

    def __init__(self, *, town: str, weather: str, traffic: str = "busy", episode_len: int = 12, image_hw=(36, 64)):
        self.town, self.weather = town, weather
        h, w = image_hw
        self.observation_space = spaces.Dict({
            "camera": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "speed": spaces.Box(0, np.inf, (1,), np.float32),
            "command": spaces.Discrete(6),
        })
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.episode_len = episode_len
        self.closed = False

    def _out(self):
        obs = {"camera": self.np_random.integers(0, 256, self.observation_space["camera"].shape, dtype=np.uint8),
               "speed": np.array([2.0], np.float32), "command": 3}
        info = {"town": self.town, "route": "r0", "weather": self.weather, "command": 3,
                "pose": np.array([float(self.t), 0.0, 0.0]),
                "scene": {"in_junction": False, "light_ahead": 1, "vehicle_ahead_m": math.inf, "walker_near": False}}
        return obs, info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._out()

    def step(self, action):
        self.t += 1
        obs, info = self._out()
        return obs, 0.0, False, self.t >= self.episode_len, info

    def close(self):
        self.closed = True


class ConstantPolicy:
    def __init__(self, env):
        self.env = env

    def act(self, obs):
        return np.array([0.5, 0.0], np.float32)


@pytest.fixture
def fake_env_factory():
    made = []

    def make_env(**kw):
        env = FakeLeaderboardEnv(**kw)
        made.append(env)
        return env

    make_env.made = made
    return make_env
