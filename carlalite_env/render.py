"""Top-down map of a town with its route and traffic (README pictures, render_mode="rgb_array")."""
from __future__ import annotations

import functools

import cv2
import numpy as np

from .world.markings import BROKEN, CENTRE, DASHES, EDGE, road_markings
from .world.town import Town, box_corners

# the map's colours (RGB); the camera has its own (sensors/camera/scene.py), the BEV its channel values
COL_GRASS = (96, 128, 86)
COL_ROAD = (70, 70, 74)
COL_WALK = (160, 156, 148)
COL_MARK = (235, 235, 235)
COL_YELLOW = (230, 200, 60)


class MapCanvas:
    """World <-> pixel transform for a top-down image at ppm pixels per metre, north up."""

    def __init__(self, town: Town, ppm: float):
        self.town, self.ppm = town, ppm
        all_pts = np.concatenate(town.lane_pts + [town.walk.xy])
        self.x0, self.y1 = all_pts[:, 0].min() - 30, all_pts[:, 1].max() + 30
        self.w = int((all_pts[:, 0].max() + 30 - self.x0) * ppm)
        self.h = int((self.y1 - (all_pts[:, 1].min() - 30)) * ppm)

    def px(self, xy):
        xy = np.asarray(xy, float)
        return np.stack([(xy[..., 0] - self.x0) * self.ppm, (self.y1 - xy[..., 1]) * self.ppm], -1)

    def ipx(self, xy, shift=2):
        return (self.px(xy) * (1 << shift)).round().astype(np.int32)


@functools.lru_cache(maxsize=12)
def town_base_image(town: Town, ppm: float = 2.0) -> np.ndarray:
    """Static layer: grass, sidewalks, roads, lane markings, zebras, buildings and trees."""
    cv = MapCanvas(town, ppm)
    img = np.full((cv.h, cv.w, 3), COL_GRASS, np.uint8)
    sh = 2
    for i in range(town.walk.count):
        if town.walk_kind[i] == "sidewalk":
            cv2.polylines(img, [cv.ipx(town.walk.points(i), sh)], False, COL_WALK,
                          max(int(town.sidewalk_width * ppm), 1), cv2.LINE_AA, sh)
    for pts in town.lane_pts:
        cv2.polylines(img, [cv.ipx(pts, sh)], False, COL_ROAD, max(int((town.lane_width + 0.3) * ppm), 1), cv2.LINE_AA, sh)
    draw_lane_markings(img, town, cv.px, ppm)
    for cr in town.crossings:
        if cr.marked:
            seg = town.walk.points(cr.segment)
            cv2.polylines(img, [cv.ipx(seg, sh)], False, COL_MARK, max(int(2.0 * ppm), 1), cv2.LINE_8, sh)
    for b in town.scenery:
        col = tuple(int(c) for c in b[6:9])
        cv2.fillConvexPoly(img, cv.ipx(box_corners(*b[:5]), sh), col, cv2.LINE_AA, sh)
    return img


def draw_lane_markings(img, town: Town, to_px, ppm, solid=COL_MARK, broken=COL_MARK, centre=COL_YELLOW):
    """The town's markings (world.markings, as the BEV draws them): road edges solid, lanes of one direction
    broken (3 m dashes, 3 m gaps), the centre line of two-way roads solid yellow. to_px: world -> pixel map."""
    sh = 2
    colour = {CENTRE: centre, EDGE: solid, BROKEN: broken}
    for m in road_markings(town):
        for piece in m.pieces(DASHES):
            p = (to_px(piece) * (1 << sh)).round().astype(np.int32)
            cv2.polylines(img, [p], False, colour[m.kind], 1, cv2.LINE_AA, sh)


def render_map(town: Town, *, ppm=2.0, route_xy=None, vehicles=None, walkers=None, ego=None, lights=None,
               crop=None) -> np.ndarray:
    """Map with route (blue), NPC vehicles (boxes), walkers (dots), lights (stop-line colours) and the ego (red).

    vehicles/ego: arrays (N, 5) of x, y, yaw, length, width. crop: (cx, cy, half_size_m) for a local view.
    """
    cv = MapCanvas(town, ppm)
    img = town_base_image(town, ppm).copy()
    sh = 2
    if route_xy is not None:
        cv2.polylines(img, [cv.ipx(route_xy, sh)], False, (60, 120, 255), max(int(1.2 * ppm), 1), cv2.LINE_AA, sh)
    if lights is not None:
        for (x, y, h, state) in lights:
            col = {0: (60, 220, 60), 1: (250, 210, 40), 2: (240, 40, 40)}[int(state)]
            nrm = np.array([np.sin(h), -np.cos(h)]) * town.lane_width / 2
            p = np.array([[x, y] + nrm, [x, y] - nrm])
            cv2.polylines(img, [cv.ipx(p, sh)], False, col, max(int(0.8 * ppm), 1), cv2.LINE_AA, sh)
    if vehicles is not None:
        for v in vehicles:
            cv2.fillConvexPoly(img, cv.ipx(box_corners(*v[:5]), sh), (240, 240, 90), cv2.LINE_AA, sh)
    if walkers is not None:
        for w in walkers:
            c = cv.ipx(w[:2], sh)
            cv2.circle(img, tuple(int(a) for a in c), int(0.8 * ppm * (1 << sh)), (250, 120, 200), -1, cv2.LINE_AA, sh)
    if ego is not None:
        cv2.fillConvexPoly(img, cv.ipx(box_corners(*ego[:5]), sh), (230, 40, 40), cv2.LINE_AA, sh)
    if crop is not None:
        cx, cy, half = crop
        p = cv.px([cx, cy])
        hp = int(half * ppm)
        x0, y0 = int(p[0]) - hp, int(p[1]) - hp
        pad = cv2.copyMakeBorder(img, hp, hp, hp, hp, cv2.BORDER_CONSTANT, value=COL_GRASS)
        img = pad[y0 + hp:y0 + 3 * hp, x0 + hp:x0 + 3 * hp]
    return img


def world_layers(world):
    """Agents and lights of a world as render_map arguments."""
    t = world.town
    lights = []
    for j, lane in enumerate(t.stopline_lane):
        if not t.stopline_is_stop[j]:
            lights.append((*t.stopline_xy[j], t.stopline_heading[j], world.lights.lane_state(lane)))
    e = world.ego
    return dict(route_xy=world.route.xy, vehicles=world.traffic.boxes(), walkers=world.walkers.xy,
                ego=np.array([e.position[0], e.position[1], e.heading, 5.0, 2.0]), lights=lights)


def render_frame(env, map_half_m: float = 40.0, ppm: float = 4.0) -> np.ndarray:
    """render_mode frame: the camera (when the env has one) beside a local top-down map, same height."""
    w = env.world
    local = render_map(w.town, ppm=ppm, crop=(w.ego.position[0], w.ego.position[1], map_half_m), **world_layers(w))
    cam = env.sensors.get("camera")
    if cam is None:
        return local
    frame = cam.observe(w)
    h = local.shape[0]
    scale = h / frame.shape[0]
    frame = cv2.resize(frame, (int(frame.shape[1] * scale), h), interpolation=cv2.INTER_LINEAR)
    return np.concatenate([frame, local], axis=1)


def bev_composite(bev: np.ndarray) -> np.ndarray:
    """(S, S, 3) uint8 colour picture of a (15, S, S) BEV, Roach style: road grey, markings white, route blue,
    vehicles yellow, walkers pink, stop lines in their light's colour (the current frame of each)."""
    c = np.zeros((bev.shape[1], bev.shape[2], 3), np.uint8)
    c[bev[0] > 0] = (90, 90, 90)
    c[bev[2] == 120] = (180, 180, 180)
    c[bev[2] == 255] = (255, 255, 255)
    c[bev[1] > 0] = (60, 120, 255)
    c[bev[3] > 0] = (250, 250, 80)
    c[bev[7] > 0] = (250, 120, 200)
    c[bev[11] == 80] = (60, 220, 60)
    c[bev[11] == 170] = (250, 210, 40)
    c[bev[11] == 255] = (240, 40, 40)
    return c
