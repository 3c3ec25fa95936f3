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
  and rear lights, walkers) culled to the view and MAX_DISTANCE, every point (box corners, windows, crowns,
  lamps, rear lights) projected in one numpy pass, faces back-face culled, clipped at the near plane where they
  cross it, and painted far to near (painter's algorithm on each object's closest footprint point), hazed with
  distance. The static set is culled with a margin and reused while the camera stays near where it was culled;
  vehicles and walkers are point templates in their own frame. Per-frame cost is mostly numpy's per-call cost
  (the arrays are small), so the work is grouped into few, larger calls.
A fourth channel, drawn alongside, says per pixel what it shows: 0 an object, 1..250 ground (how
wet a surface gets and how much it reflects: grass low, road high, puddles highest), 255 sky. The weather augmentation
(carlalite_env/sensors/weather.py) uses it for wet roads and sunset skies. observe draws in the episode
weather's light and sky (its colour grade folded into the ground texture, the sky panorama and the colour
tables once per episode), so the augmentation skips those two full-frame passes (lit=True).
"""
from __future__ import annotations

import functools
import itertools
import math

import cv2
import numpy as np
from numba import njit

from ..render import MapCanvas
from ..world.geometry import DS, offset
from ..world.town import CROSSWALK_DEPTH, Town
from ..world.traffic import VEHICLE_COLORS
from .raster import DrawList
from .weather import SKY_NOON, WeatherAugmentation, rgba_grade

GROUND_PPM = 6.0  # [px/m] ground texture (a 3.5 m lane is 21 texels; markings 1 texel)
MIP_FACTOR = 4  # the far band samples a texture this many times coarser
MIP_SPLIT_M = 25.0  # [m] ground farther than this comes from the coarse texture
HALF_RES_M = 10.0  # [m] ground nearer than this is warped at half resolution and upscaled (the texture is
# magnified about 2x there, so the half-resolution samples lose next to nothing)
MAX_DISTANCE = 90.0  # [m] objects beyond this are not drawn (fully hazed there)
HAZE_START = 25.0  # [m] haze begins here and is complete at MAX_DISTANCE
NEAR = 0.2  # [m] near clipping plane
WINDOW_MAX_M = 50.0  # [m] building windows drawn up to this distance
SHIFT = 4  # sub-pixel bits for cv2 drawing
CULL_REUSE_M = 3.0  # [m] the culled static set is widened by this and kept while the camera moves less
CULL_REUSE_RAD = np.radians(3.0)  # [rad] ... and turns less than this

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


@functools.lru_cache(maxsize=4)
def graded_ground_texture(town: Town, grade: tuple):
    """ground_texture's fine and coarse textures under a colour grade (3 x 4: per channel a row of gains and an
    offset, as WeatherAugmentation.grade), the surface channel kept. Kept for a few (town, grade) pairs: grading
    a town costs 10-50 ms, once per episode otherwise."""
    tex, coarse, _ = ground_texture(town)
    m = rgba_grade(grade)
    return cv2.transform(tex, m), cv2.transform(coarse, m)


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


def _clip255(x):
    return np.minimum(np.maximum(x, 0.0, out=x), 255.0, out=x)


def _clip_near(poly, near: float = NEAR):
    """Sutherland-Hodgman clip of a camera-frame polygon (list of (x, y, z)) to z >= near (plain floats: the
    polygons are a handful of points, where numpy's per-call cost would dominate)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ia, ib = a[2] >= near, b[2] >= near
        if ia:
            out.append(a)
        if ia != ib:
            t = (near - a[2]) / (b[2] - a[2])
            out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), near))
    return out


# dynamic objects as point templates in their owner's frame, x = ax * length + bx, y = ay * width + by, z; one
# row per owner type (0 a vehicle: wheels, body, cabin and its two rear lights; 1 a walker: legs, torso, head)
def _owner_templates():
    def boxes(spec):  # [(length a, b, centre x a), (width a, b), (z0, z1)] per box -> columns of its 8 corners
        cols = [[], [], [], [], []]
        for (la, lb, cxa), (wa, wb), (z0, z1) in spec:
            for col, v in zip(cols, (_CX * la + cxa, _CX * lb, _CY * wa, _CY * wb, z0 + _CZ * (z1 - z0))):
                col.extend(v)
        return cols
    veh = boxes([((1.0, -0.5, 0.0), (1.0, -0.15), (0.0, 0.35)),  # wheels
                 ((1.0, 0.0, 0.0), (1.0, 0.0), (0.3, 0.95)),  # body
                 ((0.52, 0.0, -0.08), (0.9, 0.0), (0.95, 1.5))])  # cabin, a little back
    off = [0.08, 0.45, 0.45, 0.08]
    for sgn in (1, -1):  # rear lights 0.02 m behind the back face, inset from the sides
        for col, v in zip(veh, ([-0.5] * 4, [-0.02] * 4, [0.5 * sgn] * 4, [-sgn * o for o in off],
                                [0.72, 0.72, 0.86, 0.86])):
            col.extend(v)
    wlk = boxes([((0.0, 0.26, 0.0), (0.0, 0.40), (0.0, 0.85)), ((0.0, 0.28, 0.0), (0.0, 0.48), (0.85, 1.5)),
                 ((0.0, 0.22, 0.0), (0.0, 0.20), (1.52, 1.75))])
    for col in wlk:  # padded to the vehicle's 32 points
        col.extend([col[-1]] * 8)
    return np.array([veh, wlk]).transpose(1, 0, 2)  # (5: ax bx ay by z, 2 types, 32)


OWNER_PTS = 32
TPL = _owner_templates()
TPL_CX = np.array([[0.0, 0.0, -0.08], [0.0, 0.0, 0.0]])  # box centres along the owner [x length]
TPL_HL = np.array([[[0.5, 0.5, 0.26], [-0.25, 0.0, 0.0]], [[0.0] * 3, [0.13, 0.14, 0.11]]])  # a * length + b
TPL_HW = np.array([[[0.5, 0.5, 0.45], [-0.075, 0.0, 0.0]], [[0.0] * 3, [0.20, 0.24, 0.10]]])  # a * width + b
TPL_TOP = np.array([[0.35, 0.95, 1.5], [0.85, 1.5, 1.75]])
TPL_KIND = np.array([[K_WHEELS, K_VEHICLE, K_CABIN], [K_WALKER] * 3])
# per-face base colour of an owner's boxes: a * the box's colour + b (a car's cabin sides are glass)
TPL_COL_A = np.ones((2, 3, 5, 1))
TPL_COL_A[0, 2, :4] = 0.2
TPL_COL_B = np.zeros((2, 3, 5, 3))
TPL_COL_B[0, 2, :4] = 0.8 * np.array([52.0, 66.0, 80.0])
SHADE_BINS = 1024
_LOOK_SERIAL = itertools.count()  # keys of what a camera keeps between frames drawn in one look


def face_shade(yaw):
    """Shade (..., 5) of a box's faces (FACES order) for its yaw: ambient + sun, a little extra on the sides so box
    edges read."""
    cs, sn = np.cos(yaw), np.sin(yaw)
    z = np.zeros_like(cs)
    nx = np.stack([cs, -cs, -sn, sn, z], -1)
    ny = np.stack([sn, -sn, cs, -cs, z], -1)
    shade = 0.5 + 0.5 * np.maximum(nx * SUN[0] + ny * SUN[1] + SUN[2] * np.array([0, 0, 0, 0, 1.0]), 0)
    return shade - np.array([0.04, 0.06, 0.0, 0.02, 0.0])


SHADE_LUT = face_shade(np.arange(SHADE_BINS) * (2 * np.pi / SHADE_BINS))  # moving boxes: shade by yaw bin



# one row of floats per static box, so that a culled set is gathered in one call
R_CORNERS, R_FCOL, R_SHADE, R_LOC, R_LIM = 0, 24, 39, 44, 50
REC = 53


def box_records(boxes: np.ndarray, color: np.ndarray) -> np.ndarray:
    """Boxes (N, 7: cx, cy, yaw, length, width, z0, z1) with colours (N, 3) -> rows (N, REC): world corners (8 x 3,
    as _CX/_CY/_CZ), sun-lit face colours (5 x 3, FACES order), face shade (5), the map of the world ground point
    (x, y, 1) into the box frame (2 x 3), half length, half width, top [m]."""
    n = len(boxes)
    rec = np.empty((n, REC))
    cx, cy, yw, L, Wd, z0, z1 = boxes.T
    cs, sn = np.cos(yw), np.sin(yw)
    ax, ay = _CX * L[:, None], _CY * Wd[:, None]
    cor = rec[:, R_CORNERS:R_FCOL].reshape(n, 8, 3)
    cor[..., 0] = cx[:, None] + cs[:, None] * ax - sn[:, None] * ay
    cor[..., 1] = cy[:, None] + sn[:, None] * ax + cs[:, None] * ay
    cor[..., 2] = z0[:, None] + _CZ * (z1 - z0)[:, None]
    shade = face_shade(yw)
    rec[:, R_SHADE:R_LOC] = shade
    rec[:, R_FCOL:R_SHADE] = (color[:, None, :] * shade[..., None]).reshape(n, 15)
    # the camera in the box frame: back-face culling and the closest footprint point
    rec[:, R_LOC:R_LIM] = np.column_stack([cs, sn, -(cs * cx + sn * cy), -sn, cs, sn * cx - cs * cy])
    rec[:, R_LIM], rec[:, R_LIM + 1], rec[:, R_LIM + 2] = L / 2, Wd / 2, z1
    return rec


@functools.lru_cache(maxsize=8)
def static_records(town: Town):
    """box_records of the static boxes, their bounding spheres (centres (N, 3), radii (N,)), the lamps as points
    (stop-sign plates: 8 points, light heads: 3 lamps) and tree crowns (N, 7: x, y, z, radius, r, g, b)."""
    s = static_objects(town)
    b = s["boxes"]
    rec = box_records(b, s["color"])
    radius = 0.5 * np.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2 + (b[:, 6] - b[:, 5]) ** 2)
    centre = np.column_stack([b[:, 0], b[:, 1], 0.5 * (b[:, 5] + b[:, 6])])
    lamps = {}  # group -> [(light index or -1, points (k, 3), facing normal (2,), face point (2,))]
    for gi, bi, light, pos, h in s["lamps"]:
        fwd = np.array([np.cos(h), np.sin(h)])
        if light < 0:  # stop sign: an octagon facing the approach (its back is grey)
            ang = np.arange(8) * np.pi / 4 + np.pi / 8
            side = np.array([np.sin(h), -np.cos(h)])
            pw = np.column_stack([pos[0] + side[0] * 0.42 * np.cos(ang), pos[1] + side[1] * 0.42 * np.cos(ang),
                                  pos[2] + 0.42 * np.sin(ang)])
            face = pos[:2]
        else:  # a light head: red, yellow, green lamps on its face towards the approach
            cx, cy, yw, L, Wd, z0, z1 = b[bi]
            face = np.array([cx, cy]) - fwd * (L / 2 + 0.02)
            zm, dz = 0.5 * (z0 + z1), 0.3 * (z1 - z0)
            pw = np.array([[face[0], face[1], zm + dz], [face[0], face[1], zm], [face[0], face[1], zm - dz]])
        lamps.setdefault(gi, []).append((light, pw, -fwd, face))
    crown = np.zeros((len(b), 7))
    for bi in np.flatnonzero(s["kind"] == K_TREE):
        crown[bi] = s["crowns"][s["group"][bi]]
    return rec, centre, radius, lamps, crown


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
@njit(cache=True, nogil=True)
def _agents_in_view(tab, xy, hd, cam_xy, cam_fwd, tan_h, c, shade_lut, b15):
    """_dynamic's work on the agent table (see _agent_table for its columns) in one compiled pass: the agents in
    view (within their max distance and the horizontal field of view, by their radius), their template points
    placed in the world, per box its F row (half sizes, top, face shades, shaded face colours plus the grade's
    offset b15), the camera in each box's frame, box kinds; per owner its type and agent index. None if no agent
    is in view."""
    f0, f1 = cam_fwd[0], cam_fwd[1]
    iv = []
    for a in range(len(tab)):
        dx, dy = xy[a, 0] - cam_xy[0], xy[a, 1] - cam_xy[1]
        fwd, lat = dx * f0 + dy * f1, dx * f1 - dy * f0
        if fwd > tab[a, 157] and fwd * fwd + lat * lat < tab[a, 158] and abs(lat) < fwd * tan_h + tab[a, 159]:
            iv.append(a)
    n = len(iv)
    if n == 0:
        return None
    pts = np.empty((n * OWNER_PTS, 3))
    F = np.empty((3 * n, 23))
    loc = np.empty((3 * n, 2))
    kinds = np.empty(3 * n, np.int64)
    typ = np.empty(n, np.int64)
    for o in range(n):
        a = iv[o]
        cs, sn = np.cos(hd[a]), np.sin(hd[a])
        X, Y = xy[a, 0], xy[a, 1]
        for q in range(OWNER_PTS):  # template x + iy rotated by the heading, then placed
            tx, ty = tab[a, 2 * q], tab[a, 2 * q + 1]
            pts[o * OWNER_PTS + q, 0] = tx * cs - ty * sn + X
            pts[o * OWNER_PTS + q, 1] = tx * sn + ty * cs + Y
            pts[o * OWNER_PTS + q, 2] = tab[a, 64 + q]
        ux, uy = c[0] - X, c[1] - Y  # the camera in the owner's frame: (c - xy) e^{-i heading}
        u_re, u_im = ux * cs - uy * -sn, ux * -sn + uy * cs
        shade = shade_lut[np.int64(hd[a] * (SHADE_BINS / (2 * np.pi))) % SHADE_BINS]
        for bx in range(3):
            r = 3 * o + bx
            loc[r, 0], loc[r, 1] = u_re + tab[a, 105 + bx], u_im
            for j in range(3):
                F[r, j] = tab[a, 96 + 3 * bx + j]
            for f in range(5):
                F[r, 3 + f] = shade[f]
                for ch in range(3):
                    F[r, 8 + 3 * f + ch] = tab[a, 108 + 15 * bx + 3 * f + ch] * shade[f] + b15[3 * f + ch]
            kinds[r] = np.int64(tab[a, 153 + bx])
        typ[o] = np.int64(tab[a, 156])
    return pts, F, loc, kinds, typ, np.array(iv, np.int64)


@njit(cache=True, nogil=True)
def _project_and_cull(pts, c, R, fs, off, loc, F, kind, gid, gstart, cb, haze_col):
    """The projection and painter's bookkeeping of _draw_objects in one pass (numpy's ~25 small array ops cost
    more than their arithmetic). pts (N, 3) world points; fs = f 2^SHIFT; off: pixel offset (fixed point); per box
    (M): the camera in its frame (loc), F rows (half length, half width, top, shades, face colours), kind, group,
    first point (cb); gstart: first box of each group (boxes of a group are consecutive).

    Returns camera-frame points pc (N, 3), pixels px (N, 2) int64 fixed point, and per face that shows: box bb,
    face ff, point rows fidx (n, 4), wholly in front of the near plane (inside), colour (n, 3) int64, sort key;
    per group its key and distance gmin; per box its group's distance gk and haze share hz."""
    N, M, G = len(pts), len(F), len(gstart)
    pc = np.empty((N, 3))
    px = np.empty((N, 2), np.int64)
    for i in range(N):
        d0, d1, d2 = pts[i, 0] - c[0], pts[i, 1] - c[1], pts[i, 2] - c[2]
        for j in range(3):
            pc[i, j] = R[j, 0] * d0 + R[j, 1] * d1 + R[j, 2] * d2
        s = fs / max(pc[i, 2], NEAR)  # points nearer than NEAR: nonsense pixels, drawn only through _clipped_px
        px[i, 0] = np.int64(pc[i, 0] * s + off[0])
        px[i, 1] = np.int64(pc[i, 1] * s + off[1])
    # the camera's distance to each box's footprint; a group's distance is its nearest box's
    gmin = np.full(G, np.inf)
    for b in range(M):
        dx = max(abs(loc[b, 0]) - F[b, 0], 0.0)
        dy = max(abs(loc[b, 1]) - F[b, 1], 0.0)
        gmin[gid[b]] = min(gmin[gid[b]], np.sqrt(dx * dx + dy * dy))
    rank = np.empty(G, np.int64)
    rank[np.argsort(-gmin, kind="mergesort")] = np.arange(G)  # far to near, ties in group order
    span = 5 * M + 1
    gkey = 4 * (rank * span + 5 * M)
    gk = np.empty(M)
    hz = np.empty(M)
    for b in range(M):
        gk[b] = gmin[gid[b]]
        t = min(max((gk[b] - HAZE_START) * (1.0 / (MAX_DISTANCE - HAZE_START)), 0.0), 1.0)
        hz[b] = t * t * (3 - 2 * t)
    n_max = 5 * M
    bb = np.empty(n_max, np.int64)
    ff = np.empty(n_max, np.int64)
    fidx = np.empty((n_max, 4), np.int64)
    inside = np.empty(n_max, np.bool_)
    colors = np.empty((n_max, 3), np.int64)
    fkey = np.empty(n_max, np.int64)
    min_cross = 0.5 * (1 << 2 * SHIFT)  # faces under a quarter pixel are not worth drawing
    n = 0
    for b in range(M):
        g = gk[b]
        if g >= MAX_DISTANCE or (kind[b] == K_WHEELS and g > 30.0):  # no far wheels
            continue
        lx, ly, hl, hw = loc[b, 0], loc[b, 1], F[b, 0], F[b, 1]
        for f in range(5):  # back-face culling: the camera on the outer side of the face's plane
            if not ((f == 0 and lx > hl) or (f == 1 and lx < -hl) or (f == 2 and ly > hw) or (f == 3 and ly < -hw)
                    or (f == 4 and F[b, 2] < c[2])):
                continue
            zmin, zmax = np.inf, -np.inf
            for q in range(4):
                r = cb[b] + FACES[f, q]
                fidx[n, q] = r
                zmin = min(zmin, pc[r, 2])
                zmax = max(zmax, pc[r, 2])
            if zmax < NEAR:
                continue
            ins = zmin >= NEAR
            if ins:  # area of a quad: half its diagonals' cross
                p0, p1, p2, p3 = fidx[n, 0], fidx[n, 1], fidx[n, 2], fidx[n, 3]
                cross = (float(px[p2, 0] - px[p0, 0]) * float(px[p3, 1] - px[p1, 1])
                         - float(px[p2, 1] - px[p0, 1]) * float(px[p3, 0] - px[p1, 0]))
                if abs(cross) <= min_cross:
                    continue
            h = hz[b]
            for k in range(3):  # the sun-lit face colour, hazed by the group's distance
                colors[n, k] = np.int64(min(max(F[b, 8 + 3 * f + k] * (1 - h) + haze_col[k] * h, 0.0), 255.0))
            bb[n], ff[n], inside[n] = b, f, ins
            fkey[n] = 4 * (rank[gid[b]] * span + b * 5 + f)
            n += 1
    return pc, px, bb[:n], ff[:n], fidx[:n], inside[:n], colors[:n], fkey[:n], gkey, gmin, gk, hz


@njit(cache=True, nogil=True)
def _windows(keys, bb, ff, inside, kind, gk, hz, F, win, glass, grade_b, haze_col, z, px):
    """The window quads of the building faces that show (within WINDOW_MAX_M): per quad its key (its face's),
    its 4 pixels, and the glass colour, shaded as its face, graded (grade_b: the grade's offset; glass holds the
    linear part) and hazed. A face crossing the near plane keeps only the windows wholly in front."""
    n = 0
    for k in range(len(bb)):
        b, f = bb[k], ff[k]
        if kind[b] == K_BUILDING and f < 4 and gk[b] < WINDOW_MAX_M:
            n += (win[b * 4 + f, 1] - win[b * 4 + f, 0]) // 4
    wk = np.empty(n, np.int64)
    wp = np.empty((4 * n, 2), np.int64)
    wc = np.empty((n, 3), np.int64)
    m = 0
    for k in range(len(bb)):
        b, f = bb[k], ff[k]
        if not (kind[b] == K_BUILDING and f < 4 and gk[b] < WINDOW_MAX_M):
            continue
        p0, p1 = win[b * 4 + f, 0], win[b * 4 + f, 1]
        if p1 <= p0:
            continue
        h, shade = hz[b], 0.6 + 0.4 * F[b, 3 + f]
        c0 = min(max((glass[b, 0] * shade + grade_b[0]) * (1 - h) + haze_col[0] * h, 0.0), 255.0)
        c1 = min(max((glass[b, 1] * shade + grade_b[1]) * (1 - h) + haze_col[1] * h, 0.0), 255.0)
        c2 = min(max((glass[b, 2] * shade + grade_b[2]) * (1 - h) + haze_col[2] * h, 0.0), 255.0)
        for q in range(p0, p1, 4):
            if not inside[k] and min(min(z[q], z[q + 1]), min(z[q + 2], z[q + 3])) < NEAR:
                continue
            wk[m] = keys[k]
            for j in range(4):
                wp[4 * m + j, 0] = px[q + j, 0]
                wp[4 * m + j, 1] = px[q + j, 1]
            wc[m, 0], wc[m, 1], wc[m, 2] = np.int64(c0), np.int64(c1), np.int64(c2)
            m += 1
    return wk[:m], wp[:4 * m], wc[:m]


@njit(cache=True, nogil=True)
def _crowns(keys, near, crown, crown_col, tree_gid, a0, pc, px, fs, haze_col):
    """Tree crowns as discs (DrawList.discs arguments): per tree in a near group, in front of the camera, its
    crown (a sphere seen as a disc of radius f r / z) and a lit cap on its upper left, hazed by its distance."""
    n = len(crown)
    dk = np.empty(2 * n, np.int64)
    dc = np.empty((2 * n, 2), np.int64)
    dr = np.empty(2 * n, np.int64)
    col = np.empty((2 * n, 3), np.int64)
    m = 0
    for t in range(n):
        i = a0 + t
        zc = pc[i, 2]
        r = np.int64(fs * crown[t, 3] / max(zc, NEAR))
        g = tree_gid[t]
        if not (near[g] and zc > 0.5 * crown[t, 3] and r > 0):
            continue
        d = np.sqrt(pc[i, 0] ** 2 + pc[i, 1] ** 2 + pc[i, 2] ** 2)
        h = min(max((d - HAZE_START) * (1.0 / (MAX_DISTANCE - HAZE_START)), 0.0), 1.0)
        h = h * h * (3 - 2 * h)
        for j in range(2):  # the crown (dark), then its lit cap
            dk[m] = keys[g]
            for k in range(3):
                col[m, k] = np.int64(min(max(crown_col[t, 3 * j + k] * (1 - h) + haze_col[k] * h, 0.0), 255.0))
            if j == 0:
                dc[m, 0], dc[m, 1], dr[m] = px[i, 0], px[i, 1], r
            else:
                dc[m, 0], dc[m, 1], dr[m] = px[i, 0] - r // 6, px[i, 1] - r // 5, max(np.int64(r * 0.68), 1)
            m += 1
    return dk[:m], dc[:m], dr[:m], col[:m]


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
        near = np.flatnonzero(dist < HALF_RES_M)  # an even count of rows at the bottom
        n_half = 2 * (min(len(near), H - self.split_row) // 2)
        self.half_row = H - n_half
        self.row_haze = self.haze(dist).astype(np.float32)
        # ground haze by row as uint8 maps (out * keep / 255 + add), the surface channel kept
        hz = np.flatnonzero((self.row_haze > 0.01) & (rows > self.ground_row))
        self._haze_keep = None
        if len(hz):
            self._haze_r0, self._haze_r1 = int(hz[0]), int(hz[-1]) + 1
            a = self.row_haze[self._haze_r0:self._haze_r1, None, None]
            keep = np.empty((len(a), W, 4))
            keep[..., :3], keep[..., 3] = 255 * (1 - a), 255
            self._haze_keep = np.round(keep).astype(np.uint8)
            self._haze_a = a  # (rows, 1, 1) share of haze colour per hazed row
        # sky panorama: one column per 1/f rad of heading; the frame's columns sample it at atan((u - cx) / f)
        self.pan_w = int(round(2 * np.pi * self.f))
        self.col_angle = np.arctan((np.arange(W) + 0.5 - self.cx) / self.f)
        self.weather = None
        self._town = None
        self._look = self._clean = self._lit = None
        self.step = 0

    # ------------------------------------------------------------------ geometry
    @staticmethod
    def haze(d):
        """Share of haze colour at distance d [m]: none before HAZE_START, complete at MAX_DISTANCE."""
        t = (np.asarray(d, float) - HAZE_START) * (1.0 / (MAX_DISTANCE - HAZE_START))
        t = np.minimum(np.maximum(t, 0.0), 1.0)  # np.clip's Python wrapper costs more than the math here
        return t * t * (3 - 2 * t)

    def pose(self, world):
        """Camera centre (3,) in the world and rotation R (3, 3) world -> camera (rows: right, down, forward)."""
        x, y = world.ego.position.tolist()
        h = float(world.ego.heading)
        ch, sh = math.cos(h), math.sin(h)  # scalars: math, not numpy (a fifth of the time)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        c = np.array([x + self.mount_x * ch, y + self.mount_x * sh, self.mount_z])
        # rows: right (sh, -ch, 0), down (-up), forward (ch cp, sh cp, sp); up = (-ch sp, -sh sp, cp)
        return c, np.array([[sh, -ch, 0.0], [ch * sp, sh * sp, -cp], [ch * cp, sh * cp, sp]])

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
        self._lit = self._make_look(self.weather)

    def after_step(self, env):
        self.step = int(getattr(env, "_steps", self.step + 1))

    def observe(self, env) -> np.ndarray:
        frame = self.render_labelled(env.world, lit=True)
        rgb, label = cv2.cvtColor(frame, cv2.COLOR_RGBA2RGB), frame[..., 3]
        return self.weather(rgb, self.step, surface=label, yaw=float(env.world.ego.heading), lit=True)

    def render(self, world) -> np.ndarray:
        """The clean frame (H, W, 3) uint8 RGB: ClearNoon, no augmentation."""
        return cv2.cvtColor(self.render_labelled(world), cv2.COLOR_RGBA2RGB)

    # -------------------------------------------------------------------- rendering
    # -------------------------------------------------------------------- rendering
    def _prepare(self, town):
        if self._town is town:
            return
        self._town = town
        self.tex, self.tex_coarse, self.canvas = ground_texture(town)
        self.static = static_objects(town)
        self._s_rec, self._s_centre, self._s_radius, self._s_lamps, self._s_crown = static_records(town)
        self._win_pts, self._win_start, self._win_color = building_windows(town)
        self._static_set = None
        self._agents = None
        # the ground bands and the fixed factors of their homographies: texture pixel -> world, and cv2's
        # pixel-centre convention in the band's rows (a half-resolution band's pixel i covers rows r0 + 2i, +1)
        cv = self.canvas
        self._bands = []
        self._ground_key = None
        for fine, scale, r0, r1, half in ((False, MIP_FACTOR, self.ground_row, self.split_row, False),
                                          (True, 1, self.split_row, self.half_row, False),
                                          (True, 1, self.half_row, self.height, True)):
            if r1 > r0:
                ppm = cv.ppm / scale
                A = np.array([[1 / ppm, 0, cv.x0 + 0.5 / ppm], [0, -1 / ppm, cv.y1 - 0.5 / ppm], [0, 0, 1]])
                if half:
                    T = np.array([[0.5, 0, -0.5], [0, 0.5, -0.5 * (r0 + 1)], [0, 0, 1]])
                    buf = np.empty(((r1 - r0) // 2, self.width // 2, 4), np.uint8)
                else:
                    T, buf = np.array([[1, 0, -0.5], [0, 1, -0.5 - r0], [0, 0, 1]]), None
                self._bands.append((fine, T, A, r0, r1, buf))
        self._clean = self._make_look()
        self._lit = None

    def _make_look(self, weather=None):
        """The colours a frame is drawn in: the clean ones (ClearNoon), or a weather's light and sky folded in
        (its grade is affine, so grading the ground texture, the sky panorama, the colour tables and the haze
        colour once gives the graded frame: warps and haze blends are convex combinations). Draw colours carry
        +0.5 so that int() rounds, as cv2.transform did on the frame."""
        town = self._town
        look = dict(serial=next(_LOOK_SERIAL), town=town, sky={}, tex=self.tex, coarse=self.tex_coarse, A=None, b=np.zeros(3))
        if weather is not None and not weather.grade_identity:
            A, b = weather.grade[:, :3].astype(float), weather.grade[:, 3].astype(float) + 0.5
            look.update(A=A, b=b)
            look["tex"], look["coarse"] = graded_ground_texture(town, tuple(weather.grade.ravel().tolist()))
        lin = (lambda x: np.asarray(x, float)) if look["A"] is None else (lambda x: np.asarray(x, float) @ look["A"].T)
        g = lambda x: lin(x) + look["b"]  # noqa: E731  the grade of colours (..., 3)
        look["lin"], look["grade"] = lin, g
        rgb = lambda c: tuple(np.clip(g(c), 0, 255).astype(int).tolist())  # noqa: E731
        look["haze"] = g(HAZE)
        look["border"] = (*rgb(COL_GRASS.astype(int)), RESP_GRASS)  # as the graded texture (rounded)
        if self._haze_keep is not None:  # the ground's haze: the graded haze colour, rounded once
            add = np.zeros((len(self._haze_a), self.width, 4))
            add[..., :3] = (look["haze"] - (0.0 if look["A"] is None else 0.5)) * self._haze_a
            look["haze_add"] = np.round(add).astype(np.uint8)
        look["rear"] = (g([255, 40, 40]), g([150, 20, 25]))
        look["stop"] = (g([200, 25, 30]), g([150, 150, 150]))
        look["outline"] = rgb((235, 235, 235))
        look["lamp_on"] = {k: rgb(v) for k, v in LAMP_ON.items()}
        look["lamp_off"] = tuple(rgb(v) for v in LAMP_OFF)
        # static face colours (N, 15) and crown colours (dark, lit), graded
        n = len(self._s_rec)
        look["s_fcol"] = self._s_rec[:, R_FCOL:R_SHADE] if look["A"] is None else \
            g(self._s_rec[:, R_FCOL:R_SHADE].reshape(n, 5, 3)).reshape(n, 15)
        cc = self._s_crown[:, 4:]
        look["s_crown"] = np.column_stack([g(0.72 * cc), g(cc)])
        look["s_glass"] = lin(self._win_color)
        look["weather"] = weather
        look["b15"] = np.tile(look["b"], 5)
        return look

    def _sky(self, yaw):
        """The sky panorama (ground_row, pan_w) of RGBA pixels as uint32 and the panorama column of each image
        column at this heading (whole columns; wrap them modulo pan_w)."""
        cache = self._look["sky"]
        if "pan" not in cache:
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
            pan = np.clip(pan, 0, 255).astype(np.uint8)
            wt = self._look["weather"]
            if wt is not None and not wt.identity:  # the weather's light and sky, as it would grade the frame
                pan = wt.sky(wt.grade_image(pan))
            # RGBA pixels as one uint32 each: a column gather moves 4-byte items (~10x faster than 4 uint8 planes)
            cache["pan"] = np.dstack([pan, np.full(pan.shape[:2], LABEL_SKY, np.uint8)]).view(np.uint32)[..., 0]
            cache["cols"] = np.round(self.col_angle * self.f).astype(np.int64)
        k = int(round(yaw * self.f))
        if cache.get("key") != k:
            cache["key"], cache["ncols"] = k, k - cache["cols"]
        return cache["pan"], cache["ncols"]

    def _ground(self, out, R, c):
        """Warp the ground texture into rows ground_row..H of out (three distance bands), then haze it by row; the
        rows are kept and reused while the camera has not moved (the ego waits at a light)."""
        look = self._look
        key = (c.tobytes(), R.tobytes(), look["serial"])
        if key == self._ground_key:
            out[self.ground_row:] = self._ground_rows
            return
        # world ground plane -> image
        Hw = self.K @ np.column_stack([R[:, 0], R[:, 1], -R @ c])
        W = self.width
        border = look["border"]
        for fine, T, A, r0, r1, buf in self._bands:
            tex = look["tex"] if fine else look["coarse"]
            flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
            if buf is None:
                cv2.warpPerspective(tex, _inv3(T @ Hw @ A), (W, r1 - r0), dst=out[r0:r1], flags=flags,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=border)
            else:
                cv2.warpPerspective(tex, _inv3(T @ Hw @ A), buf.shape[1::-1], dst=buf, flags=flags,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=border)
                cv2.resize(buf, (W, r1 - r0), dst=out[r0:r1], interpolation=cv2.INTER_LINEAR)
        if self._haze_keep is not None:  # out * keep / 255 + add, in place; the surface channel kept
            rows = out[self._haze_r0:self._haze_r1]
            cv2.multiply(rows, self._haze_keep, dst=rows, scale=1 / 255)
            cv2.add(rows, look["haze_add"], dst=rows)
        self._ground_key, self._ground_rows = key, out[self.ground_row:].copy()

    def _in_view(self, xy, max_d, radius):
        """Indices of ground positions (N, 2) whose disc of radius [m] may show: within max_d, inside the
        horizontal field of view (the camera's yaw is the ego heading; pitch does not change it)."""
        d = xy - self._cam_xy
        fwd = d @ self._cam_fwd
        lat = d @ np.array([self._cam_fwd[1], -self._cam_fwd[0]])
        ok = (fwd > -radius) & (fwd * fwd + lat * lat < (max_d + radius) ** 2)
        ok &= np.abs(lat) < fwd * self._tan_h + radius * self._sec_h
        return np.flatnonzero(ok)

    def _agent_table(self, tr, wk):
        """Per agent (vehicles, then walkers) what does not change in an episode, one row each so that the agents
        in view are gathered in one call: template points in the owner's frame as complex x + iy (32), their z
        (32), per box half length, half width, top (3 x 3), box centre along the owner (3), base face colours
        (3 x 15), kinds (3); and the in-view test terms (-radius, (max_d + radius)^2, radius * sec_h). Rebuilt when
        the traffic arrays change (a vehicle added)."""
        key = (id(tr.length), id(tr.width), id(tr.color), tr.n, wk.n, self._look["serial"])
        if self._agents is not None and self._agents[0] == key:
            return self._agents[1]
        nv, nw = tr.n, wk.n
        n = nv + nw
        typ = np.repeat([0, 1], [nv, nw])
        L = np.concatenate([tr.length, np.ones(nw)])[:, None]
        Wd = np.concatenate([tr.width, np.ones(nw)])[:, None]
        iw = np.arange(nw)
        col = np.empty((n, 3, 3))
        col[:nv, 0] = 25.0
        col[:nv, 1:] = VEHICLE_COLORS[tr.color][:, None]
        col[nv:, 0], col[nv:, 1], col[nv:, 2] = WALKER_TROUSERS[iw % 5], WALKER_SHIRTS[iw % 10], WALKER_SKIN[(iw // 7) % 4]
        ax, bx, ay, by, z = TPL[:, typ]
        hl, hw = TPL_HL[typ], TPL_HW[typ]
        rad = np.where(typ == 0, 3.5, 1.0)
        max_d = np.where(typ == 0, MAX_DISTANCE, 0.7 * MAX_DISTANCE)
        tab = np.column_stack([
            ((L * ax + bx) + 1j * (Wd * ay + by)).view(np.float64),  # 64: complex template, interleaved
            z,  # 32
            np.stack([L * hl[:, 0] + hl[:, 1], Wd * hw[:, 0] + hw[:, 1], TPL_TOP[typ]], -1).reshape(n, 9),
            -TPL_CX[typ] * L,  # 3
            self._look["lin"](col[:, :, None] * TPL_COL_A[typ] + TPL_COL_B[typ]).reshape(n, 45),
            TPL_KIND[typ], typ, -rad, (max_d + rad) ** 2, rad * self._sec_h]) if n else np.zeros((0, 160))
        self._agents = (key, tab, (tr.length, tr.width, tr.color))  # the arrays held: their ids stay unique
        return tab

    def _dynamic(self, world, c):
        """Vehicles (wheels, body, cabin, rear lights) and walkers (legs, torso, head) in view: their points (n * 32, 3),
        per box [half length, half width, top, face shade (5), face colour (5 x 3)] (3n, 23), the camera in each
        box's frame (3n, 2), box kinds (3n,), and per owner its type (0 vehicle, 1 walker) and agent index
        (vehicles first: a vehicle's agent index is its traffic index)."""
        tr, wk = world.traffic, world.walkers
        tab = self._agent_table(tr, wk)
        if not len(tab):
            return None
        if not wk.n:
            xy, hd = tr.xy, tr.heading
        elif not tr.n:
            xy, hd = wk.xy, wk.heading
        else:
            xy, hd = np.concatenate([tr.xy, wk.xy]), np.concatenate([tr.heading, wk.heading])
        return _agents_in_view(tab, xy, hd, self._cam_xy, self._cam_fwd, self._tan_h, c, SHADE_LUT, self._look["b15"])

    def render_labelled(self, world, lit: bool = False) -> np.ndarray:
        """(H, W, 4) uint8: RGB and the surface channel (0 object, 1..250 ground response, 255 sky). lit: drawn in
        the light and sky of the weather of the last reset (WeatherAugmentation(..., lit=True) adds the rest);
        otherwise the clean (ClearNoon) colours."""
        self._prepare(world.town)
        if lit and (self._lit is None or self._lit["town"] is not world.town):
            self._lit = self._make_look(self.weather)
        self._look = self._lit if lit else self._clean
        c, R = self.pose(world)
        yaw = float(world.ego.heading)
        self._cam_xy, self._cam_fwd = c[:2], np.array([np.cos(yaw), np.sin(yaw)])
        out = np.empty((self.height, self.width, 4), np.uint8)
        if self.ground_row > 0:
            pan, cols = self._sky(yaw)
            np.take(pan, cols, axis=1, out=out.view(np.uint32)[:self.ground_row, :, 0], mode="wrap")
        self._ground(out, R, c)
        self._draw_objects(out, world, R, c, yaw)
        return out

    def _static_view(self, R, c, yaw):
        """The static boxes that may show (whole groups: a tree's trunk and crown, a light's pole and heads stay
        together) and what drawing them needs, their points (corners, crowns, lamps, windows) in one array; kept
        while the camera stays within CULL_REUSE_M and CULL_REUSE_RAD of the pose it was culled at (the cull is
        widened by that much)."""
        v = self._static_set
        look = self._look
        if v is not None and v["look"] is look and (c[0] - v["c"][0]) ** 2 + (c[1] - v["c"][1]) ** 2 < CULL_REUSE_M ** 2 \
                and abs((yaw - v["yaw"] + np.pi) % (2 * np.pi) - np.pi) < CULL_REUSE_RAD:
            return v
        s = self.static
        d = (self._s_centre - c) @ R.T
        rad = self._s_radius + CULL_REUSE_M
        tan_h = np.tan(np.arctan(self.cx / self.f) + 1.5 * CULL_REUSE_RAD)
        tan_v = np.tan(np.arctan(self.cy / self.f) + 1.5 * CULL_REUSE_RAD)
        ok = (d[:, 2] + rad > NEAR) & (np.hypot(d[:, 0], d[:, 2]) - rad < MAX_DISTANCE)
        ok &= np.abs(d[:, 0]) - rad * np.sqrt(1 + tan_h ** 2) < d[:, 2] * tan_h
        ok &= d[:, 1] - rad * np.sqrt(1 + tan_v ** 2) < d[:, 2] * tan_v  # above the bottom edge
        gs = np.zeros(s["n_groups"] + 1, bool)
        gs[s["group"][ok]] = True
        si = np.flatnonzero(gs[s["group"]])
        ns = len(si)
        grp = s["group"][si]
        first = np.r_[True, grp[1:] != grp[:-1]] if ns else np.zeros(0, bool)
        gid = np.cumsum(first) - 1  # groups numbered 0.. in the set
        rec = self._s_rec[si]
        kind = s["kind"][si]
        pts = [rec[:, R_CORNERS:R_FCOL].reshape(-1, 3)]
        n_pts = 8 * ns
        # tree crowns: one point each
        tree = np.flatnonzero(kind == K_TREE)
        crown = self._s_crown[si[tree]]
        crown_col = look["s_crown"][si[tree]]
        pts.append(crown[:, :3])
        crown_at, n_pts = n_pts, n_pts + len(tree)
        # lamps (drawn after their group)
        lamps, lamp_normal, lamp_face = [], [], []
        for g, gg in zip(gid[first].tolist(), grp[first].tolist()):
            for light, pw, normal, face in self._s_lamps.get(gg, ()):
                lamps.append((g, light, n_pts, n_pts + len(pw), pw.mean(0)))
                lamp_normal.append(normal)
                lamp_face.append(face)
                pts.append(pw)
                n_pts += len(pw)
        # windows of the buildings that may come within WINDOW_MAX_M: each face's quads as a run of points
        win = np.zeros((ns * 4, 2), np.int64)  # [start, end) in the points per (box in the set, face)
        near = np.flatnonzero((kind == K_BUILDING) & (np.hypot(*(self._s_centre[si, :2] - c[:2]).T)
                                                     - self._s_radius[si] < WINDOW_MAX_M + CULL_REUSE_M))
        # the camera in each near box's frame, against its half sizes: a face whose plane the camera stays behind
        # (by more than CULL_REUSE_M) while the set is kept never shows, nor its windows
        lxy = rec[near, R_LOC:R_LIM].reshape(-1, 2, 3) @ np.array([c[0], c[1], 1.0])
        out_by = np.column_stack([lxy[:, 0] - rec[near, R_LIM], -lxy[:, 0] - rec[near, R_LIM],
                                  lxy[:, 1] - rec[near, R_LIM + 1], -lxy[:, 1] - rec[near, R_LIM + 1]])
        can_show = (out_by > -CULL_REUSE_M).tolist()
        for b, shows in zip(near.tolist(), can_show):
            for f in range(4):
                a, e = self._win_start[si[b] * 4 + f], self._win_start[si[b] * 4 + f + 1]
                if e > a and shows[f]:
                    pts.append(self._win_pts[a:e].reshape(-1, 3))
                    win[b * 4 + f] = n_pts, n_pts + 4 * (e - a)
                    n_pts += 4 * (e - a)
        # the lamps' points are one run in pts, [first lamp's start, last lamp's end): per-lamp tests in one pass
        lamp_arrays = (lamps[0][2], lamps[-1][3], np.array([lp[2] for lp in lamps]) - lamps[0][2],
                       np.array(lamp_normal), np.array(lamp_face)) if lamps else None
        F = np.column_stack([rec[:, R_LIM:R_LIM + 3], rec[:, R_SHADE:R_LOC], look["s_fcol"][si]])
        self._static_set = v = dict(
            look=look, crown_col=crown_col, c=c.copy(), yaw=yaw, si=si, ns=ns, pts=np.concatenate(pts), F=F, loc=rec[:, R_LOC:R_LIM].reshape(-1, 3),
            kind=kind, gid=gid, gstart=np.flatnonzero(first), n_groups=int(first.sum()), cb=8 * np.arange(ns),
            crown_at=crown_at, crown=crown, tree_gid=gid[tree], lamps=lamps, lamp_arrays=lamp_arrays, win=win, glass=look["s_glass"][si])
        return v

    def _draw_objects(self, out, world, R, c, yaw):
        """Project every point in one pass, keep the faces that show, paint them far to near with their details."""
        S = self._static_view(R, c, yaw)
        v3 = np.array([c[0], c[1], 1.0])
        dyn = self._dynamic(world, c)
        ns, gs = S["ns"], S["n_groups"]
        loc = (S["loc"] @ v3).reshape(ns, 2)
        if dyn is None:
            pts, F, kind, gid, gstart, cb, nd = S["pts"], S["F"], S["kind"], S["gid"], S["gstart"], S["cb"], 0
        else:
            dpts, dF, dloc, dkind, typ, iv = dyn
            nd = len(typ)
            base = len(S["pts"])
            pts = np.concatenate([S["pts"], dpts])
            F = np.concatenate([S["F"], dF])
            loc = np.concatenate([loc, dloc])
            kind = np.concatenate([S["kind"], dkind])
            gid = np.concatenate([S["gid"], gs + np.arange(nd).repeat(3)])
            gstart = np.concatenate([S["gstart"], ns + 3 * np.arange(nd)])
            cb = np.concatenate([S["cb"], (base + OWNER_PTS * np.arange(nd)[:, None] + 8 * np.arange(3)).ravel()])
        M = len(F)
        if not M:
            return
        # all points: world -> camera -> pixels (SHIFT fractional bits); the faces that show, their colours and
        # painter's keys (groups far to near, a group's boxes face by face, what a face carries - windows, rear
        # lights - right after it (key + 1), a group's extras - crowns, lamps - after its boxes (group key))
        pc, px, bb, ff, fidx, inside, colors, fkey, gkey, gmin, gk, hz = _project_and_cull(
            pts, c, R, self.f * (1 << SHIFT), self._px_offset, loc, F, kind, gid, gstart, cb, self._look["haze"])
        z = pc[:, 2]
        dl = DrawList(SHIFT)
        ins = np.flatnonzero(inside)
        dl.polys(fkey[ins], px[fidx[ins]].reshape(-1, 2), 4, colors[ins])
        clipped = [(k, self._clipped_px(pc[fidx[k]].tolist())) for k in np.flatnonzero(~inside).tolist()]
        clipped = [(k, p) for k, p in clipped if p is not None]
        if clipped:
            kc = [k for k, _ in clipped]
            dl.polys(fkey[kc], np.concatenate([p for _, p in clipped]), np.array([len(p) for _, p in clipped]), colors[kc])
        self._face_details(dl, fkey + 1, world, S, F, z, px, bb, ff, inside, gk, hz, kind, dyn, cb, ns)
        self._group_extras(dl, gkey, world, S, c, pc, z, px, gmin)
        dl.draw(out)

    # ------------------------------------------------------------------- details
    def _face_details(self, dl, keys, world, S, F, z, px, bb, ff, inside, gk, hz, kind, dyn, cb, ns):
        """Windows of buildings and rear lights of vehicles, drawn right after their face (keys: per face)."""
        # building windows, up to WINDOW_MAX_M (their points were projected with the rest)
        look = self._look
        wk, wp, wc = _windows(keys, bb, ff, inside, kind, gk, hz, F, S["win"], S["glass"], look["b"], look["haze"], z, px)
        dl.polys(wk, wp, 4, wc)
        # rear lights: two small red quads on the back of the body, bright when braking
        if dyn is not None:
            kk = np.flatnonzero((kind[bb] == K_VEHICLE) & (ff == 1) & (gk[bb] < 45.0))
            if len(kk):
                b = bb[kk]
                p0 = cb[b] - 8 + 24  # the body's corners follow the wheels'; the lights follow the cabin's
                ok = np.flatnonzero(z[p0[:, None] + np.arange(8)].min(1) >= NEAR)
                if len(ok):
                    braking = world.traffic.accel[dyn[5][(b[ok] - ns) // 3]] < -1.0
                    col = np.where(braking[:, None], *self._look["rear"])
                    a = hz[b[ok]][:, None]
                    col = _clip255(col * (1 - a) + self._look["haze"] * a).astype(np.int64)
                    dl.polys(np.repeat(keys[kk[ok]], 2), px[p0[ok, None] + np.arange(8)].reshape(-1, 2), 4,
                             np.repeat(col, 2, 0))

    def _group_extras(self, dl, keys, world, S, c, pc, z, px, gmin):
        """What is drawn after a group's boxes (keys: per group): tree crowns and the lamps of lights and stop
        signs, for the groups nearer than MAX_DISTANCE."""
        near = gmin < MAX_DISTANCE
        SH = 1 << SHIFT
        # tree crowns: a sphere projects to (about) a disc; a lit cap on its upper left
        if len(S["crown"]):
            dl.discs(*_crowns(keys, near, S["crown"], S["crown_col"], S["tree_gid"], S["crown_at"], pc, px,
                              self.f * SH, self._look["haze"]))
        if S["lamps"]:
            state = world.lights.state
            # per lamp, in one pass: its nearest depth, and whether the camera is on the side its face looks to
            a0, a1, starts, normal, face = S["lamp_arrays"]
            zmin_l = np.minimum.reduceat(z[a0:a1], starts).tolist()
            facing_l = (np.einsum("ij,ij->i", c[:2] - face, normal) > 0).tolist()
            near_l = near.tolist()
            on, off = self._look["lamp_on"], self._look["lamp_off"]
            signs, outlines, lamps = [], [], []  # (group, point run, colour) / (group, centre, radius, colour)
            for j, (g, light, a, e, pos) in enumerate(S["lamps"]):
                zmin = zmin_l[j]
                if not near_l[g] or zmin < NEAR:
                    continue
                facing = facing_l[j]
                if light < 0:  # stop sign: an octagon facing the approach (its back is grey)
                    hz = float(self.haze(np.sqrt(np.sum((pos - c) ** 2))))
                    col = self._look["stop"][0 if facing else 1]
                    signs.append((g, a, e, _clip255(col * (1 - hz) + self._look["haze"] * hz).astype(np.int64)))
                    if facing and zmin < 25:
                        outlines.append((g, a, e, self._look["outline"]))
                elif facing:
                    st = int(state[light])
                    rp = max(int(self.f * 0.12 / float(z[a]) * SH), SH)
                    for i, s in enumerate((2, 1, 0)):  # red on top, then yellow, green
                        lamps.append((g, a + i, rp, on[s] if s == st else off[i]))
            for add, shapes in ((dl.polys, signs), (dl.outlines, outlines)):
                if shapes:
                    g, a, e, col = zip(*shapes)
                    n = np.subtract(e, a)
                    add(keys[list(g)], px[np.concatenate([np.arange(x, y) for x, y in zip(a, e)])], n, np.array(col))
            if lamps:
                g, a, r, col = zip(*lamps)
                dl.discs(keys[list(g)], px[list(a)], np.array(r), np.array(col))

    def _clipped_px(self, pts):
        """A face crossing the near plane: clipped to z >= NEAR, then projected as _project_and_cull does; None if nothing
        is left."""
        poly = _clip_near(pts)
        if len(poly) < 3:
            return None
        s = self.f * (1 << SHIFT)
        ox, oy = self._px_offset.tolist()
        return np.array([(int(min(max(x / z * s + ox, -1e7), 1e7)), int(min(max(y / z * s + oy, -1e7), 1e7)))
                         for x, y, z in poly], np.int64)
