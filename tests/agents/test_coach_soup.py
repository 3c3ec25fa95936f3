"""Tests of agents.coach.soup: averaging coach files of one architecture."""
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from agents.coach import Coach, CoachPolicy, load_coach
from agents.coach.soup import average_coach_files, main
from test_coach_fakeenv import FakeDrivingEnv

ACTION_SPACE = spaces.Box(-1.0, 1.0, (2,), np.float32)


def coach_file(tmp_path, name, seed, **kwargs):
    th.manual_seed(seed)
    policy = CoachPolicy(FakeDrivingEnv().observation_space, ACTION_SPACE, lambda _: 1e-4, **kwargs)
    return Coach(policy=policy).save(tmp_path / name)


def test_the_soup_holds_the_mean_of_every_weight_and_acts(tmp_path, capsys):
    paths = [coach_file(tmp_path, f"c{i}.zip", seed=i) for i in range(3)]
    states = [load_coach(p).policy.state_dict() for p in paths]
    main(["--out", str(tmp_path / "soup.zip"), *map(str, paths)])
    assert "mean of 3" in capsys.readouterr().out
    soup = load_coach(tmp_path / "soup.zip")
    for key, value in soup.policy.state_dict().items():
        expected = (states[0][key] + states[1][key] + states[2][key]) / 3
        th.testing.assert_close(value, expected)
        assert not th.equal(value, states[0][key]) or th.equal(states[0][key], states[1][key])
    obs = FakeDrivingEnv().observation_space.sample()
    action, _ = soup.predict(obs, deterministic=True)
    assert ACTION_SPACE.contains(action.astype(np.float32))


def test_the_soup_refuses_one_file_and_mixed_architectures(tmp_path):
    a = coach_file(tmp_path, "a.zip", seed=0)
    with pytest.raises(ValueError, match="at least 2"):
        average_coach_files([a])
    gaussian = coach_file(tmp_path, "g.zip", seed=1, dist_type="gaussian")
    with pytest.raises(ValueError, match="another architecture"):
        average_coach_files([a, gaussian])
    with pytest.raises(FileNotFoundError):
        average_coach_files([a, tmp_path / "absent.zip"])
