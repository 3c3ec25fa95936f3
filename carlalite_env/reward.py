"""Roach's reward (Zhang et al. 2021; docs/reference.md §3) as named terms, reported in info["reward_terms"].

r = r_speed + r_position + r_rotation + r_action + r_terminal, each with a weight from config["reward"]:
- r_speed = 1 - |v - v_desired| / v_max, where v_desired = v_max, lowered linearly to 0 over 5 m as the ego
  nears a hazard vehicle (stops 8 m short), a walker (6 m), a red/yellow light or an unfinished stop sign (5 m);
- r_position = -lateral distance to the route / 2;  r_rotation = -|heading error| [rad];
- r_action = -0.1 when the steering changes by more than 0.01;
- r_terminal = -1 at a terminal event, and -speed more for a collision or a red light.
"""
from __future__ import annotations

import numpy as np

from .world.lights import RED, YELLOW

STOP_SHORT_M = {"vehicle_m": 8.0, "walker_m": 6.0, "light_m": 5.0, "stop_m": 5.0}  # Roach's margins [m]
RAMP_M = 5.0  # [m] over which v_desired goes from 0 to v_max


def desired_speed(hazards: dict, v_max: float) -> float:
    v = v_max
    for key, short in STOP_SHORT_M.items():
        d = hazards[key]
        if key == "light_m" and hazards["light_state"] not in (RED, YELLOW):
            continue
        if np.isfinite(d):
            v = min(v, v_max * float(np.clip(max(d - short, 0.0), 0.0, RAMP_M)) / RAMP_M)
    return v


def roach_reward(*, speed: float, lateral_offset: float, heading_error: float, steer: float,
                 last_steer: float | None, hazards: dict, terminal: bool, severe: bool, weights: dict):
    """Returns (total, terms). severe: the terminal event was a collision or a red light."""
    v_max = weights["v_max"]
    v_des = desired_speed(hazards, v_max)
    terms = {
        "r_speed": 1.0 - abs(speed - v_des) / v_max,
        "r_position": -abs(lateral_offset) / 2.0,
        "r_rotation": -abs(heading_error),
        "r_action": -0.1 if (last_steer is not None and abs(steer - last_steer) > 0.01) else 0.0,
        "r_terminal": (-1.0 - (speed if severe else 0.0)) if terminal else 0.0,
    }
    w = {"r_speed": weights["w_speed"], "r_position": weights["w_position"], "r_rotation": weights["w_rotation"],
         "r_action": weights["w_action"], "r_terminal": weights["w_terminal"]}
    total = float(sum(w[k] * v for k, v in terms.items()))
    terms["v_desired"] = v_des
    return total, terms
