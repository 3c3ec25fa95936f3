"""Collect camera frames for pre-training: the autopilot drives TRAIN towns under TRAIN weathers only.

Test towns/weathers are refused before anything drives, and every frame is checked again when the pool
appends it (pretraining/pool.py), using the town and weather the env itself reports in ``info``.
Re-running the same command resumes: the pool is append-only and the collector tops it up to ``frames``.

CLI: python -m pretraining.collect --out POOL --frames N
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any, Callable, Sequence

import numpy as np
from tqdm import tqdm

from carlalite_env.cli import option
from carlalite_env.config import DEFAULT_CONFIG, TRAFFIC
from pretraining.pool import ImagePool, PoolRecord
from pretraining.splits import TRAIN_TOWNS, TRAIN_WEATHERS, check_train_condition

OBS_KEYS = ("camera", "speed", "command")


def default_make_env(*, town: str, weather: str, traffic: str, route: str | None = None) -> Any:
    """LeaderboardLite-v0 on the train split (train routes) with the camera observation."""
    import gymnasium as gym

    import carlalite_env  # noqa: F401  (registers LeaderboardLite-v0)

    kw: dict[str, Any] = dict(split="train", town=town, weather=weather, traffic=traffic, obs_keys=list(OBS_KEYS))
    if route is not None:
        kw["route"] = route
    return gym.make("LeaderboardLite-v0", **kw)


def default_make_policy(env: Any) -> Any:
    from agents.autopilot import Autopilot

    return Autopilot(env)


def collect(
    *,
    out: str,
    frames: int,
    towns: Sequence[str] = TRAIN_TOWNS,
    weathers: Sequence[str] = TRAIN_WEATHERS,
    traffic: str = DEFAULT_CONFIG["traffic"],
    frame_skip: int = 2,
    max_episode_steps: int = 1000,
    shard_size: int = 256,
    seed: int = 0,
    image_size: tuple[int, int] | None = None,
    make_env: Callable[..., Any] = default_make_env,
    make_policy: Callable[[Any], Any] = default_make_policy,
    progress: bool = True,
) -> ImagePool:
    """Top the pool at ``out`` up to ``frames`` frames; return it.

    Each drive picks a (town, weather) at random from the given train conditions, so routes are revisited
    under other weathers (VPR needs revisits). Every ``frame_skip``-th step is kept (10 Hz frames are near
    duplicates). ``image_size`` (H, W) downsizes each frame (cv2 INTER_AREA) before it is pooled; None keeps
    the camera's resolution.
    """
    for town in towns:
        for weather in weathers:
            check_train_condition(town=town, weather=weather, split="train")
    if frames < 1 or frame_skip < 1:
        raise ValueError(f"frames and frame_skip must be >= 1, got {frames}, {frame_skip}")
    rng = np.random.default_rng(seed)
    pool: ImagePool | None = None
    try:
        pool = ImagePool(out, shard_size=shard_size)
    except FileNotFoundError:
        pass  # created below once the env tells the camera shape
    have = len(pool) if pool is not None else 0
    bar = tqdm(total=frames, initial=min(have, frames), desc="collect", disable=not progress, dynamic_ncols=True)
    while have < frames:
        episode = pool.next_episode_id() if pool is not None else 0
        ep_rng = np.random.default_rng([seed, episode])  # a resumed run drives new episodes, not the same ones
        town, weather = towns[int(ep_rng.integers(len(towns)))], weathers[int(ep_rng.integers(len(weathers)))]
        env = make_env(town=town, weather=weather, traffic=traffic)
        try:
            if pool is None:
                shape = env.observation_space["camera"].shape if image_size is None else (*image_size, 3)
                pool = ImagePool(out, image_shape=shape, shard_size=shard_size)
            policy = make_policy(env)
            obs, info = env.reset(seed=int(ep_rng.integers(2**31)))
            for t in range(max_episode_steps):
                if t % frame_skip == 0:
                    rec = PoolRecord.from_info(info, episode=episode, frame=t, split="train",
                                                speed=float(np.asarray(obs["speed"]).reshape(-1)[0]))
                    pool.append(_resize(np.asarray(obs["camera"]), image_size), rec)
                    have += 1
                    bar.update(1)
                    if have >= frames:
                        break
                obs, _, terminated, truncated, info = env.step(policy.act(obs))
                if terminated or truncated:
                    break
        finally:
            env.close()
        if pool is not None:
            pool.flush()  # a drive's frames land together: a kill loses at most the current drive
    bar.close()
    del rng
    assert pool is not None
    return pool


def _resize(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or tuple(image.shape[:2]) == tuple(size):
        return image
    import cv2

    return cv2.resize(image, (int(size[1]), int(size[0])), interpolation=cv2.INTER_AREA)  # area: no aliasing


@dataclasses.dataclass
class CollectConfig:
    """Options of a collection run."""

    out: str = option("runs/pool", "pool folder (created or topped up)")
    frames: int = option(10000, "frames the pool should hold at the end")
    towns: str = option(",".join(TRAIN_TOWNS), "comma-separated train towns; test towns are refused")
    weathers: str = option(",".join(TRAIN_WEATHERS), "comma-separated train weathers; test weathers are refused")
    traffic: str = option(DEFAULT_CONFIG["traffic"], "traffic density (the default is the benchmark's)", choices=tuple(TRAFFIC))
    frame_skip: int = option(2, "keep every k-th 10 Hz frame; higher = more diverse pool")
    max_episode_steps: int = option(1000, "steps per drive at most")
    shard_size: int = option(256, "frames per shard file")
    seed: int = option(0, "seed of town/weather choice and env resets")
    image_size: tuple[int, int] | None = option(None, "H W to downsize frames to before pooling (e.g. 72 128, half the "
                                                      "144x256 camera: 4x less disk, faster training); default: camera "
                                                      "resolution")


def main(argv: list[str] | None = None) -> ImagePool:
    from carlalite_env.cli import parse_config

    cfg = parse_config(CollectConfig, prog="python -m pretraining.collect", argv=argv,
                       description="Drive the autopilot in train towns/weathers and append camera frames to a pool.")
    pool = collect(out=cfg.out, frames=cfg.frames, towns=cfg.towns.split(","), weathers=cfg.weathers.split(","),
                   traffic=cfg.traffic, frame_skip=cfg.frame_skip, max_episode_steps=cfg.max_episode_steps,
                   shard_size=cfg.shard_size, seed=cfg.seed, image_size=cfg.image_size)
    print(f"{pool.root}: {len(pool)} frames, {len(set(pool.column('episode')))} drives")
    return pool


if __name__ == "__main__":
    main(sys.argv[1:])
