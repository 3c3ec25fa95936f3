"""Camera A/B: the frames of fixed episodes hash as they did when the fixture was written.

A refactor of the camera (or of what it draws) must not change a pixel unless it says so. The fixture
(tests/carlalite_env/data/camera_frames.json) holds a sha256 per frame of a few short episodes (towns, weathers
and traffic differ; the ego stands still for a few steps, then follows its route), written by this module:

    python -m tests.carlalite_env.test_camera_ab --write

Two frames per step: what the env returns (drawn in the weather's light, then augmented) and a second camera's
clean render_labelled (ClearNoon, RGB + surface channel); and per town its whole ground texture (markings the
episodes do not pass are in it). The actions come from a pure pursuit written here,
not the autopilot, so that only the world and the camera decide the frames.
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

FIXTURE = Path(__file__).parent / "data" / "camera_frames.json"
STEPS = 40
STAND_STEPS = 4  # full brake first: the camera keeps its ground rows while the ego stands
# (split, route, weather, traffic, reset seed): two-way roads with one and two lanes a side (Town01, Town03), a
# one-way four-lane highway (Town06); four weathers. Each new town costs its ground texture (seconds), so three.
EPISODES = (
    ("train", "Town01-train-00", "ClearNoon", "busy", 0),
    ("train", "Town03-train-04", "HardRainNoon", "busy", 1),
    ("train", "Town06-train-01", "ClearSunset", "regular", 2),
    ("eval", "Town01-train-03", "WetNoon", "busy", 3),
)


def pursuit_action(world, step: int, lookahead_m: float = 8.0) -> np.ndarray:
    """(acc, steer): brake for STAND_STEPS, then full throttle steering at the route point lookahead_m ahead."""
    if step < STAND_STEPS:
        return np.array([-1.0, 0.0], np.float32)
    r = world.route
    tx, ty = r.xy[min(world.k + int(lookahead_m / 0.5), r.n - 1)] - world.ego.position
    err = (np.arctan2(ty, tx) - float(world.ego.heading) + np.pi) % (2 * np.pi) - np.pi
    return np.array([1.0, np.clip(-2.0 * err, -1.0, 1.0)], np.float32)  # steer > 0 turns right


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def episode_hashes(split, route, weather, traffic, seed, on_step, obs_key="camera") -> list:
    """Run one episode of STEPS steps with the obs_key sensor on; on_step(env, obs) -> list of hashes per step."""
    import gymnasium as gym

    import carlalite_env  # noqa: F401  (registers the id)

    env = gym.make("LeaderboardLite-v0", split=split, route=route, weather=weather, traffic=traffic,
                   obs_keys=[obs_key]).unwrapped
    obs, _ = env.reset(seed=seed)
    out = [on_step(env, obs)]
    for k in range(STEPS):
        obs, _, term, trunc, _ = env.step(pursuit_action(env.world, k))
        out.append(on_step(env, obs))
        if term or trunc:
            break
    env.close()
    return out


def camera_hashes() -> dict:
    from carlalite_env.config import DEFAULT_CONFIG
    from carlalite_env.sensors.camera import CameraSensor, ground_texture

    res, towns = {}, {}
    for ep in EPISODES:
        clean = CameraSensor(DEFAULT_CONFIG["camera"])  # a second camera: the clean look, own caches

        def on_step(env, obs):
            towns[env.world.town.name] = env.world.town
            return [_sha(obs["camera"]), _sha(clean.render_labelled(env.world))]

        res["/".join(map(str, ep))] = episode_hashes(*ep, on_step)
    for name, town in sorted(towns.items()):
        tex, coarse, _ = ground_texture(town)
        res[f"ground_texture/{name}"] = [[_sha(tex), _sha(coarse)]]
    return res


def machine() -> dict:
    """What pixel hashes depend on besides the code: the CPU (numba compiles for it, OpenCV dispatches SIMD paths
    by it) and the builds of numba, OpenCV and numpy."""
    import platform

    import cv2
    import numba

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "numba": numba.__version__, "cv2": cv2.__version__, "numpy": np.__version__}


def write_fixture(path: Path, hashes: dict):
    from carlalite_env.atomic import write_json

    write_json(path, {"_machine": machine(), **hashes})


def check_against(path: Path, got: dict):
    want = json.loads(path.read_text())
    written_on = want.pop("_machine", None)
    if written_on != machine():  # another CPU or build may round differently: the hashes only compare on the same
        pytest.skip(f"{path.name} was written on {written_on}; this machine is {machine()} (rewrite it with --write "
                    "at a trusted commit to compare here)")
    assert sorted(got) == sorted(want)
    for ep, frames in want.items():
        assert len(got[ep]) == len(frames), ep
        for k, (g, w) in enumerate(zip(got[ep], frames)):
            assert g == w, f"{ep} step {k}: frame hashes differ"


def test_camera_frames_are_unchanged():
    check_against(FIXTURE, camera_hashes())


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help=f"(re)write {FIXTURE.name} from the current code")
    if ap.parse_args().write:
        write_fixture(FIXTURE, camera_hashes())
        print("wrote", FIXTURE)
