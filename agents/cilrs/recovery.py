"""Recovery data for the demonstrations, as CIL/CILRS (Codevilla et al. 2018, 2019) and Roach's IL data do:
noise is injected into the EXECUTED action for short bursts, while the recorded label stays the expert's clean
action, so the data holds states off the expert's path together with the action that steers back.

``RecoveryNoiseWrapper`` perturbs what reaches the env: a burst starts at a step with probability
``start_prob`` (when none runs) and lasts ``burst_steps``; its offset is a triangular impulse (CIL's shape) on
steer (and, optionally, acc) with a peak drawn uniformly in ``steer_peak`` and a random sign. The
DAgger trainer labels the observation BEFORE calling ``step``, so the label is the expert's clean action
(agents/cilrs/dagger.py, ``_episode``). Its random numbers are drawn from ``default_rng([seed, reset seed])``,
so an episode's noise is a pure function of its reset seed (a resumed collection redrives it identically).
``info["recovery_noise"]`` says whether the step just driven was perturbed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class RecoveryNoise:
    """Burst noise on the executed action (module docstring). Expected share of perturbed steps:
    start_prob * burst_steps / (1 + start_prob * burst_steps) (0.02 x 10: 17 %)."""

    start_prob: float = 0.02  # per step, P(a burst starts) while none runs
    burst_steps: int = 10  # [steps at 10 Hz] length of a burst (1 s)
    steer_peak: Tuple[float, float] = (0.1, 0.3)  # peak |steer offset| of a burst, drawn uniformly in this range
    acc_peak: float = 0.0  # peak |acc offset| (0: steering only, as CIL's triangular steering impulses)
    seed: int = 0

    def __post_init__(self):
        lo, hi = (float(v) for v in self.steer_peak)
        object.__setattr__(self, "steer_peak", (lo, hi))
        if not (0.0 <= self.start_prob <= 1.0) or self.burst_steps < 1 or not (0.0 <= lo <= hi <= 2.0) \
                or not (0.0 <= self.acc_peak <= 2.0):
            raise ValueError(f"RecoveryNoise needs 0 <= start_prob <= 1, burst_steps >= 1, 0 <= steer_peak[0] <= "
                             f"steer_peak[1] <= 2, 0 <= acc_peak <= 2; got {self}")

    @property
    def expected_share(self) -> float:
        x = self.start_prob * self.burst_steps
        return x / (1.0 + x)


class RecoveryNoiseWrapper(gym.Wrapper):
    def __init__(self, env: gym.Env, *, noise: RecoveryNoise):
        super().__init__(env)
        self.noise = noise
        self._rng = np.random.default_rng([noise.seed, 0])
        self._k = -1  # step index inside the running burst (-1: none)
        self._peak = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        self._rng = np.random.default_rng([self.noise.seed, 0 if seed is None else int(seed)])
        self._k = -1
        return self.env.reset(seed=seed, options=options)

    def offset(self) -> np.ndarray:
        """This step's offset (acc, steer); advances the burst state."""
        n = self.noise
        if self._k < 0 and self._rng.random() < n.start_prob:
            sign = self._rng.choice([-1.0, 1.0], size=2)
            self._peak = sign * np.array([n.acc_peak, self._rng.uniform(*n.steer_peak)])
            self._k = 0
        if self._k < 0:
            return np.zeros(2)
        half = (n.burst_steps - 1) / 2.0
        shape = 1.0 - abs(self._k - half) / (half + 1.0)  # triangular: rises to 1 at the burst's middle
        out = self._peak * shape
        self._k = self._k + 1 if self._k + 1 < n.burst_steps else -1
        return out

    def step(self, action):
        off = self.offset()
        noisy = np.clip(np.asarray(action, np.float32) + off.astype(np.float32), -1.0, 1.0)
        obs, reward, term, trunc, info = self.env.step(noisy)
        info = dict(info)
        info["recovery_noise"] = bool(np.any(off != 0.0))
        return obs, reward, term, trunc, info
