"""The camera's scene assets, built once per town and process (lru_cache): the top-down ground texture, the
static boxes (buildings, trees, poles, traffic lights, stop signs) as records the painter gathers in one call,
their lamps and tree crowns, building windows, and the colours the camera draws in.

The ground texture: roads, kerbs, sidewalks, lane markings (world.markings, painted with the camera's
CENTRE_OFFSET_M, EDGE_INSET_M and CAMERA_DASHES), zebras, stop lines, puddles and grass, at GROUND_PPM,
with a fourth channel of surface codes (how wet a surface gets and how much it reflects: grass low, road high,
puddles highest; carlalite_env/sensors/weather.py reads it), and a MIP_FACTOR times coarser copy for far rows.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from ...render import MapCanvas
from ...world.geometry import offset
from ...world.markings import CAMERA_DASHES, CENTRE, road_edges, road_markings
from ...world.town import CROSSWALK_DEPTH, Town
from ..weather import SKY_NOON, rgba_grade
from .kernels import (CORNER_X, CORNER_Y, CORNER_Z, K_BUILDING, K_LIGHT_HEAD, K_LIGHT_POLE, K_POLE, K_SIGN_POLE,
                      K_TREE, OWNER_BOXES, SHADE_BINS)

GROUND_PPM = 6.0  # [px/m] ground texture (a 3.5 m lane is 21 texels; markings 1 texel)
MIP_FACTOR = 4  # the far band samples a texture this many times coarser
# how the camera paints the town's markings (world.markings): a double yellow centre line, edge lines inside the
# kerbs (and CAMERA_DASHES: 3 m dashes, 4 m gaps)
CENTRE_OFFSET_M = 0.15  # [m] each centre line from the road's centre
EDGE_INSET_M = 0.3  # [m] edge lines inside the road's edges

# fourth-channel codes
LABEL_OBJECT, LABEL_SKY = 0, 255
RESP_GRASS, RESP_WALK, RESP_ROAD, RESP_MARK, RESP_PUDDLE = 25, 110, 175, 150, 250

# the camera's colours (RGB)
COL_GRASS = np.array([92, 122, 70], float)
COL_ROAD = np.array([84, 84, 88], float)
COL_WALK = np.array([158, 154, 146], float)
COL_KERB = np.array([196, 194, 188], float)
COL_MARK = (230, 230, 226)
COL_YELLOW = (222, 184, 60)
HAZE = np.array(SKY_NOON[-1], float)  # distance haze fades towards the horizon sky
SUN = np.array([-0.45, -0.55, 0.70]) / np.linalg.norm([-0.45, -0.55, 0.70])  # shading light (from the south-west)
WALKER_SHIRTS = np.array([[200, 40, 40], [40, 80, 170], [230, 200, 60], [60, 140, 70], [240, 240, 240],
                          [30, 30, 30], [150, 70, 150], [230, 120, 40], [100, 180, 200], [170, 30, 90]], float)
WALKER_TROUSERS = np.array([[40, 40, 60], [30, 30, 30], [90, 80, 60], [60, 70, 110], [120, 110, 100]], float)
WALKER_SKIN = np.array([[230, 190, 160], [190, 140, 100], [140, 95, 60], [90, 60, 40]], float)
LAMP_ON = {0: (60, 255, 110), 1: (255, 200, 40), 2: (255, 40, 30)}  # green yellow red
LAMP_OFF = ((70, 25, 25), (70, 60, 20), (20, 60, 30))  # red yellow green (top to bottom)
VEHICLE_WHEELS = 25.0  # grey level of wheels
# body and cabin colour of each traffic paint id (Traffic.paint, world.traffic.N_PAINTS of them)
VEHICLE_COLORS = np.array([[200, 30, 30], [30, 60, 180], [230, 230, 230], [25, 25, 25], [120, 120, 125],
                           [200, 170, 40], [40, 120, 60], [150, 60, 140], [220, 110, 30], [90, 160, 200]], np.uint8)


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
    for ri in range(len(town.roads)):  # kerbs just outside the road's edges
        left, right = road_edges(town, ri)
        for lat in (left - 0.15, right + 0.15):
            cv2.polylines(cls, [P(offset(town.road_center[ri], lat))], False, 3, kerb_px, cv2.LINE_8, sh)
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
    for m in road_markings(town, centre_offset_m=CENTRE_OFFSET_M, edge_inset_m=EDGE_INSET_M):
        col = (*COL_YELLOW, RESP_MARK) if m.kind == CENTRE else (*COL_MARK, RESP_MARK)
        for piece in m.pieces(CAMERA_DASHES):
            cv2.polylines(tex, [P(piece)], False, col, line_px, cv2.LINE_AA, sh)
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
@dataclass(frozen=True, eq=False)
class StaticObjects:
    """The boxes of a town that do not move, and their extras (static_objects)."""

    boxes: np.ndarray  # (N, 7) cx, cy, yaw, length, width, z0, z1
    color: np.ndarray  # (N, 3)
    kind: np.ndarray  # (N,) K_*
    group: np.ndarray  # (N,) what is culled and painted together (a tree's trunk and crown, a light's parts)
    style: np.ndarray  # (N,) per-building facade style seed
    crowns: dict  # tree group -> crown (x, y, z, radius, r, g, b)
    lamps: list  # (group, head box index, light index or -1 for a stop sign, sign plate centre or None, heading)
    n_groups: int


@functools.lru_cache(maxsize=8)
def static_objects(town: Town) -> StaticObjects:
    """Boxes that do not move (buildings, trees, poles, traffic-light and stop-sign poles) and their extras."""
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
    return StaticObjects(boxes=np.array(boxes, float).reshape(-1, 7), color=np.array(color, float).reshape(-1, 3),
                         kind=np.array(kind, np.int64), group=np.array(group, np.int64),
                         style=np.array(style, np.int64), crowns=crowns, lamps=lamps, n_groups=g)


# ---------------------------------------------------------------------------------------------- records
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
    as kernels.CORNER_X/Y/Z), sun-lit face colours (5 x 3, FACES order), face shade (5), the map of the world ground point
    (x, y, 1) into the box frame (2 x 3), half length, half width, top [m]."""
    n = len(boxes)
    rec = np.empty((n, REC))
    cx, cy, yw, L, Wd, z0, z1 = boxes.T
    cs, sn = np.cos(yw), np.sin(yw)
    ax, ay = CORNER_X * L[:, None], CORNER_Y * Wd[:, None]
    cor = rec[:, R_CORNERS:R_FCOL].reshape(n, 8, 3)
    cor[..., 0] = cx[:, None] + cs[:, None] * ax - sn[:, None] * ay
    cor[..., 1] = cy[:, None] + sn[:, None] * ax + cs[:, None] * ay
    cor[..., 2] = z0[:, None] + CORNER_Z * (z1 - z0)[:, None]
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
    b = s.boxes
    rec = box_records(b, s.color)
    radius = 0.5 * np.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2 + (b[:, 6] - b[:, 5]) ** 2)
    centre = np.column_stack([b[:, 0], b[:, 1], 0.5 * (b[:, 5] + b[:, 6])])
    lamps = {}  # group -> [(light index or -1, points (k, 3), facing normal (2,), face point (2,))]
    for gi, bi, light, pos, h in s.lamps:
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
    for bi in np.flatnonzero(s.kind == K_TREE):
        crown[bi] = s.crowns[s.group[bi]]
    return rec, centre, radius, lamps, crown


@dataclass(frozen=True, eq=False)
class FacadeStyle:
    """A building's facade: floor height, window height, column spacing, window width [m], glass colour, and
    whether its ground floor is a shop front."""

    floor: float
    win_h: float
    col: float
    win_w: float
    glass: np.ndarray
    shop: bool

    @classmethod
    def of(cls, style: int) -> "FacadeStyle":
        """The style drawn from a building's seed."""
        r = np.random.default_rng(style)
        glass = [(40, 55, 75), (70, 90, 110), (30, 35, 40), (120, 150, 170), (60, 50, 45)][style % 5]
        return cls(floor=float(r.uniform(2.9, 3.6)), win_h=float(r.uniform(1.1, 1.7)), col=float(r.uniform(2.2, 4.0)),
                   win_w=float(r.uniform(0.9, 1.8)), glass=np.array(glass, float), shop=bool(r.random() < 0.4))


@functools.lru_cache(maxsize=8)
def building_windows(town: Town):
    """Window quads of every building face in the world frame: points (N, 4, 3), start (B * 4 + 1,) into
    them per (static box, face 0..3), and a glass colour per static box (B, 3)."""
    st = static_objects(town)
    quads, start, glass = [], [0], np.zeros((len(st.boxes), 3))
    for bi, (box, k, style) in enumerate(zip(st.boxes, st.kind, st.style)):
        if k != K_BUILDING:
            start += [start[-1]] * 4
            continue
        p = FacadeStyle.of(int(style))
        glass[bi] = p.glass
        cx, cy, yw, L, Wd, z0, z1 = box
        ex, ey = np.array([np.cos(yw), np.sin(yw)]), np.array([-np.sin(yw), np.cos(yw)])
        ctr = np.array([cx, cy])
        # each face: its left end seen from outside, the direction along it, its length
        for o, e, length in ((ctr + ex * L / 2 + ey * Wd / 2, -ey, Wd), (ctr - ex * L / 2 - ey * Wd / 2, ey, Wd),
                             (ctr - ex * L / 2 + ey * Wd / 2, ex, L), (ctr + ex * L / 2 - ey * Wd / 2, -ex, L)):
            o = o - np.array([-e[1], e[0]]) * 0.03  # a hair outside the wall
            ncol = max(int((length - 1.0) / p.col), 1)
            s0 = (length - ncol * p.col) / 2 + (p.col - p.win_w) / 2 + np.arange(ncol) * p.col
            zb = 0.9 + np.arange(1 if p.shop else 0, int((z1 - 0.5) / p.floor)) * p.floor
            zb = zb[zb + p.win_h < z1 - 0.3]
            S, Z = (a.ravel() for a in np.meshgrid(s0, zb))
            q = np.stack([np.stack([S, S + p.win_w, S + p.win_w, S], 1),
                          np.stack([Z, Z, Z + p.win_h, Z + p.win_h], 1)], -1)  # (n, 4, 2) along, up
            if p.shop:  # a ground-floor shop front: wide, tall panes
                wide = min(p.col - 0.3, 2.8)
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


def agent_colors(vehicle_paint: np.ndarray, n_walkers: int) -> np.ndarray:
    """(n, 3, 3) per agent (vehicles, then walkers) the colour of its three boxes: a vehicle's wheels, body and
    cabin (VEHICLE_COLORS of its paint id), a walker's trousers, shirt and skin (drawn by its index)."""
    nv = len(vehicle_paint)
    col = np.empty((nv + n_walkers, OWNER_BOXES, 3))
    col[:nv, 0] = VEHICLE_WHEELS
    col[:nv, 1:] = VEHICLE_COLORS[vehicle_paint][:, None]
    iw = np.arange(n_walkers)
    col[nv:, 0], col[nv:, 1], col[nv:, 2] = WALKER_TROUSERS[iw % 5], WALKER_SHIRTS[iw % 10], WALKER_SKIN[(iw // 7) % 4]
    return col
