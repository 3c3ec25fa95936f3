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
WINDOW_MAX_M = 60.0  # [m] building windows drawn up to this distance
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
        rgb, label = frame[..., :3], frame[..., 3]
        return self.weather(rgb, self.step, surface=label, yaw=float(env.world.ego.heading))

    def render(self, world) -> np.ndarray:
        """The clean frame (H, W, 3) uint8 RGB: ClearNoon, no augmentation."""
        return np.ascontiguousarray(self.render_labelled(world)[..., :3])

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
        self._styles = {}

    def _sky(self, yaw):
        """Sky rows (0..ground_row) from the panorama at this heading."""
        if "pan" not in self._sky_cache:
            hr = self.ground_row
            rng = np.random.default_rng(5)
            grad = np.array(SKY_NOON, np.float32)
            t = np.linspace(0, 1, max(hr, 1), dtype=np.float32)[:, None]  # 0 top, 1 horizon
            rows = grad[0] * (1 - t) + grad[1] * t
            pan = np.repeat(rows[:, None, :], self.pan_w, 1)
            cloud = _noise(rng, (max(hr, 1), self.pan_w), 12, 1.0) + _noise(rng, (max(hr, 1), self.pan_w), 4, 0.4)
            cloud = np.clip(cloud - 0.25, 0, None) * (0.4 + 0.6 * (1 - t))  # fewer near the horizon
            pan = pan * (1 - cloud[..., None]) + 245 * cloud[..., None]
            self._sky_cache["pan"] = np.dstack([np.clip(pan, 0, 255).astype(np.uint8),
                                                np.full(pan.shape[:2], LABEL_SKY, np.uint8)])
        pan = self._sky_cache["pan"]
        idx = np.round((yaw - self.col_angle) * self.f).astype(np.int64) % self.pan_w
        return pan[:, idx]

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
            M = np.linalg.inv(T @ Hw @ A)
            cv2.warpPerspective(tex, M, (W, r1 - r0), dst=out[r0:r1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(*COL_GRASS.astype(int).tolist(), RESP_GRASS))
        hz = self.haze_rows
        if len(hz):
            a = self.row_haze[hz][:, None, None]
            g = out[hz, :, :3].astype(np.float32)
            out[hz, :, :3] = (g * (1 - a) + HAZE.astype(np.float32) * a).astype(np.uint8)

    def _dynamic_boxes(self, world):
        """Vehicles (wheels, body, cabin) and walkers (legs, torso, head) near the camera, as boxes."""
        tr, wk = world.traffic, world.walkers
        p = world.ego.position
        boxes, color, kind, owner = [], [], [], []
        if tr.n:
            near = np.flatnonzero(np.sum((tr.xy - p) ** 2, 1) < (MAX_DISTANCE + 5) ** 2)
            if len(near):
                xy, hd, L, Wd = tr.xy[near], tr.heading[near], tr.length[near], tr.width[near]
                col = VEHICLE_COLORS[tr.color[near]].astype(float)
                n = len(near)
                fw = np.stack([np.cos(hd), np.sin(hd)], 1)
                cab = xy - fw * (0.08 * L)[:, None]
                z = np.zeros(n)
                boxes += [np.column_stack([xy, hd, L - 0.5, Wd - 0.15, z, z + 0.35]),
                          np.column_stack([xy, hd, L, Wd, z + 0.3, z + 0.95]),
                          np.column_stack([cab, hd, 0.52 * L, 0.9 * Wd, z + 0.95, z + 1.5])]
                color += [np.full((n, 3), 25.0), col, col]
                kind += [np.full(n, K_WHEELS), np.full(n, K_VEHICLE), np.full(n, K_CABIN)]
                owner += [near] * 3
        if wk.n:
            near = np.flatnonzero(np.sum((wk.xy - p) ** 2, 1) < (MAX_DISTANCE * 0.7) ** 2)
            if len(near):
                xy, hd, n = wk.xy[near], wk.heading[near], len(near)
                z = np.zeros(n)
                boxes += [np.column_stack([xy, hd, np.full(n, 0.26), np.full(n, 0.40), z, z + 0.85]),
                          np.column_stack([xy, hd, np.full(n, 0.28), np.full(n, 0.48), z + 0.85, z + 1.5]),
                          np.column_stack([xy, hd, np.full(n, 0.22), np.full(n, 0.20), z + 1.52, z + 1.75])]
                color += [WALKER_TROUSERS[near % 5], WALKER_SHIRTS[near % 10], WALKER_SKIN[(near // 7) % 4]]
                kind += [np.full(n, K_WALKER)] * 3
                owner += [near + 100000] * 3
        if not boxes:
            return np.zeros((0, 7)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(boxes), np.concatenate(color), np.concatenate(kind), np.concatenate(owner)

    def render_labelled(self, world) -> np.ndarray:
        """(H, W, 4) uint8: RGB and the surface channel (0 object, 1..250 ground response, 255 sky)."""
        self._prepare(world.town)
        H, W = self.height, self.width
        c, R = self.pose(world)
        yaw = float(world.ego.heading)
        out = np.empty((H, W, 4), np.uint8)
        if self.ground_row > 0:
            out[:self.ground_row] = self._sky(yaw)
        self._ground(out, R, c)
        self._draw_objects(out, world, R, c)
        return out

    def _draw_objects(self, out, world, R, c):
        s = self.static
        # static boxes: cull by a bounding sphere against distance and the view frustum
        d = (self._s_center - c) @ R.T
        rad = self._s_radius
        tan_h = self.cx / self.f
        tan_v = self.cy / self.f
        ok = (d[:, 2] + rad > NEAR) & (np.hypot(d[:, 0], d[:, 2]) - rad < MAX_DISTANCE)
        ok &= np.abs(d[:, 0]) - rad * np.sqrt(1 + tan_h ** 2) < d[:, 2] * tan_h
        ok &= d[:, 1] - rad * np.sqrt(1 + tan_v ** 2) < d[:, 2] * tan_v  # above the bottom edge
        si = np.flatnonzero(ok)
        # whole static groups stay together (a tree's trunk and crown, a light's pole and heads)
        si = np.flatnonzero(np.isin(s["group"], np.unique(s["group"][si])))
        db, dcol, dkind, downer = self._dynamic_boxes(world)
        ng = s["n_groups"]
        boxes = np.concatenate([s["boxes"][si], db])
        color = np.concatenate([s["color"][si], dcol])
        kind = np.concatenate([s["kind"][si], dkind])
        group = np.concatenate([s["group"][si], ng + downer])
        style = np.concatenate([s["style"][si], np.zeros(len(db), np.int64)])
        extra = np.concatenate([np.full(len(si), -1), downer])  # vehicle / walker index for details
        if not len(boxes):
            return
        cx, cy, yw, L, Wd, z0, z1 = boxes.T
        cs, sn = np.cos(yw), np.sin(yw)
        # camera in each box's frame: back-face culling and the closest footprint point
        dx, dy = c[0] - cx, c[1] - cy
        lx, ly = cs * dx + sn * dy, -sn * dx + cs * dy
        key = np.hypot(np.clip(lx, -L / 2, L / 2) - lx, np.clip(ly, -Wd / 2, Wd / 2) - ly)
        # the group's key is its nearest box: draw groups far to near, boxes of a group in their given order
        gkey = np.full(group.max() + 1, np.inf)
        np.minimum.at(gkey, group, key)
        gk = gkey[group]
        keep = gk < MAX_DISTANCE
        vis = np.stack([lx > L / 2, lx < -L / 2, ly > Wd / 2, ly < -Wd / 2, c[2] > z1], 1) & keep[:, None]
        order = np.lexsort((np.arange(len(boxes)), group, -gk))
        # corners in the camera frame, then pixels
        wx = cx[:, None] + cs[:, None] * (_CX * L[:, None]) - sn[:, None] * (_CY * Wd[:, None])
        wy = cy[:, None] + sn[:, None] * (_CX * L[:, None]) + cs[:, None] * (_CY * Wd[:, None])
        wz = z0[:, None] + _CZ * (z1 - z0)[:, None]
        pw = np.stack([wx, wy, wz], -1) - c
        pc = pw @ R.T  # (M, 8, 3)
        zc = pc[..., 2]
        zs = np.maximum(zc, NEAR)
        scale = self.f * (1 << SHIFT)
        px = np.stack([(self.cx - 0.5) * (1 << SHIFT) + scale * pc[..., 0] / zs,
                       (self.cy - 0.5) * (1 << SHIFT) + scale * pc[..., 1] / zs], -1)
        px = np.clip(px, -1e7, 1e7).astype(np.int32)
        face_z = zc[:, FACES]  # (M, 5, 4)
        front = (face_z >= NEAR).all(-1)
        vis &= (face_z >= NEAR).any(-1)
        # shading: ambient + sun; a little extra darkening on the sides so box edges read
        nx = np.stack([cs, -cs, -sn, sn, np.zeros_like(cs)], 1)
        ny = np.stack([sn, -sn, cs, -cs, np.zeros_like(cs)], 1)
        nz = np.array([0, 0, 0, 0, 1.0])
        lam = np.maximum(nx * SUN[0] + ny * SUN[1] + nz * SUN[2], 0)
        shade = 0.5 + 0.5 * lam - np.array([0.04, 0.06, 0.0, 0.02, 0.0])
        a = self.haze(gk)[:, None, None]
        fcol = color[:, None, :] * shade[..., None]
        cab = kind == K_CABIN
        fcol[cab, :4] = fcol[cab, :4] * 0.25 + np.array([30, 38, 46]) * 0.75  # windows all round, body roof
        fcol = fcol * (1 - a) + HAZE * a
        fcol = np.clip(fcol, 0, 255).astype(np.int64)
        colors = np.concatenate([fcol, np.zeros(fcol.shape[:2] + (1,), np.int64)], -1).tolist()
        pts = px[:, FACES]  # (M, 5, 4, 2)
        visl = vis[order]
        kind_l = kind.tolist()
        group_l = group.tolist()
        last_of_group = np.r_[group[order][1:] != group[order][:-1], True]
        fill = cv2.fillConvexPoly
        for j, b in enumerate(order.tolist()):
            faces = np.flatnonzero(visl[j])
            k = kind_l[b]
            for f in faces.tolist():
                if front[b, f]:
                    fill(out, pts[b, f], colors[b][f], cv2.LINE_8, SHIFT)
                else:
                    self._fill_clipped(out, pc[b, FACES[f]], colors[b][f])
                if k == K_BUILDING and f < 4 and gk[b] < WINDOW_MAX_M:
                    self._windows(out, boxes[b], f, style[b], R, c, float(a[b, 0, 0]), shade[b, f])
                elif k == K_VEHICLE and f == 1 and gk[b] < 45.0:
                    self._rear_lights(out, boxes[b], world.traffic.accel[extra[b]] < -1.0, R, c, float(a[b, 0, 0]))
            if last_of_group[j]:
                g = group_l[b]
                if k == K_TREE:
                    self._crown(out, s["crowns"][g], R, c)
                elif k in (K_LIGHT_HEAD, K_LIGHT_POLE, K_SIGN_POLE):
                    self._lamps(out, g, world, R, c)

    # ------------------------------------------------------------------- details
    def _px(self, pw, R, c):
        """World points (n, 3) -> int32 pixel coordinates with SHIFT bits, and their camera depth."""
        pc = (pw - c) @ R.T
        z = np.maximum(pc[:, 2], NEAR)
        s = self.f * (1 << SHIFT)
        uv = np.stack([(self.cx - 0.5) * (1 << SHIFT) + s * pc[:, 0] / z, (self.cy - 0.5) * (1 << SHIFT) + s * pc[:, 1] / z], 1)
        return np.clip(uv, -1e7, 1e7).astype(np.int32), pc[:, 2]

    def _fill_clipped(self, out, pc, col):
        poly = _clip_near(pc)
        if len(poly) < 3:
            return
        s = self.f * (1 << SHIFT)
        uv = np.stack([(self.cx - 0.5) * (1 << SHIFT) + s * poly[:, 0] / poly[:, 2],
                       (self.cy - 0.5) * (1 << SHIFT) + s * poly[:, 1] / poly[:, 2]], 1)
        cv2.fillConvexPoly(out, np.clip(uv, -1e7, 1e7).astype(np.int32), col, cv2.LINE_8, SHIFT)

    def _windows(self, out, box, f, style, R, c, haze, shade):
        """A grid of windows on a building face (one fillPoly call); ground-floor shop windows on some."""
        st = self._styles.get(style)
        if st is None:
            st = self._styles[style] = _style_params(style)
        cx, cy, yw, L, Wd, z0, z1 = box
        cs, sn = np.cos(yw), np.sin(yw)
        ex, ey = np.array([cs, sn]), np.array([-sn, cs])
        # face origin (its left end seen from outside) and its horizontal direction
        if f == 0:
            o, e, length = np.array([cx, cy]) + ex * L / 2 + ey * Wd / 2, -ey, Wd
        elif f == 1:
            o, e, length = np.array([cx, cy]) - ex * L / 2 - ey * Wd / 2, ey, Wd
        elif f == 2:
            o, e, length = np.array([cx, cy]) - ex * L / 2 + ey * Wd / 2, ex, L
        else:
            o, e, length = np.array([cx, cy]) + ex * L / 2 - ey * Wd / 2, -ex, L
        o = o + np.array([-e[1], e[0]]) * -0.03  # a hair outside the wall
        ncol = max(int((length - 1.0) / st["col"]), 1)
        s0 = (length - ncol * st["col"]) / 2 + (st["col"] - st["win_w"]) / 2 + np.arange(ncol) * st["col"]
        nfl = int((z1 - 0.5) / st["floor"])
        zb = 0.9 + np.arange(1 if st["shop"] else 0, nfl) * st["floor"]
        zb = zb[zb + st["win_h"] < z1 - 0.3]
        if not len(zb) and not st["shop"]:
            return
        S, Z = np.meshgrid(s0, zb)
        S, Z = S.ravel(), Z.ravel()
        ww, wh = st["win_w"], st["win_h"]
        if st["shop"]:
            S = np.r_[S, s0]
            Z = np.r_[Z, np.full(ncol, 0.4)]
        q = np.stack([np.stack([S, S + ww, S + ww, S], 1), np.stack([Z, Z, Z + wh, Z + wh], 1)], -1)  # (n, 4, 2)
        if st["shop"]:
            q[-ncol:, 2:, 1] = 2.6
            q[-ncol:, 1:3, 0] = q[-ncol:, 0:1, 0] + min(st["col"] - 0.3, 2.8)
        pw = np.concatenate([o + q[..., :1] * e, q[..., 1:]], -1).reshape(-1, 3)
        uv, z = self._px(pw, R, c)
        uv, z = uv.reshape(-1, 4, 2), z.reshape(-1, 4)
        okw = (z >= NEAR).all(1)
        col = st["glass"] * (0.6 + 0.4 * shade)
        col = np.clip(col * (1 - haze) + HAZE * haze, 0, 255).astype(int).tolist()
        if okw.any():
            cv2.fillPoly(out, list(uv[okw]), (*col, 0), cv2.LINE_8, SHIFT)

    def _rear_lights(self, out, box, braking, R, c, haze):
        cx, cy, yw, L, Wd, z0, z1 = box
        cs, sn = np.cos(yw), np.sin(yw)
        back = np.array([cx, cy]) - np.array([cs, sn]) * (L / 2 + 0.02)
        side = np.array([-sn, cs])
        col = np.array([255, 40, 40] if braking else [150, 20, 25], float)
        col = np.clip(col * (1 - haze) + HAZE * haze, 0, 255).astype(int).tolist()
        for sgn in (1, -1):
            a = back + side * sgn * (Wd / 2 - 0.08)
            b = back + side * sgn * (Wd / 2 - 0.45)
            pw = np.array([[*a, 0.72], [*b, 0.72], [*b, 0.86], [*a, 0.86]])
            uv, z = self._px(pw, R, c)
            if (z >= NEAR).all():
                cv2.fillConvexPoly(out, uv, (*col, 0), cv2.LINE_8, SHIFT)

    def _crown(self, out, crown, R, c):
        x, y, z, rad, r, g, b = crown
        uv, zc = self._px(np.array([[x, y, z]]), R, c)
        if zc[0] < rad * 0.5:
            return
        d = float(np.linalg.norm(np.array([x, y, z]) - c))
        hz = float(self.haze(d))
        rp = int(self.f * rad / zc[0] * (1 << SHIFT))
        centre = (int(uv[0, 0]), int(uv[0, 1]))
        for k, (sc, off) in enumerate(((0.75, 0.0), (1.0, 0.25))):
            col = np.clip(np.array([r, g, b]) * sc * (1 - hz) + HAZE * hz, 0, 255).astype(int).tolist()
            rr = int(rp * (1.0 - 0.35 * k))
            cc = (centre[0] - int(rp * off * 0.4), centre[1] - int(rp * off * 0.5))
            cv2.circle(out, cc, max(rr, 1 << SHIFT // 2), (*col, 0), -1, cv2.LINE_8, SHIFT)

    def _lamps(self, out, g, world, R, c):
        """The lit lamp of each head of a light group (its state), or a stop sign's octagon plate."""
        state = world.lights.state
        s = self.static["boxes"]
        for bi, light, pos, h in self._lamps_by_group.get(g, ()):
            fwd = np.array([np.cos(h), np.sin(h)])
            if light < 0:  # stop sign: octagon facing the approach (its back is grey)
                ang = np.arange(8) * np.pi / 4 + np.pi / 8
                side = np.array([np.sin(h), -np.cos(h)])
                pw = np.column_stack([pos[0] + side[0] * 0.42 * np.cos(ang), pos[1] + side[1] * 0.42 * np.cos(ang),
                                      pos[2] + 0.42 * np.sin(ang)])
                uv, z = self._px(pw, R, c)
                if (z < NEAR).any():
                    continue
                facing = np.dot(c[:2] - pos[:2], -fwd) > 0
                dd = float(np.linalg.norm(pos - c))
                hz = float(self.haze(dd))
                col = np.array([200, 25, 30] if facing else [150, 150, 150], float)
                col = np.clip(col * (1 - hz) + HAZE * hz, 0, 255).astype(int).tolist()
                cv2.fillConvexPoly(out, uv, (*col, 0), cv2.LINE_8, SHIFT)
                if facing and z.min() < 25:
                    cv2.polylines(out, [uv], True, (235, 235, 235, 0), 1, cv2.LINE_8, SHIFT)
                continue
            cx, cy, yw, L, Wd, z0, z1 = s[bi]
            face = np.array([cx, cy]) - fwd * (L / 2 + 0.02)  # the head's face towards the approach
            if np.dot(c[:2] - face, -fwd) <= 0:
                continue
            st = int(state[light]) if light < len(state) else 2
            zc_ = 0.5 * (z0 + z1)
            for i, lamp_state in enumerate((2, 1, 0)):  # red on top, then yellow, green
                p = np.array([[face[0], face[1], zc_ + (1 - i) * 0.33 * (z1 - z0) / 1.1]])
                uv, z = self._px(p, R, c)
                if z[0] < NEAR:
                    continue
                rp = max(int(self.f * 0.13 / z[0] * (1 << SHIFT)), 1 << SHIFT)
                col = LAMP_ON[lamp_state] if lamp_state == st else LAMP_OFF[i]
                cv2.circle(out, (int(uv[0, 0]), int(uv[0, 1])), rp, (*col, 0), -1, cv2.LINE_8, SHIFT)
