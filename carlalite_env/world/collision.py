"""Oriented-box collision tests (separating axis theorem), vectorised over box pairs."""
from __future__ import annotations

import numpy as np
from numba import njit


def obb_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a, b: (N, 4, 2) box corners. True where box a[i] overlaps box b[i] (SAT over the 4 edge normals)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.ndim == 2:
        a, b = a[None], b[None]
    axes = np.concatenate([a[:, 1:3] - a[:, 0:2], b[:, 1:3] - b[:, 0:2]], axis=1)  # (N, 4, 2) edge directions
    axes = np.stack([-axes[..., 1], axes[..., 0]], -1)
    pa = np.einsum("nkd,ncd->nkc", axes, a)
    pb = np.einsum("nkd,ncd->nkc", axes, b)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep.any(-1)


def points_in_box(points: np.ndarray, cx, cy, yaw, length, width, margin=0.0) -> np.ndarray:
    """Which points (N, 2) lie inside the box dilated by margin (walkers as discs of radius margin)."""
    d = np.asarray(points, float) - np.array([cx, cy])
    c, s = np.cos(yaw), np.sin(yaw)
    lon = d[:, 0] * c + d[:, 1] * s
    lat = -d[:, 0] * s + d[:, 1] * c
    return (np.abs(lon) <= length / 2 + margin) & (np.abs(lat) <= width / 2 + margin)


# ------------------------------------------------------------------ compiled: the ego's contacts, every step
_SX = np.array([0.5, -0.5, -0.5, 0.5])  # box corners counter-clockwise from front-left, as town.box_corners
_SY = np.array([0.5, 0.5, -0.5, -0.5])


@njit(cache=True, nogil=True)
def box(cx, cy, yaw, length, width):
    """(4, 2) corners of one box, as town.box_corners."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty((4, 2))
    for k in range(4):
        dx, dy = length * _SX[k], width * _SY[k]
        out[k, 0] = cx + c * dx - s * dy
        out[k, 1] = cy + s * dx + c * dy
    return out


@njit(cache=True, nogil=True)
def _separated_on(src, a, b):
    """Whether an edge normal of box src (its first two edges) separates boxes a and b."""
    for e in range(2):
        nx, ny = -(src[e + 1, 1] - src[e, 1]), src[e + 1, 0] - src[e, 0]
        amin, amax, bmin, bmax = np.inf, -np.inf, np.inf, -np.inf
        for k in range(4):
            pa = nx * a[k, 0] + ny * a[k, 1]
            pb = nx * b[k, 0] + ny * b[k, 1]
            amin, amax = min(amin, pa), max(amax, pa)
            bmin, bmax = min(bmin, pb), max(bmax, pb)
        if amax < bmin or bmax < amin:
            return True
    return False


@njit(cache=True, nogil=True)
def ego_contacts(corners, px, py, yaw, length, width, veh_xy, veh_heading, veh_length, veh_width, walk_xy,
                 walk_radius, raster, ox, oy, inv_res):
    """What the ego box (corners (4, 2), centre, yaw, size) touches now, as obb_overlap and points_in_box would
    say: vehicles within 6 m (indices), walkers within 4 m (discs of walk_radius; indices), and whether a corner
    or edge midpoint lies on a static obstacle of the lookup raster (origin ox, oy; inv_res px/m)."""
    hits = []
    for i in range(len(veh_xy)):
        dx, dy = veh_xy[i, 0] - px, veh_xy[i, 1] - py
        if dx * dx + dy * dy < 6.0 ** 2:  # broad phase: bounding discs
            b = box(veh_xy[i, 0], veh_xy[i, 1], veh_heading[i], veh_length[i], veh_width[i])
            if not (_separated_on(corners, corners, b) or _separated_on(b, corners, b)):
                hits.append(i)
    walk = []
    c, s = np.cos(yaw), np.sin(yaw)
    for i in range(len(walk_xy)):
        dx, dy = walk_xy[i, 0] - px, walk_xy[i, 1] - py
        if dx * dx + dy * dy < 4.0 ** 2:
            lon, lat = dx * c + dy * s, -dx * s + dy * c
            if abs(lon) <= length / 2 + walk_radius and abs(lat) <= width / 2 + walk_radius:
                walk.append(i)
    static = False
    H, W = raster.shape
    for k in range(8):  # the corners, then the edge midpoints
        if k < 4:
            x, y = corners[k, 0], corners[k, 1]
        else:
            j = k - 4
            x, y = 0.5 * (corners[j, 0] + corners[j - 1, 0]), 0.5 * (corners[j, 1] + corners[j - 1, 1])
        col = min(max(np.int64((x - ox) * inv_res + 0.5), 0), W - 1)
        row = min(max(np.int64((oy - y) * inv_res + 0.5), 0), H - 1)
        static |= raster[row, col] != 0
    return np.array(hits, np.int64), np.array(walk, np.int64), static


@njit(cache=True, nogil=True)
def npc_junction_contacts(xy, heading, length, width, on_connector, near_lane_end):
    """NPC pairs (i < j) whose boxes overlap, i on a junction connector and j on a connector or within 6 m of a
    lane end, their centres closer than 6 m: (K, 2) indices, as obb_overlap over those pairs would find."""
    out = []
    for i in range(len(xy)):
        if not on_connector[i]:
            continue
        bi = box(xy[i, 0], xy[i, 1], heading[i], length[i], width[i])
        for j in range(len(xy)):
            if j == i or not near_lane_end[j]:
                continue
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            if dx * dx + dy * dy < 6.0 ** 2:
                bj = box(xy[j, 0], xy[j, 1], heading[j], length[j], width[j])
                if not (_separated_on(bi, bi, bj) or _separated_on(bj, bi, bj)):
                    out.append((min(i, j), max(i, j)))
    res = np.empty((len(out), 2), np.int64)
    for k in range(len(out)):
        res[k, 0], res[k, 1] = out[k]
    return res


@njit(cache=True, nogil=True)
def within(xy, px, py, radius):
    """Indices of the points xy (N, 2) closer than radius to (px, py)."""
    out = []
    for i in range(len(xy)):
        dx, dy = xy[i, 0] - px, xy[i, 1] - py
        if dx * dx + dy * dy < radius * radius:
            out.append(i)
    return np.array(out, np.int64)
