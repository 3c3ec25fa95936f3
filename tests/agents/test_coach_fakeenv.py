"""A tiny stand-in for LeaderboardLite-v0 with the same Dict space, for the coach's tests.

Importable as a gymnasium module id: ``gym.make("test_coach_fakeenv:CoachFake-v0")`` (with this folder on
PYTHONPATH) registers it, so subprocess envs and ``examples/train_coach.py`` can use it too.
"""
import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

FAKE_ENV_ID = "CoachFake-v0"


class FakeDrivingEnv(gym.Env):
    """Random BEV; reward for acc near 0.5 and steer near 0. Records the kwargs it was made with."""

    metadata = {"render_modes": []}

    def __init__(self, *, episode_steps: int = 40, obs_keys=None, **make_kwargs):
        full = dict(
            bev=spaces.Box(0, 255, (15, 96, 96), np.uint8),
            measurements=spaces.Box(-np.inf, np.inf, (8,), np.float32),
            speed=spaces.Box(0, np.inf, (1,), np.float32),
            command=spaces.Discrete(6),
            camera=spaces.Box(0, 255, (144, 256, 3), np.uint8),
        )
        keys = obs_keys if obs_keys is not None else ["bev", "measurements", "speed", "command"]
        self.observation_space = spaces.Dict({k: full[k] for k in keys})
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.make_kwargs = dict(make_kwargs, obs_keys=obs_keys)
        self.episode_steps = episode_steps
        self.t = 0

    def _obs(self):
        obs = {}
        for key, space in self.observation_space.spaces.items():
            if key == "command":
                obs[key] = int(self.np_random.integers(6))
            elif space.dtype == np.uint8:
                obs[key] = self.np_random.integers(0, 256, space.shape, dtype=np.uint8)
            else:
                obs[key] = self.np_random.normal(size=space.shape).astype(np.float32)
        if "speed" in obs:
            obs["speed"] = np.abs(obs["speed"])
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        acc, steer = np.asarray(action, dtype=np.float64)
        terms = {"speed": -abs(acc - 0.5), "steer": -abs(steer)}
        return self._obs(), float(sum(terms.values())), False, self.t >= self.episode_steps, {"reward_terms": terms}


if FAKE_ENV_ID not in gym.registry:
    gym.register(FAKE_ENV_ID, entry_point=FakeDrivingEnv)


def test_fake_env_passes_the_gymnasium_checker():
    check_env(FakeDrivingEnv(obs_keys=["bev", "measurements", "speed", "command", "camera"]), skip_render_check=True)
