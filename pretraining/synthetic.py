"""A synthetic pool for tests and smoke runs without the simulator.

Frames are windows of a fixed random panorama along a 1-D loop road (radius ``radius_m``), so the image is a
function of the place (VPR has true positives across drives); weather tints the frame, and the scene labels
are drawn into it (a traffic-light disc, a junction band, a dark box for a close vehicle), so the
supervised scene classes and the k-NN monitor have something learnable.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from pretraining.pool import ImagePool, PoolRecord
from pretraining.splits import TRAIN_WEATHERS

_TINT = {"ClearNoon": (1.0, 1.0, 1.0), "WetNoon": (0.8, 0.85, 0.95), "HardRainNoon": (0.55, 0.6, 0.7),
         "ClearSunset": (1.1, 0.8, 0.6)}
_LIGHT_RGB = {1: (0, 230, 0), 2: (240, 220, 0), 3: (240, 0, 0)}


def make_synthetic_pool(
    root: str | Path,
    *,
    n_episodes: int = 8,
    frames_per_episode: int = 32,
    image_size: tuple[int, int] = (64, 64),
    radius_m: float = 30.0,
    step_m: float = 1.5,
    shard_size: int = 64,
    rng: np.random.Generator,
) -> ImagePool:
    """Write ``n_episodes`` drives round the loop into a new pool at ``root`` and return it."""
    h, w = image_size
    circumference = 2 * math.pi * radius_m
    px_per_m = w / 8.0  # a frame shows 8 m of road-side
    pano_w = int(circumference * px_per_m)
    coarse = rng.integers(0, 256, size=(max(2, h // 8), max(2, pano_w // 8), 3)).astype(np.float32)
    pano = cv2.resize(coarse, (pano_w, h), interpolation=cv2.INTER_CUBIC).clip(0, 255)
    pano = np.concatenate([pano, pano[:, :w]], axis=1)  # wrap round the loop
    junctions = [(0.1, 0.18), (0.55, 0.63)]  # fractions of the loop
    lights = {0.1: 0.05, 0.55: 0.5}  # junction start -> where its light becomes visible
    pool = ImagePool(root, image_shape=(h, w, 3), shard_size=shard_size)
    for ep in range(n_episodes):
        weather = TRAIN_WEATHERS[ep % len(TRAIN_WEATHERS)]
        s = float(rng.uniform(0, circumference))
        light_phase = int(rng.integers(0, 3))
        for t in range(frames_per_episode):
            s = (s + step_m * float(rng.uniform(0.7, 1.3))) % circumference
            u = s / circumference
            in_junction = any(a <= u < b for a, b in junctions)
            light = 0
            for start, visible in lights.items():
                if visible <= u < start + 0.04:
                    light = 1 + (light_phase + t // 10) % 3
            vehicle_m = float(rng.uniform(5, 40)) if rng.random() < 0.4 else math.inf
            off = int(s * px_per_m)
            img = pano[:, off:off + w] * np.asarray(_TINT[weather], dtype=np.float32)
            img = img + rng.normal(0, 6, size=img.shape)
            if in_junction:
                img[int(0.75 * h):] = 110
            if light:
                cv2.circle(img, (int(0.8 * w), int(0.15 * h)), max(2, h // 12), _LIGHT_RGB[light], -1)
            if vehicle_m < 20:
                half = int(w * 2.0 / vehicle_m)
                cv2.rectangle(img, (w // 2 - half, int(0.7 * h) - half), (w // 2 + half, int(0.7 * h)), (20, 20, 20), -1)
            theta = s / radius_m
            rec = PoolRecord(
                episode=ep, frame=t, town="Town01", route="synthetic_loop", weather=weather,
                pose=(radius_m * math.cos(theta), radius_m * math.sin(theta), (theta + math.pi / 2) % (2 * math.pi)),
                in_junction=in_junction, light_ahead=light, vehicle_ahead_m=vehicle_m,
            )
            pool.append(img.clip(0, 255).astype(np.uint8), rec)
    pool.flush()
    return pool
