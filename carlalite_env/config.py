"""The env's configuration: every key declared once with its unit, validated strictly.

highway-env's configure() is a shallow update that accepts typos; here an unknown key or an invalid value
raises a ValueError that lists the valid ones (as MetaDrive's Config does).
"""
from __future__ import annotations

import copy
import os

SPLITS = ("train", "eval", "test")
TRAFFIC = {"empty": 0.0, "regular": 0.3, "dense": 0.6, "busy": 1.0}  # share of the busy counts
MODES = ("eval", "train")  # eval: Leaderboard rules end an episode; train: Roach's training terminations
OBS_KEYS = ("camera", "speed", "command", "measurements", "bev")
MEASUREMENT_FIELDS = ("speed", "vx", "vy", "last_acc", "last_steer", "heading_error", "lateral_offset",
                      "speed_limit")  # [m/s, m/s, m/s, -, -, rad, m (> 0 right of route), m/s]

DEFAULT_CONFIG = {
    "split": "train",  # train | eval (train routes, eval weathers) | test
    "town": None,  # restrict route draws to this town of the split (None: all towns of the split)
    "route": None,  # a route id (carlalite_env.list_routes, or one of routes_file), an inline route dict (docs/routes.md); "random": a fresh random route in the split's towns each reset (train/eval only); None: drawn from the split by the reset seed
    "weather": None,  # a weather name of the split; None: the route's own weather (route files), else drawn by the reset seed
    "routes_file": None,  # path of a route file (docs/routes.md): its routes of the split are drawn when route is None, and their ids are valid routes; None: the benchmark's routes
    "traffic": "busy",  # empty | regular | dense | busy
    "mode": "eval",  # eval | train
    "obs_keys": OBS_KEYS,  # subset of OBS_KEYS to compute (a camera agent need not pay for the BEV)
    "camera": {
        "height": 144,  # [px]
        "width": 256,  # [px]
        "fov_deg": 100.0,  # [deg] horizontal field of view (Roach's front camera)
        "x": 1.5,  # [m] ahead of the car's centre
        "z": 2.0,  # [m] above the ground
        "pitch_deg": -8.0,  # [deg] negative looks down
    },
    "bev": {
        "size": 96,  # [px] square
        "pixels_per_m": 2.5,  # [px/m]: 96 px cover 38.4 m as Roach's 192 px at 5 px/m
        "ego_from_bottom": 20,  # [px] (Roach: 40 of 192)
        "history_s": (0.0, 0.5, 1.0, 1.5),  # [s] ages of the history frames (Roach)
    },
    "reward": {  # Roach's reward terms and their weights (docs/reference.md §3)
        "v_max": 6.0,  # [m/s] desired speed on a free road
        "w_speed": 1.0,
        "w_position": 1.0,
        "w_rotation": 1.0,
        "w_action": 1.0,
        "w_terminal": 1.0,
        "w_infraction": 0.0,  # not Roach's: the Leaderboard's coefficients as a reward (carlalite_env/reward.py)
    },
    "train_max_lateral_m": 3.5,  # [m] train mode ends an episode beyond this lateral deviation (Roach)
    "train_blocked_s": 90.0,  # [s] train mode: blocked after this long below 0.1 m/s (Roach)
    "max_episode_steps": None,  # [steps] None: the Leaderboard timeout ends the route
}


def _check(base: dict, upd: dict, path: str):
    for k, v in upd.items():
        if k not in base:
            raise ValueError(f"unknown config key {path}{k!r}; valid: {sorted(base)}")
        if isinstance(base[k], dict):
            if not isinstance(v, dict):
                raise ValueError(f"config {path}{k} must be a dict with keys {sorted(base[k])}")
            _check(base[k], v, f"{path}{k}.")


def make_config(**overrides) -> dict:
    """DEFAULT_CONFIG updated (deeply) with overrides; unknown keys and invalid values raise."""
    cfg = copy.deepcopy(DEFAULT_CONFIG)
    _check(cfg, overrides, "")
    for k, v in overrides.items():
        if isinstance(cfg[k], dict):
            cfg[k].update(v)
        else:
            cfg[k] = v
    if cfg["split"] not in SPLITS:
        raise ValueError(f"split {cfg['split']!r}; valid: {SPLITS}")
    if cfg["traffic"] not in TRAFFIC:
        raise ValueError(f"traffic {cfg['traffic']!r}; valid: {tuple(TRAFFIC)}")
    if cfg["routes_file"] is not None and not isinstance(cfg["routes_file"], (str, os.PathLike)):
        raise ValueError(f"routes_file {cfg['routes_file']!r}: a path (str) or None")
    if cfg["mode"] not in MODES:
        raise ValueError(f"mode {cfg['mode']!r}; valid: {MODES}")
    keys = cfg["obs_keys"]
    if isinstance(keys, str) or not set(keys) <= set(OBS_KEYS) or not keys:
        raise ValueError(f"obs_keys {keys!r}: a non-empty list drawn from {OBS_KEYS}")
    cfg["obs_keys"] = tuple(k for k in OBS_KEYS if k in keys)
    cam = cfg["camera"]
    if cam["height"] < 8 or cam["width"] < 8 or not 10 <= cam["fov_deg"] <= 170:
        raise ValueError("camera: height, width >= 8 px and 10 <= fov_deg <= 170")
    if cfg["bev"]["size"] < 16 or cfg["bev"]["pixels_per_m"] <= 0:
        raise ValueError("bev: size >= 16 px and pixels_per_m > 0")
    return cfg
