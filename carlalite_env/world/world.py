"""The simulated world of one episode: a town, a route, the ego car, NPC traffic, walkers and lights, and the
Leaderboard's infraction checks. The env (carlalite_env/env.py) wraps this with sensors and spaces.

Ego: highway-env's kinematic bicycle model (highway_env.vehicle.kinematics.Vehicle) stepped at DT.
Action (acc, steer) in [-1, 1]^2 as Roach: acc >= 0 is throttle, ACC_THROTTLE * acc [m/s2]; acc < 0 brakes,
ACC_BRAKE * acc [m/s2]; rolling and air drag slow a coasting car. steer > 0 turns right (CARLA's sign);
front-wheel angle = -steer * MAX_STEER [rad] in this counter-clockwise frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.kinematics import Vehicle
from numba import njit

from ..metrics import (BLOCKED_S, BLOCKED_SPEED, ROUTE_DEVIATION_M, TIMEOUT_EXTRA_S, TIMEOUT_S_PER_M,
                       LeaderboardStatistics)
from .collision import box, ego_contacts, npc_junction_contacts, within
from .geometry import wrap_angle
from .lights import RED, TrafficLights
from .routes import Route
from .town import RASTER_RES, Town
from .traffic import Traffic
from .walkers import RADIUS as WALKER_RADIUS
from .walkers import Walkers

DT = 0.1  # [s] control period (10 Hz, as Roach and the Leaderboard agents)
ACC_THROTTLE = 3.0  # [m/s2] at full throttle
ACC_BRAKE = 8.0  # [m/s2] at full brake
DRAG_CONST, DRAG_QUAD = 0.15, 0.0012  # [m/s2], [1/m]: rolling resistance and air drag
MAX_STEER = np.pi / 3  # [rad] front-wheel angle at |steer| = 1 (highway-env ControlledVehicle.MAX_STEERING_ANGLE)
EGO_LENGTH, EGO_WIDTH = Vehicle.LENGTH, Vehicle.WIDTH  # [m]
STOP_SPEED = 0.1  # [m/s] a stop at a stop sign counts below this (Leaderboard RunningStopTest)
# Leaderboard 1.0 RunningStopTest (scenario_runner atomic_criteria): a stop sign affects the ego once its location
# or one of its next 20 waypoints, 1 m apart, lies in the sign's trigger volume at the line; any stop below
# STOP_SPEED while affected completes it. So a stop counts with the centre anywhere up to 20 m before the line.
STOP_LOOKAHEAD_M = 20.0  # [m] multi_step 20 x WAYPOINT_STEP 1 m


@dataclass(frozen=True)
class Hazards:
    """What lies ahead of the ego on its route (World.hazards): distances along the route [m] from the ego's front
    bumper (a vehicle's rear, a walker's centre, a stop line), inf where there is none within reach. World facts
    only: each consumer (the reward, the autopilot, the BEV) derives its own quantities from them."""

    vehicle_m: float  # the nearest NPC vehicle on the path ahead
    walker_m: float  # the nearest walker on the path ahead
    light_m: float  # the next traffic-light stop line the route crosses
    light_state: int  # that light's state (lights.GREEN, YELLOW, RED); -1: no light within reach
    stop_sign_m: float  # the next stop-sign line whose sign a stop has not served yet (Leaderboard RunningStopTest)
    stop_sign: int  # that line's sign (town.stopline_sign, one per approach); -1: none within reach
    stop_lines: tuple[tuple[int, float], ...]  # (stop line, distance [m]): every stop-sign line in reach, served or not


@dataclass(frozen=True)
class StopLinePassage:
    """The ego against the stop lines near it over one step (stopline_passage): the town's line indices and, per
    line, the ego centre's signed distance past it [m] (< 0: short of it) before and after the step."""

    lines: np.ndarray  # (N,) int64 stop lines within STOP_LOOKAHEAD_M + 2 m of the ego
    before_m: np.ndarray  # (N,) before the step
    after_m: np.ndarray  # (N,) after the step
    facing: np.ndarray  # (N,) bool: the ego is within the line's lane and faces its way

    @property
    def crossed(self) -> np.ndarray:
        """The lines the ego's centre crossed in this step (Leaderboard RunningRedLightTest, RunningStopTest)."""
        return self.lines[(self.before_m < 0) & (self.after_m >= 0) & self.facing]

    def affecting(self, town: Town) -> np.ndarray:
        """Mask of the stop-sign lines whose sign affects the ego: centre less than STOP_LOOKAHEAD_M before the line."""
        a1 = self.after_m
        return self.facing & (a1 > -STOP_LOOKAHEAD_M) & (a1 < 0.0) & town.stopline_is_stop[self.lines]


def stopline_passage(town: Town, p0, p1, heading: float) -> StopLinePassage | None:
    """The ego's passage from p0 to p1 (its centre before and after a step; heading after it) against the town's
    stop lines near p1; None where there is none. The world counts infractions from it, a driver may keep its own
    memory from it (agents/autopilot.py)."""
    if not len(town.stopline_lane):
        return None
    near = within(town.stopline_xy, float(p1[0]), float(p1[1]), STOP_LOOKAHEAD_M + 2.0)
    if not len(near):
        return None
    xy, hd = town.stopline_xy[near], town.stopline_heading[near]
    d = np.stack([np.cos(hd), np.sin(hd)], 1)
    a0 = np.sum((p0 - xy) * d, 1)
    a1 = np.sum((p1 - xy) * d, 1)
    lat = np.abs((p1 - xy)[:, 0] * d[:, 1] - (p1 - xy)[:, 1] * d[:, 0])
    inside = lat < town.lane_width / 2 + 0.3
    heading_ok = np.abs(wrap_angle(heading - hd)) < np.pi / 2
    return StopLinePassage(lines=near, before_m=a0, after_m=a1, facing=inside & heading_ok)


@njit(cache=True, nogil=True)
def _nearest_on_path(xy, p, fwd, path, path_s, reach, half, max_m):
    """Distance along the path ahead [m] to the nearest agent on it (within reach [m] of a path point past the
    first, its half length `half` off), less half the ego's length; inf if none. Agents beyond max_m + 3 or more
    than 3 m behind are skipped. (One compiled loop: the (agents x path points) numpy version cost ~10x.)"""
    best = np.inf
    for i in range(len(xy)):
        dx, dy = xy[i, 0] - p[0], xy[i, 1] - p[1]
        if not (dx * dx + dy * dy < (max_m + 3) ** 2 and dx * fwd[0] + dy * fwd[1] > -3.0):
            continue
        jb, db = 0, np.inf
        for j in range(len(path)):
            ex, ey = xy[i, 0] - path[j, 0], xy[i, 1] - path[j, 1]
            d = ex * ex + ey * ey
            if d < db:
                jb, db = j, d
        if db < reach * reach and jb > 0:
            best = min(best, path_s[jb] - half[i])
    return best - 0.5 * EGO_LENGTH if best < np.inf else np.inf


class World:
    def __init__(self, town: Town):
        self.town = town
        self.traffic = Traffic(town)
        self.walkers = Walkers(town)
        self.lights = TrafficLights(town)

    # ------------------------------------------------------------------ reset
    def reset(self, route: Route, rng: np.random.Generator, n_vehicles: int, n_walkers: int,
              blocked_s: float = BLOCKED_S):
        self.route = route
        self.rng = rng
        self.time = 0.0
        self.blocked_limit = blocked_s
        x, y = route.xy[0]
        self.ego = Vehicle(None, np.array([x, y], float), float(route.heading[0]), 0.0)
        self.last_action = np.zeros(2)
        self.k = 0  # nearest route point
        self.k_max = 0
        self.stats = LeaderboardStatistics(route.length)
        self.timeout_s = TIMEOUT_S_PER_M * route.length + TIMEOUT_EXTRA_S
        self.still_steps = 0  # consecutive steps below BLOCKED_SPEED
        self.done_reason = None
        self.lights.reset(rng)
        self.traffic.reset(rng, n_vehicles, ego_xy=self.ego.position)
        self.walkers.reset(rng, n_walkers)
        self._contact_vehicle, self._contact_walker, self._contact_static = set(), set(), False
        self._npc_contacts: set = set()
        self.npc_collisions = 0
        # per stop sign (approach): no longer affects the ego, because a stop served it or the ego has crossed its
        # line (Leaderboard RunningStopTest drops its target sign then; Roach's BEV draws only the target sign)
        self.sign_done = np.zeros(self.town.n_stop_signs, bool)
        self._passed_sign: dict[int, int] = {}  # sign -> the line crossed; re-armed once the ego is away from it
        self._route_stoplines()
        self.ego_lane, self.ego_s = int(route.lane[0]), float(route.lane_s[0])
        self.events: list[str] = []
        self._hazards_key = None
        self._localise(0.0)
        return self

    def _route_stoplines(self):
        """Route point index of every stop line (lights and stop signs) the route passes."""
        t, r = self.town, self.route
        idx, sl = [], []
        for j, lane in enumerate(t.stopline_lane):
            pts = np.flatnonzero(r.lane == lane)
            if len(pts):
                k = pts[np.argmin(np.abs(r.lane_s[pts] - t.lane_stop_s[lane]))]
                if abs(r.lane_s[k] - t.lane_stop_s[lane]) < 1.0:  # the route reaches this line
                    idx.append(k), sl.append(j)
        order = np.argsort(idx)
        self.route_stop_k = np.array(idx, np.int64)[order]
        self.route_stop_line = np.array(sl, np.int64)[order]

    # ------------------------------------------------------------------- step
    def step(self, action: np.ndarray):
        """Advance the world by DT. action: (acc, steer) already validated and clipped to [-1, 1]."""
        acc, steer = float(action[0]), float(action[1])
        v = self.ego.speed
        a = ACC_THROTTLE * acc if acc >= 0 else ACC_BRAKE * acc
        if v > 0:
            a -= DRAG_CONST + DRAG_QUAD * v * v
        a = max(a, -v / DT)  # brakes stop the car, they do not reverse it
        self.ego.action = {"acceleration": a, "steering": -steer * MAX_STEER}
        p0 = self.ego.position.copy()
        self.ego.step(DT)
        self.ego.speed = max(self.ego.speed, 0.0)
        self._hazards_key = None
        self.ego.heading = float(wrap_angle(self.ego.heading))
        self.last_action = np.array([acc, steer])
        self.time += DT
        self.events = []

        light_state = self.lights.update(self.time)
        self._localise(float(np.linalg.norm(self.ego.position - p0)))
        bl, bs = self.walkers.crossing_occupancy()
        ego_c = self._ego_connector()
        self.traffic.step(DT, light_state, bl, bs, ego=dict(lane=self.ego_lane, s=self.ego_s, v=self.ego.speed,
                                                            length=EGO_LENGTH, connector=ego_c,
                                                            xy=self.ego.position))
        self.walkers.step(DT, self.traffic, light_state, self.ego.position, self.ego.speed)
        self._check_collisions()
        self._check_stoplines(p0, light_state)
        self._check_npc_collisions()
        self._check_route_end()
        return self.events

    # ------------------------------------------------------------ localising
    def _localise(self, moved: float):
        r, t = self.route, self.town
        p = self.ego.position
        lo, hi = max(self.k - 8, 0), min(self.k + 40, r.n)
        d2 = np.sum((r.xy[lo:hi] - p) ** 2, axis=1)
        j = int(np.argmin(d2))
        self.k = lo + j
        self.route_dist = float(np.sqrt(d2[j]))
        if self.route_dist < 5.0:  # progress counts only while on the route (Leaderboard RouteCompletionTest)
            self.k_max = max(self.k_max, self.k)
        self.stats.progress_m = float(r.s[self.k_max])
        self.stats.distance_m += moved
        h = r.heading[self.k]
        d = p - r.xy[self.k]
        self.lateral_offset = float(d[0] * np.sin(h) - d[1] * np.cos(h))  # > 0: right of the route
        self.heading_error = float(wrap_angle(self.ego.heading - h))
        # the lane the ego is on, for NPCs to follow and yield to it
        if self.route_dist < 1.8 and abs(self.heading_error) < 0.8:
            self.ego_lane, self.ego_s = int(r.lane[self.k]), float(r.lane_s[self.k])
            on_lane = True
        else:
            li = int(t.lookup(t.raster_lane, p)) - 1
            on_lane = False
            self.ego_lane, self.ego_s = -1, 0.0
            if li >= 0:
                j, _ = t.polylines.project(li, p)
                if abs(wrap_angle(self.ego.heading - t.polylines.heading[t.polylines.start[li] + j])) < np.pi / 2:
                    self.ego_lane, self.ego_s, on_lane = li, j * 0.5, True
            elif t.lookup(t.raster_drivable, p):
                on_lane = True  # inside a junction
        if not on_lane:  # sidewalk, verge or the opposite lane: Leaderboard OutsideRouteLanesTest
            self.stats.off_lane_m += moved
        self.on_lane = on_lane

    def _ego_connector(self) -> int:
        """The junction connector the ego occupies, or is about to enter (NPCs treat it as taken).

        A driver close to a junction entry has committed to it: NPCs must not be cleared into conflicting
        paths then, or both enter at once."""
        t, r = self.town, self.route
        if self.ego_lane >= 0 and t.lane_is_connector[self.ego_lane]:
            return int(t.connector_of_lane[self.ego_lane])
        if self.route_dist > 2.0:
            return -1
        v = self.ego.speed
        reach = max(6.0, v * v / 6.0 + 3.0)
        end = min(self.k + int(reach / 0.5), r.n)
        ahead = np.flatnonzero(t.lane_is_connector[r.lane[self.k:end]])
        return int(t.connector_of_lane[r.lane[self.k + ahead[0]]]) if len(ahead) and v > 0.3 else -1

    # -------------------------------------------------------- infractions
    def ego_corners(self):
        """(4, 2) corners of the ego box, as town.box_corners (compiled: its numpy version costs ~10x for one box)."""
        return box(float(self.ego.position[0]), float(self.ego.position[1]), float(self.ego.heading), EGO_LENGTH, EGO_WIDTH)

    def _check_collisions(self):
        t, tr, wk = self.town, self.traffic, self.walkers
        p, h = self.ego.position, self.ego.heading
        corners = self.ego_corners()
        hv, hw, hit_s = ego_contacts(corners, p[0], p[1], h, EGO_LENGTH, EGO_WIDTH, tr.xy, tr.heading, tr.length,
                                     tr.width, wk.xy, WALKER_RADIUS, t.raster_static, t.raster_origin[0],
                                     t.raster_origin[1], 1 / RASTER_RES)
        hit_v = set(hv.tolist())
        for i in hit_v - self._contact_vehicle:
            self.stats.add("collisions_vehicle", self.time, actor=int(i))
            self.events.append("collisions_vehicle")
            tr.v[i] = 0.0
            self.ego.speed = 0.0
        self._contact_vehicle = hit_v
        hit_w = set(hw.tolist())
        for i in hit_w - self._contact_walker:
            self.stats.add("collisions_pedestrian", self.time, actor=int(i))
            self.events.append("collisions_pedestrian")
            self.ego.speed = 0.0
        self._contact_walker = hit_w
        hit_s = bool(hit_s)
        if hit_s and not self._contact_static:
            self.stats.add("collisions_layout", self.time)
            self.events.append("collisions_layout")
            self.ego.speed = 0.0
        self._contact_static = hit_s

    def _check_stoplines(self, p0, light_state):
        """Red lights and stop signs: crossing a stop line (Leaderboard RunningRedLightTest, RunningStopTest)."""
        t = self.town
        if not len(t.stopline_lane):
            return
        p1 = self.ego.position
        for sign, line in list(self._passed_sign.items()):  # a later visit to the same approach must stop again
            if np.hypot(*(t.stopline_xy[line] - p1)) > STOP_LOOKAHEAD_M + 2.0:
                self.sign_done[sign] = False
                del self._passed_sign[sign]
        passage = stopline_passage(t, p0, p1, self.ego.heading)
        if passage is None:
            return
        # a full stop while the stop sign affects the ego: centre less than STOP_LOOKAHEAD_M before its line
        zone = passage.affecting(t)
        if self.ego.speed < STOP_SPEED and zone.any():  # serves the sign: every lane line of its approach
            self.sign_done[t.stopline_sign[passage.lines[zone]]] = True
        for j in passage.crossed:
            lane = t.stopline_lane[j]
            if t.stopline_is_stop[j]:
                if not self.sign_done[t.stopline_sign[j]]:
                    self.stats.add("stop_infraction", self.time, lane=t.lanes[lane].id)
                    self.events.append("stop_infraction")
                # behind the ego now: not drawn in the BEV (else a car that stops in the junction sees a red line
                # under itself and waits for ever) until the ego has left it
                self.sign_done[t.stopline_sign[j]] = True
                self._passed_sign[int(t.stopline_sign[j])] = int(j)
            else:
                k = t.light_of_lane[lane]
                if k >= 0 and light_state[k] == RED:
                    self.stats.add("red_light", self.time, lane=t.lanes[lane].id)
                    self.events.append("red_light")

    def _check_npc_collisions(self):
        """NPC-NPC contacts (a sanity check of the traffic model): in junctions pairwise, elsewhere rear-ends."""
        tr, t = self.traffic, self.town
        if tr.n < 2:
            return
        on_conn = t.lane_is_connector[tr.lane]
        near_end = on_conn | (tr.s < 6.0) | (t.lane_length[tr.lane] - tr.s < 6.0)
        pairs = set(map(tuple, npc_junction_contacts(tr.xy, tr.heading, tr.length, tr.width, on_conn,
                                                     near_end).tolist()))
        pairs |= tr.rear_end_pairs
        self.npc_collisions += len(pairs - self._npc_contacts)
        self._npc_contacts = pairs

    def _check_route_end(self):
        r = self.route
        if self.k_max >= r.n - 3 and self.route_dist < 5.0:
            self.stats.completed = True
            self.done_reason = "completed"
            return
        if self.route_dist > ROUTE_DEVIATION_M:
            self.stats.add("route_dev", self.time)
            self.done_reason = "route_dev"
            return
        self.still_steps = self.still_steps + 1 if self.ego.speed < BLOCKED_SPEED else 0
        if self.still_steps >= round(self.blocked_limit / DT):
            self.stats.add("vehicle_blocked", self.time)
            self.done_reason = "vehicle_blocked"
            return
        if self.time >= self.timeout_s:
            self.stats.add("route_timeout", self.time)
            self.done_reason = "route_timeout"

    # ---------------------------------------------------------- for sensors
    def hazards(self, max_m: float = 50.0) -> Hazards:
        """What lies ahead of the ego on its route within max_m [m] (Hazards): what a driver slows for (Roach's
        desired-speed inputs). Computed once per step (the env's reward, its info and a privileged driver all ask
        for it); the cache holds while the world's time and max_m stay."""
        key = (self.time, max_m)
        if self._hazards_key != key:
            self._hazards_cache, self._hazards_key = self._compute_hazards(max_m), key
        return self._hazards_cache

    def _compute_hazards(self, max_m) -> Hazards:
        p = self.ego.position
        vehicle_m = walker_m = light_m = stop_sign_m = np.inf
        light_state = stop_sign = -1
        stop_lines = []
        r = self.route
        path = r.xy[self.k:self.k + int(max_m / 0.5):2]  # every metre of the path ahead
        path_s = r.s[self.k:self.k + int(max_m / 0.5):2] - r.s[self.k]
        fwd = np.array([np.cos(self.ego.heading), np.sin(self.ego.heading)])
        tr, wk = self.traffic, self.walkers
        if tr.n:
            vehicle_m = _nearest_on_path(tr.xy, p, fwd, path, path_s, 1.9, 0.5 * tr.length, max_m)
        if wk.n:
            walker_m = _nearest_on_path(wk.xy, p, fwd, path, path_s, 2.2, np.zeros(wk.n), max_m)
        ahead = np.flatnonzero(self.route_stop_k > self.k - 2)
        for j in ahead:
            dist = r.s[self.route_stop_k[j]] - r.s[self.k] - 0.5 * EGO_LENGTH
            if dist > max_m:
                break
            line = self.route_stop_line[j]
            lane = self.town.stopline_lane[line]
            if dist < -0.5 * EGO_LENGTH:
                continue  # the centre is past this line already (the Leaderboard tests the centre)
            if self.town.stopline_is_stop[line]:
                stop_lines.append((int(line), float(dist)))
                if not self.sign_done[self.town.stopline_sign[line]] and stop_sign < 0:
                    stop_sign_m, stop_sign = float(dist), int(self.town.stopline_sign[line])
            elif light_state < 0:
                light_m, light_state = float(dist), int(self.lights.lane_state(lane))
        return Hazards(vehicle_m=float(vehicle_m), walker_m=float(walker_m), light_m=light_m, light_state=light_state,
                       stop_sign_m=stop_sign_m, stop_sign=stop_sign, stop_lines=tuple(stop_lines))

    @property
    def stop_done(self) -> np.ndarray:
        """Per stop line: has its stop sign been served or its line crossed (the line's approach shares one sign)."""
        return self.sign_done[self.town.stopline_sign]

    @property
    def in_junction(self) -> bool:
        return bool(self.town.lane_is_connector[self.route.lane[self.k]])

    @property
    def command(self) -> int:
        return int(self.route.command[self.k])

    @property
    def done(self) -> bool:
        return self.done_reason is not None
