"""Walkers on sidewalks: they walk along the sidewalk network, turn corners, and cross at zebras (and now and
then mid-block) when the gap in traffic is long enough and, at signalised junctions, the cars' light is red."""
from __future__ import annotations

import numpy as np

from .town import Town

WALK, WAIT = 0, 1
P_ZEBRA = 0.45  # chance to take a zebra when one starts at the walker's corner
P_JAYWALK = 0.08  # chance to take an unmarked crossing
GAP_S = 4.0  # [s] time gap walkers accept to the nearest approaching vehicle
RADIUS = 0.35  # [m] walker body radius for collisions
LOOK_EVERY = 5  # [steps] how often a waiting walker re-checks the traffic


class Walkers:
    def __init__(self, town: Town):
        self.town = town
        self.n = 0

    def reset(self, rng: np.random.Generator, n: int):
        t = self.town
        self.rng = rng
        side = np.flatnonzero(t.walk_kind == "sidewalk")
        self.n = n if len(side) else 0
        if self.n == 0:
            self.xy, self.heading = np.zeros((0, 2)), np.zeros(0)
            self.seg = np.zeros(0, np.int64)
            self.state = np.zeros(0, np.int64)
            return
        w = t.walk.length[side]
        self.seg = rng.choice(side, self.n, p=w / w.sum()).astype(np.int64)
        self.s = rng.uniform(0, 1, self.n) * t.walk.length[self.seg]
        self.dir = rng.choice([-1.0, 1.0], self.n)
        self.speed = rng.uniform(1.0, 1.6, self.n)
        self.state = np.full(self.n, WALK, np.int64)
        self.next_seg = np.full(self.n, -1, np.int64)
        self.next_dir = np.ones(self.n)
        self.wait_s = np.zeros(self.n)
        self.update_pose()

    def add_walker(self, segment: int, s: float, speed: float = 0.0, direction: float = 1.0) -> int:
        """Place one more walker on a walker segment (scenario set-up and tests). Returns its index."""
        if self.n == 0:
            self.seg, self.s, self.dir = np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
            self.speed, self.state = np.zeros(0), np.zeros(0, np.int64)
            self.next_seg, self.next_dir, self.wait_s = np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        self.seg = np.append(self.seg, segment)
        self.s = np.append(self.s, s)
        self.dir = np.append(self.dir, direction)
        self.speed = np.append(self.speed, speed)
        self.state = np.append(self.state, WALK)
        self.next_seg = np.append(self.next_seg, -1)
        self.next_dir = np.append(self.next_dir, 1.0)
        self.wait_s = np.append(self.wait_s, 0.0)
        self.n += 1
        self.update_pose()
        return self.n - 1

    def update_pose(self):
        xy, h = self.town.walk.interpolate(self.seg, self.s)
        self.xy, self.heading = xy, np.where(self.dir > 0, h, h + np.pi)

    def crossing_occupancy(self):
        """(lanes, s) of every crossing point that a walker is on now."""
        t = self.town
        if self.n == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        cr = t.crossing_of_segment[self.seg]
        on = np.unique(cr[(cr >= 0) & (self.state == WALK)])
        if not len(on):
            return np.zeros(0, np.int64), np.zeros(0)
        return (np.concatenate([t.crossings[c].lanes for c in on]),
                np.concatenate([t.crossings[c].s for c in on]))

    def step(self, dt, traffic, light_state, ego_xy, ego_speed=0.0):
        if self.n == 0:
            return
        t = self.town
        walking = self.state == WALK
        self.s = np.where(walking, self.s + self.dir * self.speed * dt, self.s)
        L = t.walk.length[self.seg]
        done = np.flatnonzero(walking & ((self.s >= L) | (self.s <= 0)))
        for i in done:
            self._at_vertex(i)
        waiting = np.flatnonzero(self.state == WAIT)
        self.wait_s[waiting] += dt
        self._tick = getattr(self, "_tick", 0) + 1
        if self._tick % LOOK_EVERY:
            waiting = waiting[:0]  # walkers look at the traffic every LOOK_EVERY steps (0.5 s)
        for i in waiting:
            if self._safe_to_cross(self.next_seg[i], traffic, light_state, ego_xy, ego_speed) or self.wait_s[i] > 90.0:
                if self.wait_s[i] > 90.0:  # a walker stuck at a kerb for 90 s turns back instead
                    self.dir[i] *= -1
                    self.state[i] = WALK
                    self.wait_s[i] = 0.0
                    continue
                self._enter(i, self.next_seg[i], self.next_dir[i])
        self.update_pose()

    def _at_vertex(self, i):
        t = self.town
        end_v = t.walk_ends[self.seg[i], 1 if self.dir[i] > 0 else 0]
        options = [(sg, d) for sg, d in t.walk_adjacent[end_v] if sg != self.seg[i]]
        if not options:
            self.dir[i] *= -1
            self.s[i] = np.clip(self.s[i], 0, t.walk.length[self.seg[i]])
            return
        kinds = np.array([t.walk_kind[sg] for sg, _ in options])
        w = np.where(kinds == "zebra", P_ZEBRA, np.where(kinds == "jaywalk", P_JAYWALK, 1.0))
        k = self.rng.choice(len(options), p=w / w.sum())
        sg, d = options[k]
        if t.crossing_of_segment[sg] >= 0:
            self.state[i] = WAIT
            self.next_seg[i], self.next_dir[i] = sg, d
            self.wait_s[i] = 0.0
            self.s[i] = np.clip(self.s[i], 0, t.walk.length[self.seg[i]])
        else:
            self._enter(i, sg, d)

    def _enter(self, i, sg, d):
        self.seg[i] = sg
        self.dir[i] = float(d)
        self.s[i] = 0.0 if d > 0 else self.town.walk.length[sg]
        self.state[i] = WALK

    def _safe_to_cross(self, sg, traffic, light_state, ego_xy, ego_speed=0.0):
        t = self.town
        cr = t.crossings[t.crossing_of_segment[sg]]
        if len(cr.signal_lanes) and np.any(light_state[t.light_of_lane[cr.signal_lanes]] != 2):
            return False  # wait for the cars' red
        mid = t.walk.points(sg)[len(t.walk.points(sg)) // 2]
        if ego_xy is not None and np.linalg.norm(ego_xy - mid) < max(15.0, GAP_S * ego_speed + 5.0):
            return False
        if traffic.n:
            for lane, s_c in zip(cr.lanes, cr.s):
                on = traffic.lane == lane
                if np.any(on):
                    d = s_c - traffic.s[on]
                    ahead = (d > -3.0) & ((d < 8.0) | (d / np.maximum(traffic.v[on], 0.5) < GAP_S))
                    if np.any(ahead & (d < 40.0)):
                        return False
        return True
