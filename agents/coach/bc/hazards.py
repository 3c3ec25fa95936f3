"""Hazard frames: the moving frames with a walker or vehicle on the route close ahead.

About 3 % of the autopilot's frames; a cloned coach drives on through most of them (it brakes in 24 %
of the frames where a walker stands on its route and the label brakes). ``tools/coach_brake_recall.py`` scores
a coach's braking in them against the labels (``docs/findings.md``).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from agents.coach.demos import STOPPED_MPS
from carlalite_env.config import DEFAULT_CONFIG
from carlalite_env.sensors import bev as bev_channels

HAZARD_AHEAD_M = 15.0
HAZARD_CHANNELS = [bev_channels.VEHICLES.start, bev_channels.WALKERS.start]  # age 0 (now)


def hazard_frames(bev: np.ndarray, speed: np.ndarray, bev_cfg: Optional[dict] = None) -> np.ndarray:
    """(N,) bool: moving frames (speed >= STOPPED_MPS) with a vehicle or walker (now) on the route within
    HAZARD_AHEAD_M ahead of the ego (the BEV rows between the ego and that distance)."""
    cfg = DEFAULT_CONFIG["bev"] if bev_cfg is None else bev_cfg
    ego_row = int(cfg["size"]) - int(cfg["ego_from_bottom"])
    rows = slice(max(ego_row - int(round(HAZARD_AHEAD_M * float(cfg["pixels_per_m"]))), 0), ego_row)
    route = bev[:, bev_channels.ROUTE, rows] > 0
    actors = (bev[:, HAZARD_CHANNELS, rows] > 0).any(axis=1)
    return (np.asarray(speed) >= STOPPED_MPS) & (route & actors).any(axis=(1, 2))
