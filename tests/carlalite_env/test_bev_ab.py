"""BEV A/B: the BEV of fixed episodes, and every town's static rasters, hash as they did when the fixture was
written. The shipped coach reads these pixels, so they must not change.

The fixture (tests/carlalite_env/data/bev_frames.json) is written by this module:

    python -m tests.carlalite_env.test_bev_ab --write

The episodes and their actions are the camera A/B's (test_camera_ab), with the BEV on instead of the camera.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from tests.carlalite_env.test_camera_ab import _sha, check_against, episode_hashes, write_fixture

FIXTURE = Path(__file__).parent / "data" / "bev_frames.json"
# (split, route, weather, traffic, reset seed): every town once; the BEV costs no texture, so all six
EPISODES = (
    ("train", "Town01-train-00", "ClearNoon", "busy", 0),
    ("test", "Town02-test-01", "WetSunset", "busy", 1),
    ("train", "Town03-train-04", "HardRainNoon", "busy", 2),
    ("test", "Town04-test-03", "SoftRainSunset", "busy", 3),
    ("test", "Town05-test-02", "WetSunset", "dense", 4),
    ("train", "Town06-train-01", "ClearSunset", "regular", 5),
)


def bev_hashes() -> dict:
    from carlalite_env.sensors.bev import static_layers

    res, towns = {}, {}

    def on_step(env, obs):
        towns[env.world.town.name] = (env.world.town, env.unwrapped.config["bev"]["pixels_per_m"])
        return [_sha(obs["bev"])]

    for ep in EPISODES:
        res["/".join(map(str, ep))] = episode_hashes(*ep, on_step, obs_key="bev")
    for name, (town, ppm) in sorted(towns.items()):
        road, marks, origin = static_layers(town, ppm)
        res[f"static_layers/{name}"] = [[_sha(road), _sha(marks), repr(tuple(float(v) for v in origin))]]
    return res


def test_bev_frames_are_unchanged():
    check_against(FIXTURE, bev_hashes())


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help=f"(re)write {FIXTURE.name} from the current code")
    if ap.parse_args().write:
        write_fixture(FIXTURE, bev_hashes())
        print("wrote", FIXTURE)
