"""Roach's reward (Zhang et al. 2021; docs/reference.md §3) as named terms, reported in info["reward_terms"].

r = r_speed + r_position + r_rotation + r_action + r_terminal, each with a weight from config["reward"]:
- r_speed = 1 - |v - v_desired| / v_max, where v_desired = v_max, lowered linearly to 0 over 5 m as the ego
  nears a hazard vehicle (stops 8 m short), a walker (6 m), a red/yellow light or an unfinished stop sign (5 m);
- r_position = -lateral distance to the route / 2;  r_rotation = -|heading error| [rad];
- r_action = -0.1 when the steering changes by more than 0.01;
- r_terminal = -1 at a terminal event, and -speed more for a collision or a red light;
- r_infraction = -(1 - c) for each infraction of the step whose Leaderboard coefficient is c (carlalite_env/
  metrics.py PENALTY: a vehicle collision -0.4): the share of the driving score the Leaderboard takes for it. Not
  Roach's: its weight ``w_infraction`` is 0 by default. Roach's terminal term prices a collision at a few units
  whatever the Leaderboard takes for it (docs/coach.md, "The reward against the Leaderboard's penalties").
"""
from __future__ import annotations

import numpy as np

from .metrics import PENALTY
from .world.lights import RED, YELLOW
from .world.world import Hazards

STOP_SHORT_M = {"vehicle": 8.0, "walker": 6.0, "light": 5.0, "stop_sign": 5.0}  # Roach's margins [m]
RAMP_M = 5.0  # [m] over which v_desired goes from 0 to v_max


def stop_distances(hazards: Hazards) -> dict:
    """Distance [m] to each thing Roach's reward slows for (keys of STOP_SHORT_M; inf: none): the vehicle and the
    walker ahead, the light ahead while red or yellow, the next stop sign not served yet."""
    return {"vehicle": hazards.vehicle_m, "walker": hazards.walker_m,
            "light": hazards.light_m if hazards.light_state in (RED, YELLOW) else np.inf,
            "stop_sign": hazards.stop_sign_m}


def desired_speed(hazards: Hazards, v_max: float) -> float:
    v = v_max
    for key, d in stop_distances(hazards).items():
        if np.isfinite(d):
            v = min(v, v_max * float(np.clip(max(d - STOP_SHORT_M[key], 0.0), 0.0, RAMP_M)) / RAMP_M)
    return v


def roach_reward(*, speed: float, lateral_offset: float, heading_error: float, steer: float,
                 last_steer: float | None, hazards: Hazards, terminal: bool, severe: bool, weights: dict, events=()):
    """Returns (total, terms). severe: the terminal event was a collision or a red light; events: the step's
    infraction events (World.step's)."""
    v_max = weights["v_max"]
    v_des = desired_speed(hazards, v_max)
    terms = {
        "r_speed": 1.0 - abs(speed - v_des) / v_max,
        "r_position": -abs(lateral_offset) / 2.0,
        "r_rotation": -abs(heading_error),
        "r_action": -0.1 if (last_steer is not None and abs(steer - last_steer) > 0.01) else 0.0,
        "r_terminal": (-1.0 - (speed if severe else 0.0)) if terminal else 0.0,
        "r_infraction": -float(sum(1.0 - PENALTY[e] for e in events if e in PENALTY)),
    }
    w = {"r_speed": weights["w_speed"], "r_position": weights["w_position"], "r_rotation": weights["w_rotation"],
         "r_action": weights["w_action"], "r_terminal": weights["w_terminal"],
         "r_infraction": weights["w_infraction"]}
    total = float(sum(w[k] * v for k, v in terms.items()))
    terms["v_desired"] = v_des
    return total, terms
