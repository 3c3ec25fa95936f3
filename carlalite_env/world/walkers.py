"""Walkers on sidewalks: they walk along the sidewalk network, turn corners, and cross at zebras (and now and
then mid-block) when the gap in traffic is long enough and, at signalised junctions, the cars' light is red."""
from __future__ import annotations

import numpy as np
from numba import njit

from .town import Town

WALK, WAIT = 0, 1
P_ZEBRA = 0.45  # chance to take a zebra when one starts at the walker's corner
P_JAYWALK = 0.08  # chance to take an unmarked crossing
GAP_S = 4.0  # [s] time gap walkers accept to the nearest approaching vehicle
RADIUS = 0.35  # [m] walker body radius for collisions
LOOK_EVERY = 5  # [steps] how often a waiting walker re-checks the traffic


def _packed(arrays, dtype):
    """Arrays of varying length as (start (n + 1,), values): values[start[i]:start[i + 1]] is arrays[i]."""
    start = np.cumsum([0] + [len(a) for a in arrays]).astype(np.int64)
    return start, (np.concatenate(arrays).astype(dtype) if len(arrays) else np.zeros(0, dtype))


@njit(cache=True, nogil=True)
def _occupied(seg, state, crossing_of_segment, cl_start, cl_lanes, cl_s):
    """(lanes, s) of every crossing point that a walker is on now, crossings in index order."""
    on = np.zeros(len(cl_start) - 1, np.bool_)
    for i in range(len(seg)):
        c = crossing_of_segment[seg[i]]
        if c >= 0 and state[i] == WALK:
            on[c] = True
    n = 0
    for c in range(len(on)):
        if on[c]:
            n += cl_start[c + 1] - cl_start[c]
    lanes, s = np.empty(n, np.int64), np.empty(n)
    m = 0
    for c in range(len(on)):
        if on[c]:
            for q in range(cl_start[c], cl_start[c + 1]):
                lanes[m], s[m] = cl_lanes[q], cl_s[q]
                m += 1
    return lanes, s


@njit(cache=True, nogil=True)
def _safe_to_cross(segs, crossing_of_segment, seg_mid, sig_start, sig_lanes, cl_start, cl_lanes, cl_s, light_state,
                   light_of_lane, ego_x, ego_y, ego_speed, tr_lane, tr_s, tr_v):
    """Per walker segment in segs (crossings): whether a waiting walker may start across now. Not until the
    cars' light of a signalised crossing is red, the ego is farther than max(15 m, GAP_S x its speed + 5 m) (NaN
    ego_x: no ego), and no NPC approaching a crossing point is within 8 m or GAP_S seconds of it (40 m at most)."""
    out = np.ones(len(segs), np.bool_)
    for w in range(len(segs)):
        sg = segs[w]
        c = crossing_of_segment[sg]
        for q in range(sig_start[c], sig_start[c + 1]):
            if light_state[light_of_lane[sig_lanes[q]]] != 2:
                out[w] = False
        if not out[w]:
            continue
        if not np.isnan(ego_x):
            dx, dy = ego_x - seg_mid[sg, 0], ego_y - seg_mid[sg, 1]
            if np.sqrt(dx * dx + dy * dy) < max(15.0, GAP_S * ego_speed + 5.0):
                out[w] = False
                continue
        for q in range(cl_start[c], cl_start[c + 1]):
            for j in range(len(tr_lane)):
                if tr_lane[j] == cl_lanes[q]:
                    d = cl_s[q] - tr_s[j]
                    if d > -3.0 and (d < 8.0 or d / max(tr_v[j], 0.5) < GAP_S) and d < 40.0:
                        out[w] = False
    return out


class Walkers:
    def __init__(self, town: Town):
        self.town = town
        self.n = 0
        t = town
        # the crossings' lanes, their arc lengths and signal lanes packed as arrays, for the compiled passes
        cr = t.crossings
        self._sig = _packed([c.signal_lanes for c in cr], np.int64)
        self._cl = (*_packed([c.lanes for c in cr], np.int64), _packed([c.s for c in cr], np.float64)[1])
        self._mid = np.array([t.walk.points(i)[len(t.walk.points(i)) // 2] for i in range(t.walk.count)]).reshape(-1, 2)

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
        return _occupied(self.seg, self.state, t.crossing_of_segment, *self._cl)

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
        safe = self._safe_to_cross(self.next_seg[waiting], traffic, light_state, ego_xy, ego_speed).tolist() \
            if len(waiting) else []
        for i, ok in zip(waiting.tolist(), safe):
            if ok or self.wait_s[i] > 90.0:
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

    def _safe_to_cross(self, segs, traffic, light_state, ego_xy, ego_speed=0.0):
        """Per crossing segment in segs: whether a walker waiting at it may start now (see _safe_to_cross)."""
        t = self.town
        ex, ey = (np.nan, np.nan) if ego_xy is None else (float(ego_xy[0]), float(ego_xy[1]))
        tl, ts, tv = (traffic.lane, traffic.s, traffic.v) if traffic.n else (np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
        return _safe_to_cross(np.asarray(segs, np.int64), t.crossing_of_segment, self._mid, *self._sig, *self._cl,
                              np.asarray(light_state, np.int64), t.light_of_lane, ex, ey, float(ego_speed), tl, ts, tv)
