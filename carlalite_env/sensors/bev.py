"""Privileged bird's-eye view for the coach, Roach-style (docs/reference.md §3; zhejz/carla-roach birdview).

Ego-centred, heading up, ego `ego_from_bottom` px above the bottom edge; channel-first uint8 (15, S, S):
  0 road (drivable area) 255 | 1 route 255 | 2 lane markings: solid 255, broken 120
  3-6 vehicles at t, -0.5, -1.0, -1.5 s | 7-10 walkers at the same ages (drawn at 2x size, as Roach)
  11-14 traffic-light stop lines at the same ages: green 80, yellow 170, red 255; the stop sign that affects the
  ego is drawn as 255 (red) too, until a stop serves it: as Roach, only the Leaderboard's target sign (on the
  ego's route, its centre less than 20 m before the line: target_stop_sign), every lane of its approach.
Static layers are warped out of per-town rasters (one cv2.warpAffine each); agents are drawn as polygons.
"""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from ..world.markings import BROKEN, DASHES, road_markings
from ..world.town import Town
from ..world.world import EGO_LENGTH, STOP_LOOKAHEAD_M, Hazards

LIGHT_VALUE = {0: 80, 1: 170, 2: 255}
MARK_SOLID, MARK_BROKEN = 255, 120  # channel 2: centre and edge lines, broken lane lines
N_CHANNELS = 15
# The channel layout of the docstring, for code that reads the BEV (probes, loss weights, augmentations)
ROAD, ROUTE, MARKINGS = 0, 1, 2
VEHICLES, WALKERS, LIGHTS = slice(3, 7), slice(7, 11), slice(11, 15)  # ages t, -0.5, -1.0, -1.5 s each
HISTORY_STEPS_PER_S = 10  # the env runs at 10 Hz


@functools.lru_cache(maxsize=12)
def static_layers(town: Town, ppm: float):
    """Road and lane-marking rasters of a whole town at ppm, with their world origin (x0, y1); the markings are
    world.markings.road_markings with its defaults."""
    pts = np.concatenate(town.lane_pts)
    x0, y1 = pts[:, 0].min() - 50, pts[:, 1].max() + 50
    w = int((pts[:, 0].max() + 50 - x0) * ppm) + 1
    h = int((y1 - pts[:, 1].min() + 50) * ppm) + 1
    sh = 3

    def px(p):
        return (np.stack([(p[:, 0] - x0) * ppm, (y1 - p[:, 1]) * ppm], 1) * (1 << sh)).round().astype(np.int32)

    road = np.zeros((h, w), np.uint8)
    for p in town.lane_pts:
        cv2.polylines(road, [px(p)], False, 255, max(int(round(town.lane_width * ppm)) + 1, 1), cv2.LINE_8, sh)
    marks = np.zeros((h, w), np.uint8)
    for m in road_markings(town):  # one centre line at 0, edges on the edges, 3 m dashes with 3 m gaps
        val = MARK_BROKEN if m.kind == BROKEN else MARK_SOLID
        for piece in m.pieces(DASHES):
            cv2.polylines(marks, [px(piece)], False, val, 1, cv2.LINE_8, sh)
    return road, marks, (x0, y1)


def target_stop_sign(hazards: Hazards) -> int:
    """The stop sign the Leaderboard's RunningStopTest targets (-1: none): the ego's next unserved one on its
    route, once the ego's centre is less than STOP_LOOKAHEAD_M before its line (it affects the ego)."""
    if hazards.stop_sign >= 0 and hazards.stop_sign_m + 0.5 * EGO_LENGTH < STOP_LOOKAHEAD_M:
        return hazards.stop_sign
    return -1


@functools.lru_cache(maxsize=12)
def stopline_segments(town: Town) -> np.ndarray:
    """(N, 2, 2) world end points of every stop line, a lane wide across its lane."""
    hd = town.stopline_heading
    nrm = np.stack([np.sin(hd), -np.cos(hd)], 1) * (town.lane_width / 2)
    return np.stack([town.stopline_xy + nrm, town.stopline_xy - nrm], 1)


def _corners(xy, heading, length, width):
    """(N * 4, 2) corners of boxes as town.box_corners (counter-clockwise from front-left), as complex numbers:
    one rotation for all."""
    c = np.ascontiguousarray(xy).view(np.complex128) + np.exp(1j * heading)[:, None] * (
        length[:, None] * _SX + 1j * (width[:, None] * _SY))
    return c.view(np.float64).reshape(-1, 2)


_SX = np.array([0.5, -0.5, -0.5, 0.5])
_SY = np.array([0.5, 0.5, -0.5, -0.5])


class BevSensor:
    """observe(world) -> (15, S, S) uint8 (see the module doc). Each step records what moves as world-frame points
    (box corners, stop-line ends); observe maps the points of all history slots and the route to pixels in one
    call, and reuses the static layers (road, route, markings) while the ego has not moved."""

    def __init__(self, cfg: dict):
        self.size = int(cfg["size"])
        self.ppm = float(cfg["pixels_per_m"])
        self.ego_row = self.size - int(cfg["ego_from_bottom"])
        self.ages = [int(round(a * HISTORY_STEPS_PER_S)) for a in cfg["history_s"]]
        if len(self.ages) != 4:
            raise ValueError("bev.history_s must have 4 ages (Roach: 0, 0.5, 1.0, 1.5 s)")
        self.keep = max(self.ages) + 1
        self.reach = np.hypot(self.size, self.size) / self.ppm  # [m] beyond this nothing is drawn
        self._static_key, self._static = None, None

    def reset(self, world, *, seed: int | None = None, weather: str | None = None):
        """A new episode in world. seed and weather are the sensors' common reset arguments; the privileged BEV
        uses neither (no randomness, no weather)."""
        # per step: world points (P, 2) and what they are [(channel offset 0 vehicles 1 walkers 2 lines, value,
        # first point, end point, points per shape)]
        self.history = []
        self._record(world)

    def after_step(self, world):
        self._record(world)

    def _record(self, w):
        p = w.ego.position
        tr, wk, t = w.traffic, w.walkers, w.town
        r2 = (self.reach + 6) ** 2
        parts, layout, n = [], [], 0
        if tr.n:
            m = np.flatnonzero(np.sum((tr.xy - p) ** 2, 1) < r2)
            if len(m):
                parts.append(_corners(tr.xy[m], tr.heading[m], tr.length[m], tr.width[m]))
                layout.append((0, 255, n, n + 4 * len(m), 4))
                n += 4 * len(m)
        if wk.n:  # walkers at 2x size, as Roach, so that they survive the coarse grid
            m = np.flatnonzero(np.sum((wk.xy - p) ** 2, 1) < r2)
            if len(m):
                two = np.full(len(m), 2.0)
                parts.append(_corners(wk.xy[m], wk.heading[m], two, two))
                layout.append((1, 255, n, n + 4 * len(m), 4))
                n += 4 * len(m)
        if len(t.stopline_lane):
            by_value = {}
            # the Leaderboard's target sign only: not the cross traffic's, nor one too far ahead to affect the ego
            target = target_stop_sign(w.hazards())
            for j in np.flatnonzero(np.sum((t.stopline_xy - p) ** 2, 1) < r2).tolist():
                if t.stopline_is_stop[j]:
                    if t.stopline_sign[j] == target:
                        by_value.setdefault(255, []).append(j)
                else:
                    by_value.setdefault(LIGHT_VALUE[w.lights.lane_state(t.stopline_lane[j])], []).append(j)
            segs = stopline_segments(t)
            for val in sorted(by_value):  # one call per light colour, brighter drawn last
                js = by_value[val]
                parts.append(segs[js].reshape(-1, 2))
                layout.append((2, val, n, n + 2 * len(js), 2))
                n += 2 * len(js)
        pts = np.concatenate(parts) if len(parts) > 1 else (parts[0] if parts else np.zeros((0, 2)))
        self.history.append((pts, layout))
        if len(self.history) > self.keep:
            self.history.pop(0)

    def _affine_terms(self, w):
        """World -> BEV pixel transform as plain floats (a00, a01, a10, a11, b0, b1): col = a00 x + a01 y + b0,
        row = a10 x + a11 y + b1; forward is up, left is left."""
        ex, ey = (float(v) for v in w.ego.position)
        h = float(w.ego.heading)
        c, s = math.cos(h), math.sin(h)
        ppm, cx, ry = self.ppm, self.size / 2.0, float(self.ego_row)
        # col = cx + ppm * (lateral to the right), row = ry - ppm * forward
        a00, a01, a10, a11 = ppm * s, -ppm * c, -ppm * c, -ppm * s
        return a00, a01, a10, a11, cx - (a00 * ex + a01 * ey), ry - (a10 * ex + a11 * ey)

    def _affine(self, w):
        a00, a01, a10, a11, b0, b1 = self._affine_terms(w)
        return np.array([[a00, a01], [a10, a11]]), np.array([b0, b1])

    def observe(self, world) -> np.ndarray:
        w = world
        t = w.town
        S = self.size
        out = np.zeros((N_CHANNELS, S, S), np.uint8)
        a00, a01, a10, a11, b0, b1 = self._affine_terms(w)
        sh = 2
        q = float(1 << sh)
        T = np.array([[a00 * q, a10 * q], [a01 * q, a11 * q]])  # world points @ T + t -> pixels, sh fractional bits
        r = w.route
        lo, hi = max(w.k - 20, 0), min(w.k + int(self.reach / 0.5) + 10, r.n)
        hi = max(hi, lo)
        n = len(self.history)
        steps = [self.history[max(n - 1 - age, 0)] for age in self.ages]
        px = np.concatenate([r.xy[lo:hi]] + [p for p, _ in steps]) @ T
        px += (b0 * q, b1 * q)
        px = np.rint(px, out=px).astype(np.int32)
        key = (id(t), id(r), a00, a01, b0, b1, lo, hi)
        if key == self._static_key:  # the ego has not moved: road, route and markings as last time
            out[:3] = self._static
        else:
            road, marks, (x0, y1) = static_layers(t, self.ppm)
            # town raster px (u, v) -> world (x0 + u/ppm, y1 - v/ppm) -> BEV
            k = 1 / self.ppm
            M = np.array([[a00 * k, -a01 * k, a00 * x0 + a01 * y1 + b0], [a10 * k, -a11 * k, a10 * x0 + a11 * y1 + b1]])
            cv2.warpAffine(road, M, (S, S), dst=out[0], flags=cv2.INTER_NEAREST)
            cv2.warpAffine(marks, M, (S, S), dst=out[2], flags=cv2.INTER_NEAREST)
            if hi - lo >= 2:
                cv2.polylines(out[1], [px[:hi - lo]], False, 255, max(int(round(2.0 * self.ppm)), 1), cv2.LINE_8, sh)
            self._static_key, self._static, self._static_refs = key, out[:3].copy(), (t, r)  # refs: ids stay unique
        base = hi - lo
        line_px = max(int(round(1.0 * self.ppm)), 1)
        for slot, (pts, layout) in enumerate(steps):
            for ch, val, a, e, k in layout:
                shapes = px[base + a:base + e].reshape(-1, k, 2)
                if ch < 2:
                    cv2.fillPoly(out[3 + 4 * ch + slot], shapes, 255, cv2.LINE_8, sh)
                else:
                    cv2.polylines(out[11 + slot], shapes, False, val, line_px, cv2.LINE_8, sh)
            base += len(pts)
        return out

    def pixel_of(self, world, xy) -> np.ndarray:
        """BEV (col, row) of world points; tests and pictures use it."""
        A, b = self._affine(world)
        return np.asarray(xy, float) @ A.T + b
