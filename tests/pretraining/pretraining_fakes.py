"""A fake LeaderboardLite env and policy for the collector tests (the env contract's spaces and info keys)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces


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
