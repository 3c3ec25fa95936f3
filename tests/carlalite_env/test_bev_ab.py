"""BEV A/B: the BEV of fixed episodes, and every town's static layers, are as they were when the fixture was
written, on any CPU. The shipped coach reads these pixels, so they must not change.

The fixture (tests/carlalite_env/data/bev_frames.json) keeps every frame whole (zlib-packed: the BEV is masks,
about 100 bytes a frame) and the town layers as block means; both are compared with the tolerance of
tests/carlalite_env/frame_digest.py (an edge may move by one pixel, as float rounding on another CPU can move it;
a shifted ego or a missing layer fails). Written by:

    python -m tests.carlalite_env.test_bev_ab --write

The episodes and their actions are the camera A/B's (test_camera_ab), with the BEV on instead of the camera.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tests.carlalite_env.frame_digest import (LAYER_MEAN_TOL, fixture_mismatches, image_digest, image_mismatch,
                                              mask_mismatch, pack_levels, unpack)
from tests.carlalite_env.test_camera_ab import episode_frames, read_fixture, write_fixture

FIXTURE = Path(__file__).parent / "data" / "bev_frames.json"
LAYER_BLOCK = 32  # [px] the town layers (Town06: 827 x 3477 px) as 32 x 32 block means
ORIGIN_TOL = 1e-6  # [m] the town layers' world origin
# (split, route, weather, traffic, reset seed): every town once; the BEV costs no texture, so all six
EPISODES = (
    ("train", "Town01-train-00", "ClearNoon", "busy", 0),
    ("test", "Town02-test-01", "WetSunset", "busy", 1),
    ("train", "Town03-train-04", "HardRainNoon", "busy", 2),
    ("test", "Town04-test-03", "SoftRainSunset", "busy", 3),
    ("test", "Town05-test-02", "WetSunset", "dense", 4),
    ("train", "Town06-train-01", "ClearSunset", "regular", 5),
)


def bev_frames() -> dict:
    """Per episode: its BEV frames (steps, 15, S, S); per town: its static layers (road, marks) and their origin."""
    from carlalite_env.sensors.bev import static_layers

    res, towns = {}, {}

    def on_step(env, obs, step):
        towns[env.world.town.name] = (env.world.town, env.unwrapped.config["bev"]["pixels_per_m"])
        return obs["bev"]

    for ep in EPISODES:
        res["/".join(map(str, ep))] = np.stack(episode_frames(*ep, on_step, obs_key="bev"))
    for name, (town, ppm) in sorted(towns.items()):
        road, marks, origin = static_layers(town, ppm)
        res[f"static_layers/{name}"] = {"road": [road], "marks": [marks], "origin": [float(v) for v in origin]}
    return res


def bev_digest(frames: dict) -> dict:
    return {key: pack_levels(v) if isinstance(v, np.ndarray) else
            {k: x if k == "origin" else image_digest(x, LAYER_BLOCK) for k, x in v.items()}
            for key, v in frames.items()}


def bev_mismatches(frames: dict, want: dict) -> list[str]:
    """Where frames differ from the fixture beyond the tolerance (empty: they match)."""
    def entry(key, got, ref):
        if isinstance(got, np.ndarray):  # an episode's frames
            ref = unpack(ref)
            if len(got) != len(ref):
                return [f"{key}: {len(got)} steps, fixture {len(ref)}"]
            return [f"{key} step {k}: {why}" for k, (g, r) in enumerate(zip(got, ref)) if (why := mask_mismatch(g, r))]
        out = [f"{key} {k}: {why}" for k in ("road", "marks") if (why := image_mismatch(got[k], ref[k], LAYER_MEAN_TOL))]
        if np.abs(np.subtract(got["origin"], ref["origin"])).max() > ORIGIN_TOL:
            out.append(f"{key}: origin {got['origin']}, fixture {ref['origin']}")
        return out

    return fixture_mismatches(frames, want, entry)


def test_bev_frames_are_unchanged():
    problems = bev_mismatches(bev_frames(), read_fixture(FIXTURE))
    assert not problems, "\n".join(problems[:10])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help=f"(re)write {FIXTURE.name} from the current code")
    if ap.parse_args().write:
        write_fixture(FIXTURE, bev_digest(bev_frames()))
        print("wrote", FIXTURE)
