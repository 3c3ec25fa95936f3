"""ImagePool: append/read, crash safety, memory-mapped reads, the train-condition guard (pretraining/pool.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pretraining.pool import ImagePool, PoolDataset, PoolRecord, split_by_episode
from pretraining.splits import HeldOutConditionError


def _rec(i: int, **kw) -> PoolRecord:
    base = dict(episode=i // 10, frame=i % 10, town="Town01", route="r", weather="ClearNoon", pose=(float(i), 0.0, 0.1))
    return PoolRecord(**{**base, **kw})


def _img(rng, shape=(8, 12, 3)):
    return rng.integers(0, 256, shape, dtype=np.uint8)


def test_append_then_read_back_across_shards_and_reopen(tmp_path, rng):
    imgs = [_img(rng) for _ in range(25)]
    with ImagePool(tmp_path / "p", image_shape=(8, 12, 3), shard_size=10) as pool:
        for i, im in enumerate(imgs):
            pool.append(im, _rec(i))
    reopened = ImagePool(tmp_path / "p")
    assert len(reopened) == 25 and len(list((tmp_path / "p").glob("shard_*.npy"))) == 3
    for i in (0, 9, 10, 24):
        np.testing.assert_array_equal(reopened.image(i), imgs[i])
        assert reopened.records[i] == _rec(i)
    assert isinstance(reopened.image(3).base, np.memmap) or isinstance(reopened._shard(0), np.memmap)
    np.testing.assert_array_equal(reopened.poses()[:, 0], np.arange(25))
    with ImagePool(tmp_path / "p", shard_size=10) as more:  # appendable
        more.append(imgs[0], _rec(25))
    assert len(ImagePool(tmp_path / "p")) == 26


def test_half_written_shard_is_ignored_then_cleaned(tmp_path, rng):
    pool = ImagePool(tmp_path / "p", image_shape=(8, 12, 3), shard_size=4)
    for i in range(4):
        pool.append(_img(rng), _rec(i))
    # a writer killed after its images landed but before its index: shard_000001.npy without .json,
    # and one killed mid-write: a truncated temp file
    np.save(tmp_path / "p" / "shard_000001.npy", np.zeros((4, 8, 12, 3), np.uint8))
    (tmp_path / "p" / "shard_000002.npy.tmp999").write_bytes(b"\x93NUMPY half")
    reader = ImagePool(tmp_path / "p")
    assert len(reader) == 4  # only committed shards count
    writer = ImagePool(tmp_path / "p", shard_size=2)
    writer.append(_img(rng), _rec(4))
    writer.append(_img(rng), _rec(5))
    names = sorted(p.name for p in (tmp_path / "p").iterdir())
    assert names == ["pool.json", "shard_000000.json", "shard_000000.npy", "shard_000001.json", "shard_000001.npy"]
    assert len(ImagePool(tmp_path / "p")) == 6 and ImagePool(tmp_path / "p").records[5] == _rec(5)


def test_unflushed_frames_are_not_visible(tmp_path, rng):
    pool = ImagePool(tmp_path / "p", image_shape=(8, 12, 3), shard_size=100)
    pool.append(_img(rng), _rec(0))
    assert len(ImagePool(tmp_path / "p")) == 0


@pytest.mark.parametrize("kw", [dict(town="Town02"), dict(town="Town05"), dict(weather="WetSunset"),
                                dict(weather="SoftRainSunset"), dict(town="Town04", split="test")])
def test_pool_refuses_any_test_condition(tmp_path, rng, kw):
    pool = ImagePool(tmp_path / "p", image_shape=(8, 12, 3), shard_size=1)
    with pytest.raises(HeldOutConditionError):
        pool.append(_img(rng), _rec(0, **kw))
    assert len(ImagePool(tmp_path / "p")) == 0 and not list((tmp_path / "p").glob("shard_*"))


def test_append_checks_image_shape_and_record(tmp_path, rng):
    pool = ImagePool(tmp_path / "p", image_shape=(8, 12, 3))
    with pytest.raises(ValueError, match="uint8 of shape"):
        pool.append(_img(rng, (8, 13, 3)), _rec(0))
    with pytest.raises(ValueError, match="light_ahead"):
        _rec(0, light_ahead=7)
    with pytest.raises(ValueError, match="holds images of shape"):
        ImagePool(tmp_path / "p", image_shape=(4, 4, 3))


def test_dataset_and_episode_split(tiny_pool, rng):
    tr, ho = split_by_episode(tiny_pool, held_out_fraction=0.34, rng=rng)
    eps = tiny_pool.column("episode")
    assert set(eps[tr]).isdisjoint(eps[ho]) and len(tr) + len(ho) == len(tiny_pool) and len(set(eps[ho])) == 2
    ds = PoolDataset(tiny_pool, indices=ho, target=lambda r: r.episode)
    x, y = ds[0]
    assert x.shape == (3, 32, 32) and x.dtype.is_floating_point is False and y == eps[ho[0]]
