"""A rule-based privileged driver: pure-pursuit on the route, IDM speed control against the nearest hazard
(vehicle or walker on the path, red/yellow light, stop sign), and yielding at junctions to vehicles on
conflicting connectors. The quickstart's driver, a sanity expert and a baseline row in the benchmarks.

It keeps its own memory of the stop-sign lines it has stopped at (the world keeps only world facts): a stop with
the front within STOP_AT_LINE_M of a line lets it go; crossing the line forgets it. The memory follows the world
step by step, so ask act() at every step of an episode (benchmarks, DAgger and collection do); an autopilot
first asked mid-episode starts with an empty memory.
"""
from __future__ import annotations

import numpy as np

from carlalite_env.world.geometry import DS, wrap_angle
from carlalite_env.world.lights import RED, YELLOW
from carlalite_env.world.world import (ACC_BRAKE, ACC_THROTTLE, EGO_LENGTH, MAX_STEER, STOP_SPEED, Hazards,
                                       stopline_passage)

IDM_T, IDM_S0, IDM_A, IDM_B, DELTA = 1.5, 3.0, 2.0, 3.0, 4.0
A_LAT = 2.0  # [m/s2] comfortable lateral acceleration in curves
YIELD_LOOK_M = 18.0  # [m] look this far ahead for a junction to yield at
STOP_AT_LINE_M = 6.0  # [m] a careful driver's stop: the front bumper this close to a stop sign's line


class Autopilot:
    """`act(obs)` -> action (acc, steer). Reads privileged state from env.unwrapped.world."""

    def __init__(self, env, *, target_speed: float | None = None):
        self.env = env
        self.target_speed = target_speed  # [m/s] None: 90 % of the lane's speed limit
        # what it saw at its last act(): the world, its time and the ego's centre; per stop line of that town,
        # whether it has stopped at the line and not crossed it since
        self._seen_world, self._seen_time, self._seen_xy = None, 0.0, None
        self._stopped_at_line = np.zeros(0, bool)

    @property
    def world(self):
        return self.env.unwrapped.world

    def act(self, obs=None) -> np.ndarray:
        w = self.world
        self._remember_stops(w)
        r, p, h, v = w.route, w.ego.position, w.ego.heading, w.ego.speed
        # lateral: pure pursuit on the route polyline; the yaw rate of highway-env's bicycle model is
        # ~ v * delta / LENGTH, hence the effective wheelbase EGO_LENGTH
        look = max(2.5, 0.4 * v + 1.5)  # short enough not to cut corners into the next lane
        k = min(w.k + int(look / DS), r.n - 1)
        d = r.xy[k] - p
        alpha = float(wrap_angle(np.arctan2(d[1], d[0]) - h))
        ld = max(float(np.hypot(*d)), 1.0)
        delta = np.arctan(2.0 * EGO_LENGTH * np.sin(alpha) / ld)
        steer = float(np.clip(-delta / MAX_STEER, -1, 1))
        # longitudinal: free-road speed from the limit and the curvature ahead
        limit = w.town.lane_speed_limit[r.lane[w.k]]
        v0 = self.target_speed if self.target_speed is not None else 0.9 * limit
        ahead = slice(w.k, min(w.k + int(max(20.0, 2.5 * v) / DS), r.n))
        dh = np.abs(wrap_angle(np.diff(r.heading[ahead])))
        if len(dh):
            kappa = float(np.max(np.convolve(dh, np.ones(6) / 6, "valid")) / DS) if len(dh) >= 6 else float(dh.max() / DS)
            v0 = min(v0, np.sqrt(A_LAT / max(kappa, 1e-4)))
        hz = w.hazards()
        stop_line_m = self._stop_line_m(hz)
        # stop signs: front ~1.5 m short of the line, even where a stop in the queue behind served the sign
        gap = min(hz.vehicle_m - 1.0, hz.walker_m - 3.0, stop_line_m + IDM_S0 - 1.5)
        if hz.light_state in (RED, YELLOW):
            if hz.light_m >= 0.0:
                if hz.light_state == RED or hz.light_m > v * v / (2 * 6.0):  # stop if it still can
                    gap = min(gap, hz.light_m - 1.0)
            elif v < 1.0:
                gap = min(gap, 0.0)  # nose over the line but not yet crossed: hold
        yg = self._yield_gap(hz, stop_line_m)
        if yg is not None:
            gap = min(gap, yg)
        dv = v  # obstacles treated as standing (conservative)
        if np.isfinite(hz.vehicle_m) and gap >= hz.vehicle_m - 1.0 - 1e-6:
            dv = 0.0 if v < 0.5 else v * 0.5
        s_star = IDM_S0 + max(v * IDM_T + v * dv / (2 * np.sqrt(IDM_A * IDM_B)), 0.0)
        a = IDM_A * (1 - (v / max(v0, 0.1)) ** DELTA)
        if np.isfinite(gap):
            a -= IDM_A * (s_star / max(gap, 0.05)) ** 2
            if gap < 0.5:
                a = -ACC_BRAKE
        acc = a / ACC_THROTTLE if a >= 0 else a / ACC_BRAKE
        if a >= 0 and v < v0 and not gap < 10.0:
            acc += 0.05  # make up for rolling resistance
        return np.array([np.clip(acc, -1, 1), steer], np.float32)

    def _remember_stops(self, w):
        """Update the stop memory with the world's last step (the ego from where act() last saw it to where it is
        now): a full stop while a stop sign affects the ego (world.stopline_passage) with the front within
        STOP_AT_LINE_M of its line marks the line; crossing a line clears it. A new episode (another world, or
        its time gone back) starts an empty memory."""
        if w is not self._seen_world or w.time < self._seen_time:
            self._stopped_at_line = np.zeros(len(w.town.stopline_lane), bool)
        elif w.time > self._seen_time:
            passage = stopline_passage(w.town, self._seen_xy, w.ego.position, w.ego.heading)
            if passage is not None:
                if w.ego.speed < STOP_SPEED:
                    front = passage.after_m + 0.5 * EGO_LENGTH
                    self._stopped_at_line[passage.lines[passage.affecting(w.town) & (front > -STOP_AT_LINE_M)]] = True
                crossed = passage.crossed
                self._stopped_at_line[crossed[w.town.stopline_is_stop[crossed]]] = False
        self._seen_world, self._seen_time, self._seen_xy = w, w.time, w.ego.position.copy()

    def _stop_line_m(self, hz: Hazards) -> float:
        """Distance [m] to the next stop-sign line ahead it has not stopped at yet (inf: none)."""
        return next((d for line, d in hz.stop_lines if not self._stopped_at_line[line]), np.inf)

    def _yield_gap(self, hz: Hazards, stop_line_m: float):
        """Gap to the junction entry when a conflicting connector ahead is taken by an NPC."""
        w = self.world
        t, r = w.town, w.route
        end = min(w.k + int(YIELD_LOOK_M / DS), r.n)
        lanes = r.lane[w.k:end]
        conn = np.flatnonzero(t.lane_is_connector[lanes])
        if not len(conn):
            return None
        j = conn[0]
        c = t.connector_of_lane[lanes[j]]
        if w.ego_lane >= 0 and t.lane_is_connector[w.ego_lane]:
            return None  # already in the junction: clear it
        if np.any(t.conflict[c] & w.traffic.connectors_taken()):
            entry = float(r.s[w.k + j] - r.s[w.k] - 0.5 * EGO_LENGTH - 0.5)
            line = min(hz.light_m, stop_line_m)  # wait behind the stop line where there is one
            return min(entry, line - 0.5) if 0.0 <= line < entry + 0.5 else entry
        return None
