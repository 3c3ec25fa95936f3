"""Front RGB camera: a pinhole camera on the ego that draws the town as CARLA's front camera would see it.

Frames: world x east, y north, z up [m]; camera x right, y down, z forward (OpenCV). Intrinsics
fx = fy = (W / 2) / tan(fov / 2), principal point (W / 2, H / 2); a point's continuous pixel coordinate (u, v)
lies in pixel column floor(u), row floor(v) (pixel centres at i + 0.5, as CARLA's projection). Mount: cfg x [m]
ahead of the car's centre, cfg z [m] above the ground, pitch cfg pitch_deg (negative looks down), no roll.

One frame is:
- the sky: a panorama strip (gradient and soft clouds) sliced by the camera's heading;
- the ground: ONE perspective warp per distance band (cv2.warpPerspective, WARP_INVERSE_MAP) of a per-town
  top-down texture (roads, kerbs, sidewalks, lane markings, zebras, stop lines, puddles, grass), built once per
  town and process; rows far away sample a 1/4-resolution copy (a two-level mipmap, no shimmering);
- objects: boxes (buildings with windows, trees, poles, traffic lights and stop signs, vehicles with cabins
  and rear lights, walkers) culled to the view and MAX_DISTANCE, corners projected in one numpy pass, faces
  back-face culled, clipped at the near plane where they cross it, and painted far to near (painter's
  algorithm on each object's closest footprint point), hazed with distance.
A fourth channel, drawn alongside, says per pixel what it shows: 0 an object, 1..250 ground (how
wet a surface gets and how much it reflects: grass low, road high, puddles highest), 255 sky. The weather augmentation
(carlalite_env/sensors/weather.py) uses it for wet roads and sunset skies.
"""
from __future__ import annotations

import functools

import cv2
import numpy as np

from ..render import MapCanvas
from ..world.geometry import DS, offset
from ..world.town import CROSSWALK_DEPTH, Town
from ..world.traffic import VEHICLE_COLORS
from .weather import SKY_NOON, WeatherAugmentation

GROUND_PPM = 6.0  # [px/m] ground texture (a 3.5 m lane is 21 texels; markings 1 texel)
MIP_FACTOR = 4  # the far band samples a texture this many times coarser
MIP_SPLIT_M = 25.0  # [m] ground farther than this comes from the coarse texture
MAX_DISTANCE = 90.0  # [m] objects beyond this are not drawn (fully hazed there)
HAZE_START = 25.0  # [m] haze begins here and is complete at MAX_DISTANCE
NEAR = 0.2  # [m] near clipping plane
WINDOW_MAX_M = 50.0  # [m] building windows drawn up to this distance
SHIFT = 4  # sub-pixel bits for cv2 drawing

# fourth-channel codes
LABEL_OBJECT, LABEL_SKY = 0, 255
RESP_GRASS, RESP_WALK, RESP_ROAD, RESP_MARK, RESP_PUDDLE = 25, 110, 175, 150, 250

COL_GRASS = np.array([92, 122, 70], float)
COL_ROAD = np.array([84, 84, 88], float)
COL_WALK = np.array([158, 154, 146], float)
COL_KERB = np.array([196, 194, 188], float)
COL_MARK = (230, 230, 226)
COL_YELLOW = (222, 184, 60)
HAZE = np.array(SKY_NOON[-1], float)  # distance haze fades towards the horizon sky

# object kinds
K_BUILDING, K_TREE, K_POLE, K_VEHICLE, K_CABIN, K_WHEELS, K_WALKER, K_LIGHT_POLE, K_LIGHT_HEAD, K_SIGN_POLE = range(10)

# box corners: bottom 0..3 then top 4..7, each counter-clockwise from front-left (+x,+y) as town.box_corners
_CX = np.array([0.5, -0.5, -0.5, 0.5] * 2)
_CY = np.array([0.5, 0.5, -0.5, -0.5] * 2)
_CZ = np.array([0, 0, 0, 0, 1, 1, 1, 1], float)
FACES = np.array([[0, 3, 7, 4], [1, 5, 6, 2], [0, 4, 5, 1], [3, 2, 6, 7], [4, 7, 6, 5]])  # front back left right top
SUN = np.array([-0.45, -0.55, 0.70]) / np.linalg.norm([-0.45, -0.55, 0.70])  # shading light (from the south-west)
WALKER_SHIRTS = np.array([[200, 40, 40], [40, 80, 170], [230, 200, 60], [60, 140, 70], [240, 240, 240],
                          [30, 30, 30], [150, 70, 150], [230, 120, 40], [100, 180, 200], [170, 30, 90]], float)
WALKER_TROUSERS = np.array([[40, 40, 60], [30, 30, 30], [90, 80, 60], [60, 70, 110], [120, 110, 100]], float)
WALKER_SKIN = np.array([[230, 190, 160], [190, 140, 100], [140, 95, 60], [90, 60, 40]], float)
LAMP_ON = {0: (60, 255, 110), 1: (255, 200, 40), 2: (255, 40, 30)}  # green yellow red
LAMP_OFF = ((70, 25, 25), (70, 60, 20), (20, 60, 30))  # red yellow green (top to bottom)


# ------------------------------------------------------------------------------------------ ground texture
def _noise(rng, shape, cells, amp):
    """Smooth value noise in [-amp, amp]: a coarse random grid resized up (bicubic)."""
    h, w = shape
    g = rng.uniform(-1, 1, (max(h // cells, 2), max(w // cells, 2))).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC) * amp


@functools.lru_cache(maxsize=8)
def ground_texture(town: Town, ppm: float = GROUND_PPM):
    """Top-down ground of a town (H, W, 4) uint8 RGB + surface response, its coarse copy, and the canvas."""
    cv = MapCanvas(town, ppm)
    seed = int(town.spec.get("scenery", {}).get("seed", 0))
    rng = np.random.default_rng(1000 + seed)
    H, W = cv.h, cv.w
    sh = 3
    one = 1 << sh

    def P(xy):
        return (cv.px(xy) * one).round().astype(np.int32)

    # surface class first (0 grass, 1 sidewalk, 2 road, 3 kerb), colours and noise after
    cls = np.zeros((H, W), np.uint8)
    sw = town.sidewalk_width
    for i in range(town.walk.count):
        if town.walk_kind[i] in ("sidewalk", "corner"):
            cv2.polylines(cls, [P(town.walk.points(i))], False, 1, max(int(round(sw * ppm)), 1), cv2.LINE_8, sh)
    for pts in town.lane_pts:
        cv2.polylines(cls, [P(pts)], False, 2, max(int(round((town.lane_width + 0.3) * ppm)), 1), cv2.LINE_8, sh)
    for conns in town.connectors_at.values():  # a junction is paved between its connectors, corner to corner
        if len(conns) >= 2:
            hull = cv2.convexHull(P(np.concatenate([town.lane_pts[c] for c in conns])))
            cv2.fillConvexPoly(cls, hull, 2, cv2.LINE_8, sh)
    kerb_px = max(int(round(0.25 * ppm)), 1)
    w = town.lane_width
    edges = []  # (polyline, kind): lane markings, drawn after the kerbs
    for ri, r in enumerate(town.roads):
        c = town.road_center[ri]
        nf, nb = r["lanes"]
        if nb == 0:
            left, right = -nf * w / 2, nf * w / 2
            lats = [((k - nf / 2) * w, "broken") for k in range(1, nf)]
        else:
            left, right = -nb * w, nf * w
            lats = [(-0.15, "centre"), (0.15, "centre")]
            lats += [(k * w, "broken") for k in range(1, nf)] + [(-k * w, "broken") for k in range(1, nb)]
        for lat in (left - 0.15, right + 0.15):
            cv2.polylines(cls, [P(offset(c, lat))], False, 3, kerb_px, cv2.LINE_8, sh)
        lats += [(left + 0.3, "edge"), (right - 0.3, "edge")]
        edges += [(offset(c, lat), kind) for lat, kind in lats]
    lut = np.array([COL_GRASS, COL_WALK, COL_ROAD, COL_KERB], np.float32)
    img = lut[cls]
    # texture: large blotches (mown grass, asphalt patches) and fine grain
    grain = rng.normal(0, 1, (H, W)).astype(np.float32)
    blotch = _noise(rng, (H, W), int(8 * ppm), 1.0)
    amp_b = np.array([14, 6, 6, 4], np.float32)[cls]
    amp_g = np.array([7, 4, 3, 2], np.float32)[cls]
    img += (blotch * amp_b + grain * amp_g)[..., None]
    grass_tint = np.array([rng.uniform(-10, 10), rng.uniform(-8, 12), rng.uniform(-10, 6)], np.float32)
    img[cls == 0] += grass_tint
    resp = np.array([RESP_GRASS, RESP_WALK, RESP_ROAD, RESP_WALK], np.uint8)[cls]
    # puddles on the road: invisible when dry but for a faint stain, mirrors when wet
    road_pts = np.concatenate([p[::24] for p, ln in zip(town.lane_pts, town.lanes) if ln.kind == "road"])
    pick = road_pts[rng.random(len(road_pts)) < 0.25]
    pud = np.zeros((H, W), np.uint8)
    for p in pick:
        c = P(p + rng.normal(0, 0.6, 2))
        ax = (int(rng.uniform(0.6, 2.2) * ppm * one), int(rng.uniform(0.4, 1.0) * ppm * one))
        cv2.ellipse(pud, (int(c[0]), int(c[1])), ax, float(rng.uniform(0, 180)), 0, 360, 1, -1, cv2.LINE_8, sh)
    pud &= (cls == 2)
    img[pud > 0] *= 0.93
    resp[pud > 0] = RESP_PUDDLE
    img = np.clip(img, 0, 255).astype(np.uint8)
    tex = np.dstack([img, resp])
    # paint: lane markings, zebras, stop lines (paint reflects a little less than asphalt)
    line_px = max(int(round(0.15 * ppm)), 1)
    for pts, kind in edges:
        col = (*COL_YELLOW, RESP_MARK) if kind == "centre" else (*COL_MARK, RESP_MARK)
        p = P(pts)
        if kind == "broken":
            period = int(7.0 / DS)  # 3 m dash, 4 m gap
            for k in range(0, len(p) - 1, period):
                cv2.polylines(tex, [p[k:k + int(3.0 / DS) + 1]], False, col, line_px, cv2.LINE_AA, sh)
        else:
            cv2.polylines(tex, [p], False, col, line_px, cv2.LINE_AA, sh)
    for cr in town.crossings:
        if not cr.marked:
            continue
        seg = town.walk.points(cr.segment)
        a, b = seg[0], seg[-1]
        L = float(np.linalg.norm(b - a))
        u = (b - a) / L
        n = np.array([-u[1], u[0]]) * CROSSWALK_DEPTH / 2
        for t0 in np.arange(sw / 2 + 0.4, L - sw / 2 - 0.4 - 0.45, 1.0):
            q0, q1 = a + u * t0, a + u * (t0 + 0.5)
            cv2.fillConvexPoly(tex, P(np.array([q0 + n, q1 + n, q1 - n, q0 - n])), (*COL_MARK, RESP_MARK),
                               cv2.LINE_AA, sh)
    for xy, h in zip(town.stopline_xy, town.stopline_heading):
        nrm = np.array([np.sin(h), -np.cos(h)]) * (w / 2 - 0.1)
        cv2.polylines(tex, [P(np.array([xy + nrm, xy - nrm]))], False, (*COL_MARK, RESP_MARK),
                      max(int(round(0.4 * ppm)), 1), cv2.LINE_8, sh)
    coarse = cv2.resize(tex, (W // MIP_FACTOR, H // MIP_FACTOR), interpolation=cv2.INTER_AREA)
    return tex, coarse, cv


# ----------------------------------------------------------------------------------------- static objects
@functools.lru_cache(maxsize=8)
def static_objects(town: Town):
    """Boxes that do not move (buildings, trees, poles, traffic-light and stop-sign poles) and their extras.

    Returns dict with boxes (N, 7) cx, cy, yaw, length, width, z0, z1; color (N, 3); kind (N,); group (N,);
    style (N,) per-building facade style; crowns (G,) tree crown (x, y, z, radius) per tree group;
    lamps: list of (group, head box index, light index or -1 for a stop sign).
    """
    sc = town.scenery
    boxes, color, kind, group, style = [], [], [], [], []
    crowns = {}
    lamps = []
    rng = np.random.default_rng(77 + int(town.spec.get("scenery", {}).get("seed", 0)))

    def add(b, col, k, g, st=0):
        boxes.append(b), color.append(col), kind.append(k), group.append(g), style.append(st)

    g = 0
    for row in sc:
        cx, cy, yaw, L, W, Hh, r, gg, b, kd = row
        col = (r, gg, b)
        if kd == 0:
            add((cx, cy, yaw, L, W, 0.0, Hh), col, K_BUILDING, g, int(rng.integers(1 << 16)))
        elif kd == 1:  # trunk, with a crown sphere drawn after it
            rad = 0.28 * Hh
            add((cx, cy, yaw, 0.35, 0.35, 0.0, Hh - 1.4 * rad), (95, 70, 50), K_TREE, g)
            shade = rng.uniform(0.75, 1.2)
            crowns[g] = (cx, cy, Hh - rad, rad, *(np.clip(np.array(col) * shade, 0, 255)))
        else:  # a street lamp: a pole with a small head
            add((cx, cy, yaw, 0.25, 0.25, 0.0, Hh), col, K_POLE, g)
            add((cx, cy, yaw, 0.6, 0.35, Hh - 0.05, Hh + 0.2), (70, 70, 75), K_POLE, g)
        g += 1
    # traffic lights: a pole at the right kerb of each approach's stop line (lamp box at 2.4-3.4 m), and a
    # mast arm across the junction with one lamp box over every lane (visible while stopped at the line)
    w = town.lane_width
    approach = {}
    for j, li in enumerate(town.stopline_lane):
        ln = town.lanes[li]
        approach.setdefault((ln.road, ln.direction), []).append((ln.slot, j, li))
    for lanes in approach.values():
        lanes.sort()
        _, jr, lr = lanes[-1]  # rightmost lane
        h = float(town.stopline_heading[jr])
        fwd, right = np.array([np.cos(h), np.sin(h)]), np.array([np.sin(h), -np.cos(h)])
        kerb = town.stopline_xy[jr] + right * (w / 2 + 0.8)
        if town.stopline_is_stop[jr]:
            add((*kerb, h, 0.12, 0.12, 0.0, 2.1), (160, 160, 165), K_SIGN_POLE, g)
            lamps.append((g, len(boxes) - 1, -1, np.array([*(kerb - fwd * 0.08), 2.45]), h))
            g += 1
            continue
        light = int(town.light_of_lane[lr])
        add((*kerb, h, 0.16, 0.16, 0.0, 3.4), (60, 62, 60), K_LIGHT_POLE, g)
        add((*(kerb - fwd * 0.25), h + np.pi, 0.3, 0.42, 2.3, 3.4), (35, 37, 35), K_LIGHT_HEAD, g)
        lamps.append((g, len(boxes) - 1, light, None, h))
        g += 1
        node = town.nodes[town.lanes[lr].node_to]["xy"]
        across = 2 * float(np.dot(np.asarray(node) - town.stopline_xy[jr], fwd)) + 1.0
        if across < 8.0:
            continue
        far_pole = town.stopline_xy[jr] + fwd * across + right * (w / 2 + 0.8)
        add((*far_pole, h, 0.22, 0.22, 0.0, 6.0), (60, 62, 60), K_LIGHT_POLE, g)
        left_end = town.stopline_xy[lanes[0][1]] + fwd * across
        mid, span = 0.5 * (far_pole + left_end), float(np.linalg.norm(far_pole - left_end)) + 0.3
        add((*mid, h + np.pi / 2, span, 0.15, 5.75, 5.9), (60, 62, 60), K_LIGHT_POLE, g)
        for _, j, li in lanes:
            p = town.stopline_xy[j] + fwd * across
            add((*p, h + np.pi, 0.3, 0.42, 4.65, 5.75), (35, 37, 35), K_LIGHT_HEAD, g)
            lamps.append((g, len(boxes) - 1, int(town.light_of_lane[li]), None, h))
        g += 1
    return dict(boxes=np.array(boxes, float).reshape(-1, 7), color=np.array(color, float).reshape(-1, 3),
                kind=np.array(kind, np.int64), group=np.array(group, np.int64), style=np.array(style, np.int64),
                crowns=crowns, lamps=lamps, n_groups=g)


# ---------------------------------------------------------------------------------------------- helpers
def _inv3(m):
    """Inverse of a 3x3 matrix by its adjugate (np.linalg.inv costs more than the whole warp here)."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    adj = np.array([[e * i - f * h, c * h - b * i, b * f - c * e],
                    [f * g - d * i, a * i - c * g, c * d - a * f],
                    [d * h - e * g, b * g - a * h, a * e - b * d]])
    return adj / (a * adj[0, 0] + b * adj[1, 0] + c * adj[2, 0])


def _clip_near(pc: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (n, 3) to z >= near."""
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ia, ib = a[2] >= near, b[2] >= near
        if ia:
            out.append(a)
        if ia != ib:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _style_params(style: int):
    """Facade style of a building from its seed: floor height, window size and spacing, glass colour."""
    r = np.random.default_rng(style)
    glass = [(40, 55, 75), (70, 90, 110), (30, 35, 40), (120, 150, 170), (60, 50, 45)][style % 5]
    return dict(floor=float(r.uniform(2.9, 3.6)), win_h=float(r.uniform(1.1, 1.7)), col=float(r.uniform(2.2, 4.0)),
                win_w=float(r.uniform(0.9, 1.8)), glass=np.array(glass, float), shop=bool(r.random() < 0.4))


@functools.lru_cache(maxsize=8)
def building_windows(town: Town):
    """Window quads of every building face in the world frame: points (N, 4, 3), start (B * 4 + 1,) into
    them per (static box, face 0..3), and a glass colour per static box (B, 3)."""
    st = static_objects(town)
    quads, start, glass = [], [0], np.zeros((len(st["boxes"]), 3))
    for bi, (box, k, style) in enumerate(zip(st["boxes"], st["kind"], st["style"])):
        if k != K_BUILDING:
            start += [start[-1]] * 4
            continue
        p = _style_params(int(style))
        glass[bi] = p["glass"]
        cx, cy, yw, L, Wd, z0, z1 = box
        ex, ey = np.array([np.cos(yw), np.sin(yw)]), np.array([-np.sin(yw), np.cos(yw)])
        ctr = np.array([cx, cy])
        # each face: its left end seen from outside, the direction along it, its length
        for o, e, length in ((ctr + ex * L / 2 + ey * Wd / 2, -ey, Wd), (ctr - ex * L / 2 - ey * Wd / 2, ey, Wd),
                             (ctr - ex * L / 2 + ey * Wd / 2, ex, L), (ctr + ex * L / 2 - ey * Wd / 2, -ex, L)):
            o = o - np.array([-e[1], e[0]]) * 0.03  # a hair outside the wall
            ncol = max(int((length - 1.0) / p["col"]), 1)
            s0 = (length - ncol * p["col"]) / 2 + (p["col"] - p["win_w"]) / 2 + np.arange(ncol) * p["col"]
            zb = 0.9 + np.arange(1 if p["shop"] else 0, int((z1 - 0.5) / p["floor"])) * p["floor"]
            zb = zb[zb + p["win_h"] < z1 - 0.3]
            S, Z = (a.ravel() for a in np.meshgrid(s0, zb))
            q = np.stack([np.stack([S, S + p["win_w"], S + p["win_w"], S], 1),
                          np.stack([Z, Z, Z + p["win_h"], Z + p["win_h"]], 1)], -1)  # (n, 4, 2) along, up
            if p["shop"]:  # a ground-floor shop front: wide, tall panes
                wide = min(p["col"] - 0.3, 2.8)
                sq = np.stack([np.stack([s0, s0 + wide, s0 + wide, s0], 1),
                               np.stack([np.full(ncol, 0.4), np.full(ncol, 0.4), np.full(ncol, 2.6),
                                         np.full(ncol, 2.6)], 1)], -1)
                sq = sq[sq[:, 1, 0] < length - 0.2]
                q = np.concatenate([q, sq])
            pw = np.concatenate([o + q[..., :1] * e, q[..., 1:]], -1)
            quads.append(pw)
            start.append(start[-1] + len(pw))
    pts = np.concatenate(quads) if quads else np.zeros((0, 4, 3))
    return pts, np.array(start, np.int64), glass


# ----------------------------------------------------------------------------------------------- sensor
class CameraSensor:
    """Front RGB camera (see the module doc). observe(env) returns (H, W, 3) uint8 RGB under env.weather."""

    def __init__(self, cfg: dict):
        self.height, self.width = int(cfg["height"]), int(cfg["width"])
        self.fov_deg = float(cfg["fov_deg"])
        self.mount_x, self.mount_z = float(cfg["x"]), float(cfg["z"])
        self.pitch = np.radians(float(cfg["pitch_deg"]))
        H, W = self.height, self.width
        self.f = (W / 2) / np.tan(np.radians(self.fov_deg) / 2)
        self.cx, self.cy = W / 2, H / 2
        self.K = np.array([[self.f, 0, self.cx], [0, self.f, self.cy], [0, 0, 1.0]])
        self._tan_h = (W / 2) / self.f
        self._sec_h = float(np.sqrt(1 + self._tan_h ** 2))
        self._px_offset = np.array([self.cx - 0.5, self.cy - 0.5]) * (1 << SHIFT)  # cv2: pixel centres at i
        # horizon (no roll): the row where rays are level; rows below it see the ground
        self.horizon_v = self.cy + self.f * np.tan(self.pitch)
        self.horizon_row = int(np.clip(np.floor(self.horizon_v), 0, H))
        self.ground_row = int(np.clip(np.floor(self.horizon_v) + 1, 0, H))
        rows = np.arange(H) + 0.5
        below = np.arctan((rows - self.cy) / self.f) - self.pitch  # ray angle below the horizontal
        dist = np.where(below > 1e-4, self.mount_z / np.tan(np.maximum(below, 1e-4)), np.inf)
        self.row_distance = dist  # [m] ground distance seen by each row (centre column)
        far = np.flatnonzero(dist > MIP_SPLIT_M)
        self.split_row = int(max(far.max() + 1, self.ground_row)) if len(far) else self.ground_row
        self.row_haze = self.haze(dist).astype(np.float32)
        self.haze_rows = np.flatnonzero((self.row_haze > 0.01) & (rows > self.ground_row))
        # sky panorama: one column per 1/f rad of heading; the frame's columns sample it at atan((u - cx) / f)
        self.pan_w = int(round(2 * np.pi * self.f))
        self.col_angle = np.arctan((np.arange(W) + 0.5 - self.cx) / self.f)
        self._sky_cache = {}
        self.weather = None
        self._town = None
        self.step = 0

    # ------------------------------------------------------------------ geometry
    @staticmethod
    def haze(d):
        """Share of haze colour at distance d [m]: none before HAZE_START, complete at MAX_DISTANCE."""
        t = np.clip((np.asarray(d, float) - HAZE_START) / (MAX_DISTANCE - HAZE_START), 0.0, 1.0)
        return t * t * (3 - 2 * t)

    def pose(self, world):
        """Camera centre (3,) in the world and rotation R (3, 3) world -> camera (rows: right, down, forward)."""
        x, y = world.ego.position
        h = float(world.ego.heading)
        ch, sh = np.cos(h), np.sin(h)
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        c = np.array([x + self.mount_x * ch, y + self.mount_x * sh, self.mount_z])
        right = np.array([sh, -ch, 0.0])
        fwd = np.array([ch * cp, sh * cp, sp])
        up = np.array([-ch * sp, -sh * sp, cp])
        return c, np.stack([right, -up, fwd])

    def project(self, points_world, world):
        """Pixel coordinates (N, 2) (u right, v down; continuous) and depth (N,) [m along the optical axis]."""
        c, R = self.pose(world)
        pc = (np.asarray(points_world, float).reshape(-1, 3) - c) @ R.T
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.cx + self.f * pc[:, 0] / z, self.cy + self.f * pc[:, 1] / z], 1)
        return uv, z

    # ------------------------------------------------------------------- sensor API
    def reset(self, env):
        self.step = 0
        self.weather = WeatherAugmentation(env.weather, env._episode_seed, self.height, self.width,
                                           self.horizon_v, self.f)
        self._prepare(env.world.town)

    def after_step(self, env):
        self.step = int(getattr(env, "_steps", self.step + 1))

    def observe(self, env) -> np.ndarray:
        frame = self.render_labelled(env.world)
        rgb, label = cv2.cvtColor(frame, cv2.COLOR_RGBA2RGB), frame[..., 3]
        return self.weather(rgb, self.step, surface=label, yaw=float(env.world.ego.heading))

    def render(self, world) -> np.ndarray:
        """The clean frame (H, W, 3) uint8 RGB: ClearNoon, no augmentation."""
        return cv2.cvtColor(self.render_labelled(world), cv2.COLOR_RGBA2RGB)

    # -------------------------------------------------------------------- rendering
    def _prepare(self, town):
        if self._town is town:
            return
        self._town = town
        self.tex, self.tex_coarse, self.canvas = ground_texture(town)
        self.static = static_objects(town)
        s = self.static
        b = s["boxes"]
        self._s_radius = 0.5 * np.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2 + (b[:, 6] - b[:, 5]) ** 2)
        self._s_center = np.column_stack([b[:, 0], b[:, 1], 0.5 * (b[:, 5] + b[:, 6])])
        self._lamps_by_group = {}
        for gi, bi, light, pos, h in s["lamps"]:
            self._lamps_by_group.setdefault(gi, []).append((bi, light, pos, h))
        self._win_pts, self._win_start, self._win_color = building_windows(town)
        self._crown = np.zeros((len(b), 7))
        for bi in np.flatnonzero(s["kind"] == K_TREE):
            self._crown[bi] = s["crowns"][s["group"][bi]]

    def _sky(self, yaw):
        """Sky rows (0..ground_row) from the panorama at this heading."""
        if "pan" not in self._sky_cache:
            hr = self.ground_row
            rng = np.random.default_rng(5)
            grad = np.array(SKY_NOON, np.float32)
            t = np.linspace(0, 1, max(hr, 1), dtype=np.float32)[:, None]  # 0 top, 1 horizon
            rows = grad[0] * (1 - t) + grad[1] * t
            pan = np.repeat(rows[:, None, :], self.pan_w, 1)
            g = rng.uniform(-1, 1, (6, self.pan_w // 24)).astype(np.float32)  # clouds wider than tall
            cloud = cv2.resize(g, (self.pan_w, max(hr, 1)), interpolation=cv2.INTER_CUBIC)
            cloud = np.clip(1.6 * (cloud - 0.35), 0, 0.85) * (0.3 + 0.7 * (1 - t))  # fewer near the horizon
            pan = pan * (1 - cloud[..., None]) + 245 * cloud[..., None]
            self._sky_rows = np.repeat(np.arange(hr, dtype=np.float32)[:, None], self.width, 1)
            self._sky_cache["pan"] = np.dstack([np.clip(pan, 0, 255).astype(np.uint8),
                                                np.full(pan.shape[:2], LABEL_SKY, np.uint8)])
        pan = self._sky_cache["pan"]
        mx = ((yaw - self.col_angle) * self.f) % self.pan_w
        mapx = np.broadcast_to(mx.astype(np.float32), (pan.shape[0], self.width))
        return cv2.remap(pan, mapx, self._sky_rows, cv2.INTER_NEAREST, borderMode=cv2.BORDER_WRAP)

    def _ground(self, out, R, c):
        """Warp the ground texture into rows ground_row..H of out (two distance bands)."""
        cv = self.canvas
        K = self.K
        # world ground plane -> image, then texture pixel -> world, and cv2's pixel-centre convention
        Hw = K @ np.column_stack([R[:, 0], R[:, 1], -R @ c])
        H, W = self.height, self.width
        for tex, scale, r0, r1 in ((self.tex_coarse, MIP_FACTOR, self.ground_row, self.split_row),
                                   (self.tex, 1, self.split_row, H)):
            if r1 <= r0:
                continue
            ppm = cv.ppm / scale
            A = np.array([[1 / ppm, 0, cv.x0 + 0.5 / ppm], [0, -1 / ppm, cv.y1 - 0.5 / ppm], [0, 0, 1]])
            T = np.array([[1, 0, -0.5], [0, 1, -0.5 - r0], [0, 0, 1]])
            M = _inv3(T @ Hw @ A)
            cv2.warpPerspective(tex, M, (W, r1 - r0), dst=out[r0:r1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(*COL_GRASS.astype(int).tolist(), RESP_GRASS))
        hz = self.haze_rows
        if len(hz):
            a = self.row_haze[hz][:, None, None]
            g = out[hz, :, :3].astype(np.float32)
            out[hz, :, :3] = (g * (1 - a) + HAZE.astype(np.float32) * a).astype(np.uint8)

    def _in_view(self, xy, max_d, radius):
        """Indices of ground positions (N, 2) whose disc of radius [m] may show: within max_d, inside the
        horizontal field of view (the camera's yaw is the ego heading; pitch does not change it)."""
        d = xy - self._cam_xy
        fwd = d @ self._cam_fwd
        lat = d @ np.array([self._cam_fwd[1], -self._cam_fwd[0]])
        ok = (fwd > -radius) & (fwd * fwd + lat * lat < (max_d + radius) ** 2)
        ok &= np.abs(lat) < fwd * self._tan_h + radius * self._sec_h
        return np.flatnonzero(ok)

    def _dynamic_boxes(self, world):
        """Vehicles (wheels, body, cabin) and walkers (legs, torso, head) near the camera, as boxes.

        Returns boxes (N, 7), colour (N, 3), kind (N,), owner (N,): the vehicle index, or 100000 + walker index."""
        tr, wk = world.traffic, world.walkers
        iv = self._in_view(tr.xy, MAX_DISTANCE, 3.5) if tr.n else np.zeros(0, np.int64)
        iw = self._in_view(wk.xy, 0.7 * MAX_DISTANCE, 1.0) if wk.n else np.zeros(0, np.int64)
        nv, nw = len(iv), len(iw)
        boxes = np.empty((3 * (nv + nw), 7))
        color = np.empty((3 * (nv + nw), 3))
        if nv:
            B = boxes[:3 * nv].reshape(3, nv, 7)
            xy, hd, L, Wd = tr.xy[iv], tr.heading[iv], tr.length[iv], tr.width[iv]
            B[:, :, 0:2] = xy
            B[2, :, 0] -= np.cos(hd) * (0.08 * L)  # the cabin sits a little back
            B[2, :, 1] -= np.sin(hd) * (0.08 * L)
            B[:, :, 2] = hd
            B[:, :, 3] = (L - 0.5, L, 0.52 * L)
            B[:, :, 4] = (Wd - 0.15, Wd, 0.9 * Wd)
            B[:, :, 5] = np.array([0.0, 0.3, 0.95])[:, None]
            B[:, :, 6] = np.array([0.35, 0.95, 1.5])[:, None]
            C = color[:3 * nv].reshape(3, nv, 3)
            C[0] = 25.0
            C[1:] = VEHICLE_COLORS[tr.color[iv]]
        if nw:
            B = boxes[3 * nv:].reshape(3, nw, 7)
            B[:, :, 0:2] = wk.xy[iw]
            B[:, :, 2] = wk.heading[iw]
            B[:, :, 3] = np.array([0.26, 0.28, 0.22])[:, None]
            B[:, :, 4] = np.array([0.40, 0.48, 0.20])[:, None]
            B[:, :, 5] = np.array([0.0, 0.85, 1.52])[:, None]
            B[:, :, 6] = np.array([0.85, 1.5, 1.75])[:, None]
            C = color[3 * nv:].reshape(3, nw, 3)
            C[0], C[1], C[2] = WALKER_TROUSERS[iw % 5], WALKER_SHIRTS[iw % 10], WALKER_SKIN[(iw // 7) % 4]
        kind = np.repeat(np.array([K_WHEELS, K_VEHICLE, K_CABIN, K_WALKER, K_WALKER, K_WALKER]),
                         [nv, nv, nv, nw, nw, nw])
        owner = np.concatenate([iv, iv, iv, iw + 100000, iw + 100000, iw + 100000])
        return boxes, color, kind, owner

    def render_labelled(self, world) -> np.ndarray:
        """(H, W, 4) uint8: RGB and the surface channel (0 object, 1..250 ground response, 255 sky)."""
        self._prepare(world.town)
        H, W = self.height, self.width
        c, R = self.pose(world)
        yaw = float(world.ego.heading)
        self._cam_xy, self._cam_fwd = c[:2], np.array([np.cos(yaw), np.sin(yaw)])
        out = np.empty((H, W, 4), np.uint8)
        if self.ground_row > 0:
            out[:self.ground_row] = self._sky(yaw)
        self._ground(out, R, c)
        self._draw_objects(out, world, R, c)
        return out

    def _cull_static(self, R, c):
        """Static boxes whose bounding sphere meets the view frustum within MAX_DISTANCE (whole groups)."""
        s = self.static
        d = (self._s_center - c) @ R.T
        rad = self._s_radius
        tan_h, tan_v = self.cx / self.f, self.cy / self.f
        ok = (d[:, 2] + rad > NEAR) & (np.hypot(d[:, 0], d[:, 2]) - rad < MAX_DISTANCE)
        ok &= np.abs(d[:, 0]) - rad * np.sqrt(1 + tan_h ** 2) < d[:, 2] * tan_h
        ok &= d[:, 1] - rad * np.sqrt(1 + tan_v ** 2) < d[:, 2] * tan_v  # above the bottom edge
        gs = np.zeros(s["n_groups"] + 1, bool)
        gs[s["group"][ok]] = True
        return np.flatnonzero(gs[s["group"]])  # a tree's trunk and crown, a light's pole and heads stay together

    def _draw_objects(self, out, world, R, c):
        s = self.static
        si = self._cull_static(R, c)
        db, dcol, dkind, downer = self._dynamic_boxes(world)
        nst = len(si)
        boxes = np.concatenate([s["boxes"][si], db])
        if not len(boxes):
            return
        color = np.concatenate([s["color"][si], dcol])
        kind = np.concatenate([s["kind"][si], dkind])
        group = np.concatenate([s["group"][si], s["n_groups"] + downer])
        cx, cy, yw, L, Wd, z0, z1 = boxes.T
        cs, sn = np.cos(yw), np.sin(yw)
        # camera in each box's frame: back-face culling and the closest footprint point
        dx, dy = c[0] - cx, c[1] - cy
        lx, ly = cs * dx + sn * dy, -sn * dx + cs * dy
        key = np.hypot(np.clip(lx, -L / 2, L / 2) - lx, np.clip(ly, -Wd / 2, Wd / 2) - ly)
        # painter's order: groups far to near by their nearest box; boxes of a group in their given order
        gkey = np.full(group.max() + 1, np.inf)
        np.minimum.at(gkey, group, key)
        gk = gkey[group]
        vis = np.stack([lx > L / 2, lx < -L / 2, ly > Wd / 2, ly < -Wd / 2, c[2] > z1], 1) & (gk < MAX_DISTANCE)[:, None]
        # corners: world -> camera -> pixels (SHIFT fractional bits)
        ax, ay = _CX * L[:, None], _CY * Wd[:, None]
        pw = np.stack([cx[:, None] + cs[:, None] * ax - sn[:, None] * ay - c[0],
                       cy[:, None] + sn[:, None] * ax + cs[:, None] * ay - c[1],
                       z0[:, None] + _CZ * (z1 - z0)[:, None] - c[2]], -1)
        pc = pw @ R.T  # (M, 8, 3)
        px = self._to_px(pc)
        face_z = pc[..., 2][:, FACES]  # (M, 5, 4)
        inside = (face_z >= NEAR).all(-1)
        vis &= (face_z >= NEAR).any(-1)
        # faces under a quarter pixel are not worth a draw call; nor far wheels and far walkers' details
        pts = px.reshape(-1, 2)[np.arange(len(boxes))[:, None, None] * 8 + FACES]  # (M, 5, 4, 2) int32 for cv2
        q = pts * (1.0 / (1 << SHIFT))
        pts_area = 0.5 * np.abs((q[..., 0] * np.roll(q[..., 1], -1, -1) - np.roll(q[..., 0], -1, -1) * q[..., 1]).sum(-1))
        vis &= (pts_area > 0.25) | ~inside
        vis[(kind == K_WHEELS) & (gk > 30.0)] = False
        # shading: ambient + sun; a little extra on the sides so box edges read; haze by distance
        nx = np.stack([cs, -cs, -sn, sn, np.zeros_like(cs)], 1)
        ny = np.stack([sn, -sn, cs, -cs, np.zeros_like(cs)], 1)
        shade = 0.5 + 0.5 * np.maximum(nx * SUN[0] + ny * SUN[1] + SUN[2] * np.array([0, 0, 0, 0, 1.0]), 0)
        shade -= np.array([0.04, 0.06, 0.0, 0.02, 0.0])
        hz = self.haze(gk)
        fcol = color[:, None, :] * shade[..., None]
        cab = kind == K_CABIN
        fcol[cab, :4] = fcol[cab, :4] * 0.2 + np.array([52, 66, 80]) * 0.8 * shade[cab, :4, None]  # glass, body roof
        fcol = fcol * (1 - hz[:, None, None]) + HAZE * hz[:, None, None]
        colors = np.clip(fcol, 0, 255).astype(np.int64).tolist()  # cv2 sets the fourth channel to 0
        details = self._details(world, R, c, boxes, kind, si, nst, vis, shade, hz, gk, downer)
        order = np.lexsort((np.arange(len(boxes)), group, -gk))
        last = np.r_[group[order][1:] != group[order][:-1], True]
        extra_kind = np.isin(kind, (K_TREE, K_LIGHT_HEAD, K_LIGHT_POLE, K_SIGN_POLE))
        busy = vis.any(1)[order] | (last & extra_kind[order])
        order, last = order[busy], last[busy]
        kind_l, group_l, vis_l, inside_l = kind.tolist(), group.tolist(), vis.tolist(), inside.tolist()
        fill = cv2.fillConvexPoly
        for b, is_last in zip(order.tolist(), last.tolist()):
            for f, v in enumerate(vis_l[b]):
                if not v:
                    continue
                if inside_l[b][f]:
                    fill(out, pts[b, f], colors[b][f], cv2.LINE_8, SHIFT)
                else:
                    self._fill_clipped(out, pc[b, FACES[f]], colors[b][f])
                d = details.get(b * 5 + f)
                if d is not None:
                    cv2.fillPoly(out, d[0], d[1], cv2.LINE_8, SHIFT)
            if is_last:
                k = kind_l[b]
                if k == K_TREE:
                    d = details.get(-1 - b)
                    if d is not None:
                        for centre, rp, col in d:
                            cv2.circle(out, centre, rp, col, -1, cv2.LINE_8, SHIFT)
                elif k != K_TREE and extra_kind[b]:
                    self._lamps(out, group_l[b], world, R, c)

    # ------------------------------------------------------------------- details
    def _to_px(self, pc):
        """Camera-frame points (..., 3) -> int32 pixel coordinates with SHIFT fractional bits (cv2 centres)."""
        z = np.maximum(pc[..., 2], NEAR)
        s = self.f * (1 << SHIFT)
        uv = np.empty(pc.shape[:-1] + (2,))
        np.divide(pc[..., 0], z, out=uv[..., 0])
        np.divide(pc[..., 1], z, out=uv[..., 1])
        uv *= s
        uv += self._px_offset
        np.clip(uv, -1e7, 1e7, out=uv)
        return uv.astype(np.int32)

    def _details(self, world, R, c, boxes, kind, si, nst, vis, shade, hz, gk, downer):
        """Windows of buildings, rear lights of vehicles and tree crowns, projected in a few numpy passes.

        Returns {box * 5 + face: (polygons, colour)} and {-1 - box: [(centre, radius, colour)]} for crowns."""
        out = {}
        # building windows (precomputed per face in the world frame)
        bld = np.flatnonzero((kind[:nst] == K_BUILDING) & (gk[:nst] < WINDOW_MAX_M))
        if len(bld):
            bb, ff = np.nonzero(vis[bld, :4])
            bb = bld[bb]
            sidx = si[bb] * 4 + ff
            st, en = self._win_start[sidx], self._win_start[sidx + 1]
            cnt = en - st
            n = int(cnt.sum())
            if n:
                idx = np.arange(n) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(st, cnt)
                pc = (self._win_pts[idx] - c) @ R.T  # (n, 4, 3)
                ok = (pc[..., 2] >= NEAR).all(-1)
                px = self._to_px(pc)
                col = self._win_color[si[bb]] * (0.6 + 0.4 * shade[bb, ff])[:, None]
                col = np.clip(col * (1 - hz[bb, None]) + HAZE * hz[bb, None], 0, 255).astype(int).tolist()
                ends = np.cumsum(cnt)
                for j in range(len(bb)):
                    a, e = ends[j] - cnt[j], ends[j]
                    sel = px[a:e][ok[a:e]]
                    if len(sel):
                        out[int(bb[j]) * 5 + int(ff[j])] = (sel, (*col[j], 0))
        # rear lights: two small red quads on the back of the body, bright when braking
        veh = np.flatnonzero((kind == K_VEHICLE) & vis[:, 1] & (gk < 45.0))
        if len(veh):
            cx, cy, yw, L, Wd = boxes[veh, :5].T
            cs, sn = np.cos(yw), np.sin(yw)
            back = np.stack([cx - cs * (L / 2 + 0.02), cy - sn * (L / 2 + 0.02)], 1)
            side = np.stack([-sn, cs], 1)
            off = np.array([[0.08, 0.45, 0.45, 0.08]])
            zz = np.array([0.72, 0.72, 0.86, 0.86])
            quads = []
            for sgn in (1, -1):
                q = back[:, None, :] + sgn * side[:, None, :] * (Wd[:, None] / 2 - off)[..., None]
                quads.append(np.concatenate([q, np.broadcast_to(zz[None, :, None], q.shape[:2] + (1,))], -1))
            pc = (np.stack(quads, 1) - c) @ R.T  # (n, 2, 4, 3)
            ok = (pc[..., 2] >= NEAR).all((-1, -2))
            px = self._to_px(pc)
            braking = world.traffic.accel[downer[veh - nst]] < -1.0
            col = np.where(braking[:, None], [255, 40, 40], [150, 20, 25]).astype(float)
            col = np.clip(col * (1 - hz[veh, None]) + HAZE * hz[veh, None], 0, 255).astype(int).tolist()
            for j, b in enumerate(veh.tolist()):
                if ok[j]:
                    out[b * 5 + 1] = (px[j], (*col[j], 0))
        # tree crowns: a sphere projects to (about) a disc; a lit cap on its upper left
        tree = np.flatnonzero(kind[:nst] == K_TREE)
        if len(tree):
            cr = self._crown[si[tree]]  # x, y, z, radius, r, g, b
            pc = (cr[:, :3] - c) @ R.T
            ok = pc[:, 2] > 0.5 * cr[:, 3]
            px = self._to_px(pc)
            rp = (self.f * cr[:, 3] / np.maximum(pc[:, 2], NEAR) * (1 << SHIFT)).astype(np.int64)
            a = self.haze(np.linalg.norm(cr[:, :3] - c, axis=1))[:, None]
            dark = np.clip(cr[:, 4:] * 0.72 * (1 - a) + HAZE * a, 0, 255).astype(int).tolist()
            lit = np.clip(cr[:, 4:] * 1.0 * (1 - a) + HAZE * a, 0, 255).astype(int).tolist()
            for j, b in enumerate(tree.tolist()):
                if ok[j] and rp[j] > 0:
                    u, v, r = int(px[j, 0]), int(px[j, 1]), int(rp[j])
                    out[-1 - b] = [((u, v), r, (*dark[j], 0)),
                                   ((u - r // 6, v - r // 5), max(int(r * 0.68), 1), (*lit[j], 0))]
        return out

    def _fill_clipped(self, out, pc, col):
        poly = _clip_near(pc)
        if len(poly) >= 3:
            cv2.fillConvexPoly(out, self._to_px(poly), col, cv2.LINE_8, SHIFT)

    def _lamps(self, out, g, world, R, c):
        """The lamps of each head of a light group (the lit one shows the state), or a stop sign's plate."""
        state = world.lights.state
        s = self.static["boxes"]
        for bi, light, pos, h in self._lamps_by_group.get(g, ()):
            fwd = np.array([np.cos(h), np.sin(h)])
            if light < 0:  # stop sign: an octagon facing the approach (its back is grey)
                ang = np.arange(8) * np.pi / 4 + np.pi / 8
                side = np.array([np.sin(h), -np.cos(h)])
                pw = np.column_stack([pos[0] + side[0] * 0.42 * np.cos(ang), pos[1] + side[1] * 0.42 * np.cos(ang),
                                      pos[2] + 0.42 * np.sin(ang)])
                pc = (pw - c) @ R.T
                if (pc[:, 2] < NEAR).any():
                    continue
                uv = self._to_px(pc)
                facing = np.dot(c[:2] - pos[:2], -fwd) > 0
                hz = float(self.haze(np.linalg.norm(pos - c)))
                col = np.array([200, 25, 30] if facing else [150, 150, 150], float)
                col = np.clip(col * (1 - hz) + HAZE * hz, 0, 255).astype(int).tolist()
                cv2.fillConvexPoly(out, uv, (*col, 0), cv2.LINE_8, SHIFT)
                if facing and pc[:, 2].min() < 25:
                    cv2.polylines(out, [uv], True, (235, 235, 235, 0), 1, cv2.LINE_8, SHIFT)
                continue
            cx, cy, yw, L, Wd, z0, z1 = s[bi]
            face = np.array([cx, cy]) - fwd * (L / 2 + 0.02)  # the head's face towards the approach
            if np.dot(c[:2] - face, -fwd) <= 0:
                continue
            st = int(state[light])
            zm, dz = 0.5 * (z0 + z1), 0.3 * (z1 - z0)
            pw = np.array([[face[0], face[1], zm + dz], [face[0], face[1], zm], [face[0], face[1], zm - dz]])
            pc = (pw - c) @ R.T
            if (pc[:, 2] < NEAR).any():
                continue
            uv = self._to_px(pc)
            rp = max(int(self.f * 0.12 / pc[0, 2] * (1 << SHIFT)), 1 << SHIFT)
            for i, lamp_state in enumerate((2, 1, 0)):  # red on top, then yellow, green
                col = LAMP_ON[lamp_state] if lamp_state == st else LAMP_OFF[i]
                cv2.circle(out, (int(uv[i, 0]), int(uv[i, 1])), rp, (*col, 0), -1, cv2.LINE_8, SHIFT)
