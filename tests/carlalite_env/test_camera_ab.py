"""Camera A/B: the frames of fixed episodes look as they did when the fixture was written, on any CPU.

A refactor of the camera (or of what it draws) must not change what it draws unless it says so. The fixture
(tests/carlalite_env/data/camera_frames.json) holds a digest of every CHECK_EVERY-th frame of a few short
episodes (towns, weathers and traffic differ; the ego stands still for a few steps, then follows its route):
16 x 16 block means and channel means, compared with a tolerance that float rounding on another CPU stays far
inside and a real change (the ego 0.5 m away) far outside (tests/carlalite_env/frame_digest.py). Written by:

    python -m tests.carlalite_env.test_camera_ab --write

Two frames per checked step: what the env returns (drawn in the weather's light, then augmented) and a second
camera's clean render_labelled (ClearNoon, RGB + surface channel); and per town its whole ground texture
(markings the episodes do not pass are in it). The actions come from a pure pursuit written here, not the
autopilot, so that only the world and the camera decide the frames.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from tests.carlalite_env.frame_digest import fixture_mismatches, image_digest, image_mismatch

FIXTURE = Path(__file__).parent / "data" / "camera_frames.json"
STEPS = 40
CHECK_EVERY = 8  # [steps] the camera fixture keeps every 8th frame (steps 0, 8, ..., 40)
BLOCK = 16  # [px] camera frames: 9 x 16 blocks
TEXTURE_BLOCK, COARSE_BLOCK = 256, 64  # [px] ground texture (2340 x 2820 in Town01) and its coarse level (1/4 size)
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


def episode_frames(split, route, weather, traffic, seed, on_step, obs_key="camera") -> list:
    """Run one episode of STEPS steps with the obs_key sensor on; the list of on_step(env, obs, step) per step
    (steps 0..STEPS, fewer if the episode ends)."""
    import gymnasium as gym

    import carlalite_env  # noqa: F401  (registers the id)

    env = gym.make("LeaderboardLite-v0", split=split, route=route, weather=weather, traffic=traffic,
                   obs_keys=[obs_key]).unwrapped
    obs, _ = env.reset(seed=seed)
    out = [on_step(env, obs, 0)]
    for k in range(STEPS):
        obs, _, term, trunc, _ = env.step(pursuit_action(env.world, k))
        out.append(on_step(env, obs, k + 1))
        if term or trunc:
            break
    env.close()
    return out


def camera_frames() -> dict:
    """Per episode: the checked steps and their frames (env camera, clean render_labelled); per town: its ground
    texture and the texture's coarse level."""
    from carlalite_env.config import DEFAULT_CONFIG
    from carlalite_env.sensors.camera import CameraSensor, ground_texture

    res, towns = {}, {}
    for ep in EPISODES:
        clean = CameraSensor(DEFAULT_CONFIG["camera"])  # a second camera: the clean look, own caches

        def on_step(env, obs, step):
            towns[env.world.town.name] = env.world.town
            if step % CHECK_EVERY == 0:
                return step, obs["camera"], clean.render_labelled(env.world)

        kept = [f for f in episode_frames(*ep, on_step) if f is not None]
        res["/".join(map(str, ep))] = {"steps": [f[0] for f in kept], "camera": [f[1] for f in kept],
                                       "clean": [f[2] for f in kept]}
    for name, town in sorted(towns.items()):
        tex, coarse, _ = ground_texture(town)
        res[f"ground_texture/{name}"] = {"texture": [tex], "coarse": [coarse]}
    return res


BLOCKS = {"camera": BLOCK, "clean": BLOCK, "texture": TEXTURE_BLOCK, "coarse": COARSE_BLOCK}


def camera_digest(frames: dict) -> dict:
    return {key: {k: v if k == "steps" else image_digest(v, BLOCKS[k]) for k, v in entry.items()}
            for key, entry in frames.items()}


def camera_mismatches(frames: dict, want: dict) -> list[str]:
    """Where frames differ from the fixture's digests beyond the tolerance (empty: they match)."""
    def entry(key, got, ref):
        if got.get("steps") != ref.get("steps"):
            return [f"{key}: steps {got.get('steps')}, fixture {ref.get('steps')}"]
        at = f" (images: steps {got['steps']})" if "steps" in got else ""
        return [f"{key} {k}: {why}{at}" for k, images in got.items()
                if k != "steps" and (why := image_mismatch(images, ref[k]))]

    return fixture_mismatches(frames, want, entry)


def machine() -> dict:
    """Where a fixture was written, as a record: the CPU (numba compiles for it, numpy and OpenCV dispatch SIMD
    paths by it) and the builds of numba, OpenCV and numpy. The tolerance makes the digests hold on others."""
    import platform

    import cv2
    import numba

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "numba": numba.__version__, "cv2": cv2.__version__, "numpy": np.__version__}


def write_fixture(path: Path, digest: dict):
    from carlalite_env.atomic import write_json

    write_json(path, {"_written_on": machine(), **digest})


def read_fixture(path: Path) -> dict:
    """The fixture's digests (without the machine that wrote it: the tolerance makes them hold on any)."""
    want = json.loads(path.read_text())
    want.pop("_written_on", None)
    return want


def test_camera_frames_are_unchanged():
    problems = camera_mismatches(camera_frames(), read_fixture(FIXTURE))
    assert not problems, "\n".join(problems[:10])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help=f"(re)write {FIXTURE.name} from the current code")
    if ap.parse_args().write:
        write_fixture(FIXTURE, camera_digest(camera_frames()))
        print("wrote", FIXTURE)
