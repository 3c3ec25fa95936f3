"""Pictures the README shows, rendered by the package: a town map with a route and busy traffic, and the BEV
channels beside the camera frame of the same moment.  Run: python tools/make_readme_pictures.py"""
import os
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
import cv2
import numpy as np

from agents.autopilot import Autopilot
from carlalite_env.env import LeaderboardLiteEnv
from carlalite_env.render import bev_composite, render_map, world_layers

DOCS = Path(__file__).resolve().parents[1] / "docs"


def label(img, text, org=(8, 22), scale=0.6):
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def town_map():
    env = LeaderboardLiteEnv(split="train", route="Town03-train-00", traffic="busy", obs_keys=["speed"])
    obs, _ = env.reset(seed=1)
    ap = Autopilot(env)
    for _ in range(600):
        obs, *_ = env.step(ap.act(obs))
    w = env.world
    full = render_map(w.town, ppm=1.6, **world_layers(w))
    zoom = render_map(w.town, ppm=6.0, crop=(w.ego.position[0], w.ego.position[1], 35.0), **world_layers(w))
    zoom = cv2.resize(zoom, (full.shape[0] // 2, full.shape[0] // 2))
    cv2.rectangle(zoom, (0, 0), (zoom.shape[1] - 1, zoom.shape[0] - 1), (255, 255, 255), 2)
    full[-zoom.shape[0]:, -zoom.shape[1]:] = zoom
    label(full, f"Town03, route {env.route_id} (blue), ego red, {w.traffic.n} vehicles, {w.walkers.n} walkers")
    cv2.imwrite(str(DOCS / "town_map.png"), full[:, :, ::-1])


def bev_channels():
    env = LeaderboardLiteEnv(split="train", route="Town01-train-03", traffic="busy",
                             obs_keys=["camera", "bev", "speed"] if _has_camera() else ["bev", "speed"])
    obs, _ = env.reset(seed=3)
    ap = Autopilot(env)
    best, best_score = None, -1
    for i in range(900):
        obs, *_ = env.step(ap.act(obs))
        b = obs["bev"]
        score = (b[3] > 0).sum() / 50 + (b[7] > 0).sum() / 20 + (b[11] > 0).sum() / 10
        if score > best_score and i > 50:
            best, best_score = {k: v.copy() for k, v in obs.items()}, score
    b = best["bev"]
    names = ["road", "route", "lane markings", "vehicles t", "vehicles -0.5s", "vehicles -1.0s", "vehicles -1.5s",
             "walkers t", "walkers -0.5s", "walkers -1.0s", "walkers -1.5s", "lights t", "lights -0.5s",
             "lights -1.0s", "lights -1.5s"]
    tiles = [label(cv2.cvtColor(cv2.resize(b[c], (192, 192), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2RGB),
                   names[c], (4, 14), 0.4) for c in range(15)]
    grid = np.concatenate([np.concatenate(tiles[r * 5:(r + 1) * 5], 1) for r in range(3)], 0)
    # a colour composite, Roach style
    comp = bev_composite(b)
    comp = label(cv2.resize(comp, (384, 384), interpolation=cv2.INTER_NEAREST), "BEV composite", (4, 16), 0.5)
    left = comp
    if "camera" in best:
        cam = best["camera"]
        cam = cv2.resize(cam, (384 * cam.shape[1] // cam.shape[0], 384))
        left = np.concatenate([label(cam.copy(), "front camera", (4, 16), 0.5), comp], 1)
    h = grid.shape[0]
    left = cv2.resize(left, (left.shape[1] * h // left.shape[0], h))
    cv2.imwrite(str(DOCS / "bev_channels.png"), np.concatenate([left, grid], 1)[:, :, ::-1])


def _has_camera():
    try:
        from carlalite_env.sensors.camera import CameraSensor  # noqa: F401
        return True
    except Exception:
        return False


if __name__ == "__main__":
    DOCS.mkdir(exist_ok=True)
    town_map()
    bev_channels()
    print("wrote", DOCS / "town_map.png", DOCS / "bev_channels.png")
