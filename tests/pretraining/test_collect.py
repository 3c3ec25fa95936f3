"""The collector drives train conditions only, and tops a pool up on resume (pretraining/collect.py)."""

from __future__ import annotations

import pytest

from pretraining.collect import collect
from pretraining.pool import ImagePool
from pretraining.splits import TRAIN_WEATHERS, HeldOutConditionError

from pretraining_fakes import ConstantPolicy, FakeLeaderboardEnv


def test_collects_frames_with_labels_from_info(tmp_path, fake_env_factory):
    pool = collect(out=str(tmp_path / "pool"), frames=20, towns=("Town01", "Town06"), weathers=TRAIN_WEATHERS,
                   frame_skip=2, make_env=fake_env_factory, make_policy=ConstantPolicy, progress=False, shard_size=8)
    assert len(pool) == 20 and pool.image(0).shape == (36, 64, 3)
    assert set(pool.column("town")) <= {"Town01", "Town06"} and set(pool.column("weather")) <= set(TRAIN_WEATHERS)
    assert set(pool.column("frame")) <= set(range(0, 12, 2)) and pool.records[0].light_ahead == 1
    assert all(env.closed for env in fake_env_factory.made)
    again = collect(out=str(tmp_path / "pool"), frames=30, make_env=fake_env_factory, make_policy=ConstantPolicy,
                    progress=False)  # resume: tops up, new episode ids
    assert len(again) == 30 and len(set(again.column("episode"))) == len(fake_env_factory.made)


@pytest.mark.parametrize("kw", [dict(towns=("Town01", "Town02")), dict(towns=("Town05",)),
                                dict(weathers=("ClearNoon", "WetSunset")), dict(weathers=("SoftRainSunset",))])
def test_refuses_test_towns_and_weathers_before_driving(tmp_path, fake_env_factory, kw):
    with pytest.raises(HeldOutConditionError):
        collect(out=str(tmp_path / "pool"), frames=5, make_env=fake_env_factory, make_policy=ConstantPolicy,
                progress=False, **kw)
    assert fake_env_factory.made == [] and not (tmp_path / "pool").exists()


def test_env_that_reports_a_test_town_cannot_fill_the_pool(tmp_path):
    """Even if an env lies about where it drives, the pool's own check stops the frame."""

    def sneaky_env(**kw):
        return FakeLeaderboardEnv(town="Town02", weather=kw["weather"])

    with pytest.raises(HeldOutConditionError, match="Town02"):
        collect(out=str(tmp_path / "pool"), frames=5, towns=("Town01",), make_env=sneaky_env,
                make_policy=ConstantPolicy, progress=False)
    assert len(ImagePool(tmp_path / "pool")) == 0


def test_real_env_and_autopilot_fill_a_pool(tmp_path):
    import gymnasium as gym

    try:
        import carlalite_env  # noqa: F401

        env = gym.make("LeaderboardLite-v0", split="train", town="Town01", weather="ClearNoon", traffic="empty",
                       obs_keys=["camera", "speed", "command"])
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()
    except Exception as e:  # the env is being written in parallel: skip until it steps
        pytest.skip(f"LeaderboardLite-v0 not usable yet: {type(e).__name__}: {e}")
    pool = collect(out=str(tmp_path / "pool"), frames=6, towns=("Town01",), weathers=("ClearNoon",), traffic="empty",
                   frame_skip=2, progress=False)
    assert len(pool) == 6 and pool.image(0).shape == (144, 256, 3)
    assert set(pool.column("town")) == {"Town01"} and pool.records[0].route


def test_downsizes_frames_to_image_size(tmp_path, fake_env_factory):
    pool = collect(out=str(tmp_path / "pool"), frames=4, towns=("Town01",), image_size=(18, 32), frame_skip=5,
                   make_env=fake_env_factory, make_policy=ConstantPolicy, progress=False)
    assert pool.image_shape == (18, 32, 3) and pool.image(3).shape == (18, 32, 3)
    assert set(pool.column("frame")) <= {0, 5, 10}


def test_cli_takes_an_image_size():
    from carlalite_env.cli import parse_config
    from pretraining.collect import CollectConfig

    assert parse_config(CollectConfig, prog="x", description="d", argv=["--image-size", "72", "128"]).image_size == (72, 128)
    assert parse_config(CollectConfig, prog="x", description="d", argv=[]).image_size is None
