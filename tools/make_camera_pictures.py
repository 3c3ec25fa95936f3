"""Pictures of the front camera for the docs: sample frames from every town, and one frame under every weather.

    .venv/bin/python tools/make_camera_pictures.py            # writes docs/camera_towns.png, docs/weathers.png
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from carlalite_env.cli import option, parse_config
from carlalite_env.config import DEFAULT_CONFIG, TRAFFIC
from carlalite_env.sensors.camera import CameraSensor
from carlalite_env.sensors.weather import SPLIT_WEATHERS, WeatherAugmentation
from carlalite_env.world.routes import build_route, routes_of_split
from carlalite_env.world.town import TOWN_NAMES, load_town
from carlalite_env.world.world import World


@dataclass(frozen=True, kw_only=True)
class Options:
    out_dir: str = option("docs", "where the PNGs go")
    frames_per_town: int = option(2, "sample frames per town in camera_towns.png")
    warmup_steps: int = option(150, "world steps before the first frame (traffic spreads out, lights cycle)")
    traffic: str = option(DEFAULT_CONFIG["traffic"], "traffic level", choices=tuple(TRAFFIC))
    scale: int = option(2, "pixel upscaling of the 256x144 frames in the pictures (nearest neighbour)")
    weather_town: str = option("Town01", "town of the weather picture", choices=TOWN_NAMES)
    seed: int = option(0, "seed of the worlds' traffic and the weathers")


def busy_world(town_name: str, traffic: str, seed: int) -> World:
    """A world in a town with the env's traffic counts for that level, on the town's first route."""
    town = load_town(town_name)
    ref = town.spec.get("carla_busy", {})
    ratio = town.total_lane_km / ref.get("lane_km_estimate", town.total_lane_km)
    n_veh = int(round(TRAFFIC[traffic] * ref.get("vehicles", 0) * ratio))
    n_walk = int(round(TRAFFIC[traffic] * ref.get("walkers", 0) * ratio))
    specs = routes_of_split("train", town_name) or routes_of_split("test", town_name)
    w = World(town)
    w.reset(build_route(specs[0]), np.random.default_rng(seed), n_veh, n_walk)
    return w


def place_ego(w: World, k: int):
    """Put the ego on route point k (the camera only reads the ego's pose)."""
    k = int(np.clip(k, 0, w.route.n - 1))
    w.ego.position = w.route.xy[k].copy()
    w.ego.heading = float(w.route.heading[k])


def label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.rectangle(img, (0, 0), (8 + 8 * len(text), 18), (0, 0, 0), -1)
    cv2.putText(img, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def up(img, s):
    return cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)


def busiest_point(w: World, cam: CameraSensor, candidates) -> int:
    """The candidate route point with the most vehicles and walkers within 40 m ahead of the ego (and none on
    top of it: the ego is teleported there)."""
    best, score = candidates[0], -1
    for k in candidates:
        p, h = w.route.xy[k], w.route.heading[k]
        if w.traffic.n and np.min(np.linalg.norm(w.traffic.xy - p, axis=1)) < 7.0:
            continue
        fwd = np.array([np.cos(h), np.sin(h)])
        n = 0
        for xy in (w.traffic.xy, w.walkers.xy):
            if len(xy):
                d = xy - p
                a = d @ fwd
                n += int(np.sum((a > 3) & (a < 40) & (np.abs(d @ np.array([-fwd[1], fwd[0]])) < 0.6 * a + 4)))
        if n > score:
            best, score = k, n
    return best


def camera_towns(o: Options, cam: CameraSensor) -> np.ndarray:
    rows = []
    for name in TOWN_NAMES:
        w = busy_world(name, o.traffic, o.seed)
        for _ in range(o.warmup_steps):
            w.step(np.array([0.0, 0.0]))  # the ego waits at its start; the town comes alive
        n = w.route.n
        tiles = []
        for i in range(o.frames_per_town):
            lo, hi = int(n * i / o.frames_per_town), int(n * (i + 1) / o.frames_per_town)
            k = busiest_point(w, cam, list(range(lo, max(hi - 1, lo + 1), 10)))
            place_ego(w, k)
            tiles.append(label(up(cam.render(w), o.scale), f"{name}  route point {k}"))
        rows.append(np.concatenate(tiles, 1))
    return np.concatenate(rows, 0)


def weathers(o: Options, cam: CameraSensor) -> np.ndarray:
    w = busy_world(o.weather_town, o.traffic, o.seed)
    for _ in range(o.warmup_steps):
        w.step(np.array([0.0, 0.0]))
    # a busy spot, looking roughly west so that the sunset's low sun is in view
    west = [k for k in range(0, w.route.n, 5) if np.cos(w.route.heading[k] - np.pi) > 0.8] or list(range(0, w.route.n, 5))
    place_ego(w, busiest_point(w, cam, west))
    frame = cam.render_labelled(w)
    rgb, surface = np.ascontiguousarray(frame[..., :3]), frame[..., 3]
    tiles = []
    for split in ("train", "eval", "test"):
        for name in SPLIT_WEATHERS[split]:
            aug = WeatherAugmentation(name, o.seed, cam.height, cam.width, cam.horizon_v, cam.f)
            tiles.append(label(up(aug(rgb, 7, surface=surface, yaw=float(w.ego.heading)), o.scale), f"{split}: {name}"))
    rows = [np.concatenate(tiles[i:i + 2], 1) for i in range(0, len(tiles), 2)]
    return np.concatenate(rows, 0)


def main(o: Options):
    out = Path(o.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cam = CameraSensor(DEFAULT_CONFIG["camera"])
    cv2.imwrite(str(out / "camera_towns.png"), camera_towns(o, cam)[..., ::-1])
    cv2.imwrite(str(out / "weathers.png"), weathers(o, cam)[..., ::-1])
    print(f"wrote {out / 'camera_towns.png'} and {out / 'weathers.png'}")


if __name__ == "__main__":
    main(parse_config(Options, prog="python tools/make_camera_pictures.py", description=__doc__))
