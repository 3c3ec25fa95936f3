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

The town's assets come from scene.py (built once per town), the per-frame compiled passes from kernels.py.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..raster import DrawList
from ..weather import SKY_NOON, WeatherAugmentation
from .kernels import (BOX_PTS, F_COL, F_COLS, F_HALF_L, F_SHADE, HAZE_START, K_BUILDING, K_TREE, K_VEHICLE,
                      MAX_DISTANCE, NEAR, OWNER_BOXES, OWNER_PTS, REAR_LIGHT_PTS, SHIFT, WINDOW_MAX_M, agent_table,
                      agents_in_view, crowns, project_and_cull, windows)
from .scene import (COL_GRASS, HAZE, LABEL_SKY, LAMP_OFF, LAMP_ON, MIP_FACTOR, R_CORNERS, R_FCOL, R_LIM, R_LOC,
                    R_SHADE, RESP_GRASS, SHADE_LUT, agent_colors, building_windows, graded_ground_texture, ground_texture,
                    static_objects, static_records)

MIP_SPLIT_M = 25.0  # [m] ground farther than this comes from the coarse texture
HALF_RES_M = 10.0  # [m] ground nearer than this is warped at half resolution and upscaled (the texture is
# magnified about 2x there, so the half-resolution samples lose next to nothing)
CULL_REUSE_M = 3.0  # [m] the culled static set is widened by this and kept while the camera moves less
CULL_REUSE_RAD = np.radians(3.0)  # [rad] ... and turns less than this
_LOOK_SERIAL = itertools.count()  # keys of what a camera keeps between frames drawn in one look


class SkyCache:
    """A look's sky panorama (ground_row, pan_w) as uint32 RGBA pixels, the panorama column offset of each image
    column, and the columns of the last heading drawn (key: the heading in panorama columns)."""

    __slots__ = ("pan", "cols", "key", "ncols")

    def __init__(self):
        self.pan = self.cols = self.key = self.ncols = None


@dataclass(frozen=True, eq=False)
class Look:
    """The colours a frame is drawn in (CameraSensor._make_look): clean (ClearNoon) or a weather's light and sky
    folded in. Draw colours carry +0.5 of the grade so that int() rounds."""

    serial: int  # unique per look: the key of what a camera keeps between frames drawn in it
    town: object
    weather: object  # the WeatherAugmentation folded in, or None
    tex: np.ndarray  # ground texture (fine, coarse), graded
    coarse: np.ndarray
    lin: object  # the grade's linear part on colours (..., 3)
    b: np.ndarray  # the grade's offset (3,) (+0.5)
    b15: np.ndarray  # b for 5 faces (15,)
    haze: np.ndarray  # haze colour (3,)
    border: tuple  # RGBA of the ground outside the texture
    haze_add: np.ndarray | None  # the ground's haze per hazed row (rows, W, 4) uint8
    rear: tuple  # rear lights (braking, not), (3,) each
    stop: tuple  # stop-sign plate (front, back)
    outline: tuple  # stop-sign outline
    lamp_on: dict  # light state -> lamp colour
    lamp_off: tuple  # dark lamps, top to bottom
    s_fcol: np.ndarray  # static boxes' face colours (N, 15)
    s_crown: np.ndarray  # tree crowns (dark, lit) (N, 6)
    s_glass: np.ndarray  # building glass (N, 3), the linear part only
    sky: SkyCache


@dataclass(frozen=True, eq=False)
class GroundBand:
    """Rows r0..r1 of the ground, warped from the fine or the coarse texture; T and A are the fixed factors of
    the band's homography (cv2's pixel centres in its rows, texture pixel -> world); buf: the half-resolution
    band's buffer (None: warped straight into the frame)."""

    fine: bool
    T: np.ndarray
    A: np.ndarray
    r0: int
    r1: int
    buf: np.ndarray | None


@dataclass(frozen=True, eq=False)
class StaticView:
    """The static boxes that may show from where they were culled (CameraSensor._static_view), and what drawing
    them needs. Indices into pts: box corners first (8 per box), then tree crowns, lamps and windows."""

    look: Look  # the look it was gathered in (its colours are in F)
    c: np.ndarray  # camera centre and yaw at the cull
    yaw: float
    si: np.ndarray  # static box indices in the set
    ns: int
    pts: np.ndarray  # (P, 3) world points
    F: np.ndarray  # (ns, F_COLS) box rows
    loc: np.ndarray  # (ns * 2, 3) map of the world ground point (x, y, 1) into each box's frame
    kind: np.ndarray  # (ns,) K_*
    gid: np.ndarray  # (ns,) group in the set (0..)
    gstart: np.ndarray  # first box of each group
    n_groups: int
    cb: np.ndarray  # first point of each box
    crown_at: int  # first crown point
    crown: np.ndarray  # (trees, 7) x, y, z, radius, r, g, b
    crown_col: np.ndarray  # (trees, 6) graded (dark, lit)
    tree_gid: np.ndarray  # group of each tree
    lamps: list  # (group, light index or -1 for a stop sign, first point, end point, centre (3,))
    lamp_arrays: tuple | None  # the lamps' points as one run: (start, end, starts, facing normals, face points)
    win: np.ndarray  # (ns * 4, 2) [start, end) of each (box, face)'s window points
    glass: np.ndarray  # (ns, 3)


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


class CameraSensor:
    """Front RGB camera (see the module doc). observe(world) returns (H, W, 3) uint8 RGB under the weather of the
    last reset(world, seed=, weather=)."""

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
    def reset(self, world, *, seed: int, weather: str):
        """A new episode in world under weather (a carlalite_env.sensors.weather name); seed draws the episode's
        rain (WeatherAugmentation)."""
        self.step = 0
        self.weather = WeatherAugmentation(weather, seed, self.height, self.width, self.horizon_v, self.f)
        self._prepare(world.town)
        self._lit = self._make_look(self.weather)

    def after_step(self, world):
        self.step += 1  # the rain moves with the episode's steps

    def observe(self, world) -> np.ndarray:
        frame = self.render_labelled(world, lit=True)
        rgb, label = cv2.cvtColor(frame, cv2.COLOR_RGBA2RGB), frame[..., 3]
        return self.weather(rgb, self.step, surface=label, yaw=float(world.ego.heading), lit=True)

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
                self._bands.append(GroundBand(fine=fine, T=T, A=A, r0=r0, r1=r1, buf=buf))
        self._clean = self._make_look()
        self._lit = None

    def _make_look(self, weather=None):
        """The colours a frame is drawn in: the clean ones (ClearNoon), or a weather's light and sky folded in
        (its grade is affine, so grading the ground texture, the sky panorama, the colour tables and the haze
        colour once gives the graded frame: warps and haze blends are convex combinations). Draw colours carry
        +0.5 so that int() rounds, as cv2.transform did on the frame."""
        town = self._town
        A, b, tex, coarse = None, np.zeros(3), self.tex, self.tex_coarse
        if weather is not None and not weather.grade_identity:
            A, b = weather.grade[:, :3].astype(float), weather.grade[:, 3].astype(float) + 0.5
            tex, coarse = graded_ground_texture(town, tuple(weather.grade.ravel().tolist()))
        lin = (lambda x: np.asarray(x, float)) if A is None else (lambda x: np.asarray(x, float) @ A.T)
        g = lambda x: lin(x) + b  # noqa: E731  the grade of colours (..., 3)
        rgb = lambda c: tuple(np.clip(g(c), 0, 255).astype(int).tolist())  # noqa: E731
        haze = g(HAZE)
        haze_add = None
        if self._haze_keep is not None:  # the ground's haze: the graded haze colour, rounded once
            add = np.zeros((len(self._haze_a), self.width, 4))
            add[..., :3] = (haze - (0.0 if A is None else 0.5)) * self._haze_a
            haze_add = np.round(add).astype(np.uint8)
        # static face colours (N, 15) and crown colours (dark, lit), graded
        n = len(self._s_rec)
        s_fcol = self._s_rec[:, R_FCOL:R_SHADE] if A is None else \
            g(self._s_rec[:, R_FCOL:R_SHADE].reshape(n, 5, 3)).reshape(n, 15)
        cc = self._s_crown[:, 4:]
        return Look(serial=next(_LOOK_SERIAL), town=town, weather=weather, tex=tex, coarse=coarse, lin=lin, b=b,
                    b15=np.tile(b, 5), haze=haze, border=(*rgb(COL_GRASS.astype(int)), RESP_GRASS),  # as the texture
                    haze_add=haze_add, rear=(g([255, 40, 40]), g([150, 20, 25])),
                    stop=(g([200, 25, 30]), g([150, 150, 150])), outline=rgb((235, 235, 235)),
                    lamp_on={k: rgb(v) for k, v in LAMP_ON.items()}, lamp_off=tuple(rgb(v) for v in LAMP_OFF),
                    s_fcol=s_fcol, s_crown=np.column_stack([g(0.72 * cc), g(cc)]), s_glass=lin(self._win_color),
                    sky=SkyCache())

    def _sky(self, yaw):
        """The sky panorama (ground_row, pan_w) of RGBA pixels as uint32 and the panorama column of each image
        column at this heading (whole columns; wrap them modulo pan_w)."""
        cache = self._look.sky
        if cache.pan is None:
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
            wt = self._look.weather
            if wt is not None and not wt.identity:  # the weather's light and sky, as it would grade the frame
                pan = wt.sky(wt.grade_image(pan))
            # RGBA pixels as one uint32 each: a column gather moves 4-byte items (~10x faster than 4 uint8 planes)
            cache.pan = np.dstack([pan, np.full(pan.shape[:2], LABEL_SKY, np.uint8)]).view(np.uint32)[..., 0]
            cache.cols = np.round(self.col_angle * self.f).astype(np.int64)
        k = int(round(yaw * self.f))
        if cache.key != k:
            cache.key, cache.ncols = k, k - cache.cols
        return cache.pan, cache.ncols

    def _ground(self, out, R, c):
        """Warp the ground texture into rows ground_row..H of out (three distance bands), then haze it by row; the
        rows are kept and reused while the camera has not moved (the ego waits at a light)."""
        look = self._look
        key = (c.tobytes(), R.tobytes(), look.serial)
        if key == self._ground_key:
            out[self.ground_row:] = self._ground_rows
            return
        # world ground plane -> image
        Hw = self.K @ np.column_stack([R[:, 0], R[:, 1], -R @ c])
        W = self.width
        border = look.border
        for band in self._bands:
            T, A, r0, r1, buf = band.T, band.A, band.r0, band.r1, band.buf
            tex = look.tex if band.fine else look.coarse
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
            cv2.add(rows, look.haze_add, dst=rows)
        self._ground_key, self._ground_rows = key, out[self.ground_row:].copy()

    def _agent_table(self, tr, wk):
        """kernels.agent_table of the traffic and walkers in the current look, kept while the traffic arrays stay
        (rebuilt when a vehicle is added)."""
        key = (id(tr.length), id(tr.width), id(tr.paint), tr.n, wk.n, self._look.serial)
        if self._agents is not None and self._agents[0] == key:
            return self._agents[1]
        nw = wk.n
        tab = agent_table(np.concatenate([tr.length, np.ones(nw)]), np.concatenate([tr.width, np.ones(nw)]),
                          agent_colors(tr.paint, nw), tr.n, self._look.lin, self._sec_h)
        self._agents = (key, tab, (tr.length, tr.width, tr.paint))  # the arrays held: their ids stay unique
        return tab

    def _dynamic(self, world, c):
        """Vehicles (wheels, body, cabin, rear lights) and walkers (legs, torso, head) in view: their points (n * 32, 3),
        per box its F row (kernels.F_*) (3n, F_COLS), the camera in each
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
        return agents_in_view(tab, xy, hd, self._cam_xy, self._cam_fwd, self._tan_h, c, SHADE_LUT, self._look.b15)

    def render_labelled(self, world, lit: bool = False) -> np.ndarray:
        """(H, W, 4) uint8: RGB and the surface channel (0 object, 1..250 ground response, 255 sky). lit: drawn in
        the light and sky of the weather of the last reset (WeatherAugmentation(..., lit=True) adds the rest);
        otherwise the clean (ClearNoon) colours."""
        self._prepare(world.town)
        if lit and (self._lit is None or self._lit.town is not world.town):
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
        if v is not None and v.look is look and (c[0] - v.c[0]) ** 2 + (c[1] - v.c[1]) ** 2 < CULL_REUSE_M ** 2 \
                and abs((yaw - v.yaw + np.pi) % (2 * np.pi) - np.pi) < CULL_REUSE_RAD:
            return v
        s = self.static
        d = (self._s_centre - c) @ R.T
        rad = self._s_radius + CULL_REUSE_M
        tan_h = np.tan(np.arctan(self.cx / self.f) + 1.5 * CULL_REUSE_RAD)
        tan_v = np.tan(np.arctan(self.cy / self.f) + 1.5 * CULL_REUSE_RAD)
        ok = (d[:, 2] + rad > NEAR) & (np.hypot(d[:, 0], d[:, 2]) - rad < MAX_DISTANCE)
        ok &= np.abs(d[:, 0]) - rad * np.sqrt(1 + tan_h ** 2) < d[:, 2] * tan_h
        ok &= d[:, 1] - rad * np.sqrt(1 + tan_v ** 2) < d[:, 2] * tan_v  # above the bottom edge
        gs = np.zeros(s.n_groups + 1, bool)
        gs[s.group[ok]] = True
        si = np.flatnonzero(gs[s.group])
        ns = len(si)
        grp = s.group[si]
        first = np.r_[True, grp[1:] != grp[:-1]] if ns else np.zeros(0, bool)
        gid = np.cumsum(first) - 1  # groups numbered 0.. in the set
        rec = self._s_rec[si]
        kind = s.kind[si]
        pts = [rec[:, R_CORNERS:R_FCOL].reshape(-1, 3)]
        n_pts = BOX_PTS * ns
        # tree crowns: one point each
        tree = np.flatnonzero(kind == K_TREE)
        crown = self._s_crown[si[tree]]
        crown_col = look.s_crown[si[tree]]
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
        F = np.empty((ns, F_COLS))
        F[:, F_HALF_L:F_SHADE] = rec[:, R_LIM:R_LIM + 3]  # half length, half width, top
        F[:, F_SHADE:F_COL] = rec[:, R_SHADE:R_LOC]
        F[:, F_COL:] = look.s_fcol[si]
        self._static_set = v = StaticView(
            look=look, c=c.copy(), yaw=yaw, si=si, ns=ns, pts=np.concatenate(pts), F=F,
            loc=rec[:, R_LOC:R_LIM].reshape(-1, 3), kind=kind, gid=gid, gstart=np.flatnonzero(first),
            n_groups=int(first.sum()), cb=BOX_PTS * np.arange(ns), crown_at=crown_at, crown=crown, crown_col=crown_col,
            tree_gid=gid[tree], lamps=lamps, lamp_arrays=lamp_arrays, win=win, glass=look.s_glass[si])
        return v

    def _draw_objects(self, out, world, R, c, yaw):
        """Project every point in one pass, keep the faces that show, paint them far to near with their details."""
        S = self._static_view(R, c, yaw)
        v3 = np.array([c[0], c[1], 1.0])
        dyn = self._dynamic(world, c)
        ns, gs = S.ns, S.n_groups
        loc = (S.loc @ v3).reshape(ns, 2)
        if dyn is None:
            pts, F, kind, gid, gstart, cb, nd = S.pts, S.F, S.kind, S.gid, S.gstart, S.cb, 0
        else:
            dpts, dF, dloc, dkind, typ, iv = dyn
            nd = len(typ)
            base = len(S.pts)
            pts = np.concatenate([S.pts, dpts])
            F = np.concatenate([S.F, dF])
            loc = np.concatenate([loc, dloc])
            kind = np.concatenate([S.kind, dkind])
            gid = np.concatenate([S.gid, gs + np.arange(nd).repeat(OWNER_BOXES)])  # an owner's boxes: one group
            gstart = np.concatenate([S.gstart, ns + OWNER_BOXES * np.arange(nd)])
            cb = np.concatenate([S.cb, (base + OWNER_PTS * np.arange(nd)[:, None]
                                        + BOX_PTS * np.arange(OWNER_BOXES)).ravel()])
        M = len(F)
        if not M:
            return
        # all points: world -> camera -> pixels (SHIFT fractional bits); the faces that show, their colours and
        # painter's keys (groups far to near, a group's boxes face by face, what a face carries - windows, rear
        # lights - right after it (key + 1), a group's extras - crowns, lamps - after its boxes (group key))
        pc, px, bb, ff, fidx, inside, colors, fkey, gkey, gmin, gk, hz = project_and_cull(
            pts, c, R, self.f * (1 << SHIFT), self._px_offset, loc, F, kind, gid, gstart, cb, self._look.haze)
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
        wk, wp, wc = windows(keys, bb, ff, inside, kind, gk, hz, F, S.win, S.glass, look.b, look.haze, z, px)
        dl.polys(wk, wp, 4, wc)
        # rear lights: two small red quads on the back of the body, bright when braking
        if dyn is not None:
            kk = np.flatnonzero((kind[bb] == K_VEHICLE) & (ff == 1) & (gk[bb] < 45.0))
            if len(kk):
                b = bb[kk]
                # the body (box 1) starts BOX_PTS after its owner; the lights follow the owner's boxes
                p0 = cb[b] - BOX_PTS + REAR_LIGHT_PTS
                lights = np.arange(OWNER_PTS - REAR_LIGHT_PTS)  # two quads
                ok = np.flatnonzero(z[p0[:, None] + lights].min(1) >= NEAR)
                if len(ok):
                    braking = world.traffic.accel[dyn[5][(b[ok] - ns) // OWNER_BOXES]] < -1.0
                    col = np.where(braking[:, None], *self._look.rear)
                    a = hz[b[ok]][:, None]
                    col = _clip255(col * (1 - a) + self._look.haze * a).astype(np.int64)
                    dl.polys(np.repeat(keys[kk[ok]], 2), px[p0[ok, None] + lights].reshape(-1, 2), 4,
                             np.repeat(col, 2, 0))

    def _group_extras(self, dl, keys, world, S, c, pc, z, px, gmin):
        """What is drawn after a group's boxes (keys: per group): tree crowns and the lamps of lights and stop
        signs, for the groups nearer than MAX_DISTANCE."""
        near = gmin < MAX_DISTANCE
        SH = 1 << SHIFT
        # tree crowns: a sphere projects to (about) a disc; a lit cap on its upper left
        if len(S.crown):
            dl.discs(*crowns(keys, near, S.crown, S.crown_col, S.tree_gid, S.crown_at, pc, px, self.f * SH,
                             self._look.haze))
        if S.lamps:
            state = world.lights.state
            # per lamp, in one pass: its nearest depth, and whether the camera is on the side its face looks to
            a0, a1, starts, normal, face = S.lamp_arrays
            zmin_l = np.minimum.reduceat(z[a0:a1], starts).tolist()
            facing_l = (np.einsum("ij,ij->i", c[:2] - face, normal) > 0).tolist()
            near_l = near.tolist()
            on, off = self._look.lamp_on, self._look.lamp_off
            signs, outlines, lamps = [], [], []  # (group, point run, colour) / (group, centre, radius, colour)
            for j, (g, light, a, e, pos) in enumerate(S.lamps):
                zmin = zmin_l[j]
                if not near_l[g] or zmin < NEAR:
                    continue
                facing = facing_l[j]
                if light < 0:  # stop sign: an octagon facing the approach (its back is grey)
                    hz = float(self.haze(np.sqrt(np.sum((pos - c) ** 2))))
                    col = self._look.stop[0 if facing else 1]
                    signs.append((g, a, e, _clip255(col * (1 - hz) + self._look.haze * hz).astype(np.int64)))
                    if facing and zmin < 25:
                        outlines.append((g, a, e, self._look.outline))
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
        """A face crossing the near plane: clipped to z >= NEAR, then projected as project_and_cull does; None if nothing
        is left."""
        poly = _clip_near(pts)
        if len(poly) < 3:
            return None
        s = self.f * (1 << SHIFT)
        ox, oy = self._px_offset.tolist()
        return np.array([(int(min(max(x / z * s + ox, -1e7), 1e7)), int(min(max(y / z * s + oy, -1e7), 1e7)))
                         for x, y, z in poly], np.int64)

