"""Privileged bird's-eye view for the coach, Roach-style (REFERENCE.md s3; zhejz/carla-roach birdview).

Ego-centred, heading up, ego `ego_from_bottom` px above the bottom edge; channel-first uint8 (15, S, S):
  0 road (drivable area) 255 | 1 route 255 | 2 lane markings: solid 255, broken 120
  3-6 vehicles at t, -0.5, -1.0, -1.5 s | 7-10 walkers at the same ages (drawn at 2x size, as Roach)
  11-14 traffic-light stop lines at the same ages: green 80, yellow 170, red 255; a stop sign the ego has not
  yet stopped for is drawn as 255 (red) too.
Static layers are warped out of per-town rasters (one cv2.warpAffine each); agents are drawn as polygons.
"""
from __future__ import annotations

import functools

import cv2
import numpy as np

from ..world.geometry import offset
from ..world.town import Town, box_corners

LIGHT_VALUE = {0: 80, 1: 170, 2: 255}
N_CHANNELS = 15
HISTORY_STEPS_PER_S = 10  # the env runs at 10 Hz


@functools.lru_cache(maxsize=12)
def static_layers(town: Town, ppm: float):
    """Road and lane-marking rasters of a whole town at ppm, with their world origin (x0, y1)."""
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
    for ri, r in enumerate(town.roads):
        c = town.road_center[ri]
        nf, nb = r["lanes"]
        lw = town.lane_width
        if nb == 0:
            solid = [-nf * lw / 2, nf * lw / 2]
            broken = [(k - nf / 2) * lw for k in range(1, nf)]
        else:
            solid = [0.0, nf * lw, -nb * lw]
            broken = [k * lw for k in range(1, nf)] + [-k * lw for k in range(1, nb)]
        for lat in solid:
            cv2.polylines(marks, [px(offset(c, lat))], False, 255, 1, cv2.LINE_8, sh)
        for lat in broken:
            q = px(offset(c, lat))
            for k in range(0, len(q) - 1, 12):  # 3 m dash, 3 m gap at 0.5 m spacing
                cv2.polylines(marks, [q[k:k + 7]], False, 120, 1, cv2.LINE_8, sh)
    return road, marks, (x0, y1)


class BevSensor:
    def __init__(self, cfg: dict):
        self.size = int(cfg["size"])
        self.ppm = float(cfg["pixels_per_m"])
        self.ego_row = self.size - int(cfg["ego_from_bottom"])
        self.ages = [int(round(a * HISTORY_STEPS_PER_S)) for a in cfg["history_s"]]
        if len(self.ages) != 4:
            raise ValueError("bev.history_s must have 4 ages (Roach: 0, 0.5, 1.0, 1.5 s)")
        self.keep = max(self.ages) + 1
        self.reach = np.hypot(self.size, self.size) / self.ppm  # [m] beyond this nothing is drawn

    def reset(self, env):
        self.history = []  # per step: (vehicle boxes, walker boxes, light lines) in world frame
        self._record(env.world)

    def after_step(self, env):
        self._record(env.world)

    def _record(self, w):
        p = w.ego.position
        tr, wk, t = w.traffic, w.walkers, w.town
        r2 = (self.reach + 6) ** 2
        veh = tr.boxes()[np.sum((tr.xy - p) ** 2, 1) < r2] if tr.n else np.zeros((0, 5))
        if wk.n:
            m = np.sum((wk.xy - p) ** 2, 1) < r2
            walk = np.column_stack([wk.xy[m], wk.heading[m], np.full(m.sum(), 1.0), np.full(m.sum(), 1.0)])
        else:
            walk = np.zeros((0, 5))
        lines = []
        if len(t.stopline_lane):
            m = np.flatnonzero(np.sum((t.stopline_xy - p) ** 2, 1) < r2)
            for j in m:
                lane = t.stopline_lane[j]
                if t.stopline_is_stop[j]:
                    if not w.stop_done[j]:
                        lines.append((j, 255))
                else:
                    lines.append((j, LIGHT_VALUE[w.lights.lane_state(lane)]))
        self.history.append((veh, walk, lines))
        if len(self.history) > self.keep:
            self.history.pop(0)

    def _affine(self, w):
        """World -> BEV pixel transform: forward is up, left is left."""
        ex, ey = w.ego.position
        h = w.ego.heading
        c, s = np.cos(h), np.sin(h)
        ppm, cx, ry = self.ppm, self.size / 2.0, float(self.ego_row)
        # col = cx + ppm * (lateral to the right), row = ry - ppm * forward
        A = np.array([[ppm * s, -ppm * c], [-ppm * c, -ppm * s]])
        b = np.array([cx, ry]) - A @ np.array([ex, ey])
        return A, b

    def observe(self, env) -> np.ndarray:
        w = env.world
        t = w.town
        S = self.size
        out = np.zeros((N_CHANNELS, S, S), np.uint8)
        A, b = self._affine(w)
        road, marks, (x0, y1) = static_layers(t, self.ppm)
        # town raster px (u, v) -> world (x0 + u/ppm, y1 - v/ppm) -> BEV
        M = np.column_stack([A @ np.array([1 / self.ppm, 0.0]), A @ np.array([0.0, -1 / self.ppm]),
                             A @ np.array([x0, y1]) + b])
        out[0] = cv2.warpAffine(road, M, (S, S), flags=cv2.INTER_NEAREST)
        out[2] = cv2.warpAffine(marks, M, (S, S), flags=cv2.INTER_NEAREST)
        sh = 2
        scale = float(1 << sh)

        def to_px(xy):
            return ((xy @ A.T + b) * scale).round().astype(np.int32)

        r = w.route
        lo, hi = max(w.k - 20, 0), min(w.k + int(self.reach / 0.5) + 10, r.n)
        if hi - lo >= 2:
            cv2.polylines(out[1], [to_px(r.xy[lo:hi])], False, 255, max(int(round(2.0 * self.ppm)), 1), cv2.LINE_8, sh)
        n = len(self.history)
        for slot, age in enumerate(self.ages):
            veh, walk, lines = self.history[max(n - 1 - age, 0)]
            if len(veh):
                cv2.fillPoly(out[3 + slot], list(to_px(box_corners(*veh.T))), 255, cv2.LINE_8, sh)
            if len(walk):  # walkers at 2x size, as Roach, so that they survive the coarse grid
                cv2.fillPoly(out[7 + slot], list(to_px(box_corners(walk[:, 0], walk[:, 1], walk[:, 2], 2.0, 2.0))),
                             255, cv2.LINE_8, sh)
            if lines:
                js = np.array([j for j, _ in lines])
                vals = np.array([v for _, v in lines])
                hd = t.stopline_heading[js]
                nrm = np.stack([np.sin(hd), -np.cos(hd)], 1) * (t.lane_width / 2)
                segs = to_px(np.stack([t.stopline_xy[js] + nrm, t.stopline_xy[js] - nrm], 1))
                for val in np.unique(vals):  # one call per light colour
                    cv2.polylines(out[11 + slot], list(segs[vals == val]), False, int(val),
                                  max(int(round(1.0 * self.ppm)), 1), cv2.LINE_8, sh)
        return out

    def pixel_of(self, env, xy) -> np.ndarray:
        """BEV (col, row) of world points; tests and pictures use it."""
        A, b = self._affine(env.world)
        return np.asarray(xy, float) @ A.T + b
