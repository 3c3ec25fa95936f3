"""Fixtures for the pre-training tests: a seeded rng, a tiny synthetic pool, a fake LeaderboardLite env."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pretraining.synthetic import make_synthetic_pool
from pretraining_fakes import FakeLeaderboardEnv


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


@pytest.fixture
def fake_env_factory():
    made = []

    def make_env(**kw):
        env = FakeLeaderboardEnv(**kw)
        made.append(env)
        return env

    make_env.made = made
    return make_env
