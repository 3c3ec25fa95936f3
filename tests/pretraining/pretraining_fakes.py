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


def make_place_pool(root, *, n_places: int = 16, n_drives: int = 8, size: int = 32, pixel_noise: float = 70.0,
                    rng: np.random.Generator):
    """A toy pool where places are learnable but random features are poor: place p, 10 m apart on a line,
    always shows the same coarse 2x4-block pattern (amplitude 40); each frame adds heavy per-pixel noise
    (std ``pixel_noise``), which a random CNN's descriptor follows and a trained one learns to ignore."""
    import cv2

    from pretraining.pool import ImagePool, PoolRecord

    def blocks():
        return cv2.resize(rng.uniform(-1, 1, (2, 4, 3)).astype(np.float32), (size, size // 2),
                          interpolation=cv2.INTER_NEAREST)

    patterns = [blocks() for _ in range(n_places)]
    pool = ImagePool(root, image_shape=(size, size, 3), shard_size=64)
    for ep in range(n_drives):
        for p in range(n_places):
            img = 128 + 40 * np.concatenate([patterns[p], patterns[(7 * p + 3) % n_places]], axis=0)
            img = img + rng.normal(0, pixel_noise, img.shape)
            pool.append(img.clip(0, 255).astype(np.uint8),
                        PoolRecord(episode=ep, frame=p, town="Town01", route="toy", weather="ClearNoon",
                                    pose=(10.0 * p + float(rng.uniform(-0.5, 0.5)), 0.0, 0.0)))
    pool.flush()
    return pool
