"""Plane geometry on polylines: resampling, offsets, Bezier connectors, packed polyline sets.

Frame: x east, y north [m]; headings counter-clockwise from +x [rad]. Traffic drives on the right (as CARLA).
"""
from __future__ import annotations

import numpy as np
from numba import njit

DS = 0.5  # [m] spacing of every resampled polyline (lanes, sidewalks, routes)


def wrap_angle(a):
    """Wrap an angle (or array) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def polyline_length(pts: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))


def resample(pts: np.ndarray, ds: float = DS) -> np.ndarray:
    """Resample a polyline at a uniform arc-length spacing ds; both end points are kept."""
    pts = np.asarray(pts, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts, s = pts[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    n = max(int(np.ceil(s[-1] / ds)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def headings(pts: np.ndarray) -> np.ndarray:
    """Tangent heading at every vertex (central differences)."""
    d = np.gradient(pts, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def offset(pts: np.ndarray, lateral: float) -> np.ndarray:
    """Offset a polyline sideways; lateral > 0 is to the right of the direction of travel."""
    h = headings(pts)
    return pts + lateral * np.stack([np.sin(h), -np.cos(h)], axis=1)


def bezier(p0, h0, p3, h3, ds: float = DS) -> np.ndarray:
    """Cubic Bezier from p0 (heading h0) to p3 (heading h3): the shape of a junction connector."""
    p0, p3 = np.asarray(p0, float), np.asarray(p3, float)
    d = 0.42 * np.linalg.norm(p3 - p0)
    p1 = p0 + d * np.array([np.cos(h0), np.sin(h0)])
    p2 = p3 - d * np.array([np.cos(h3), np.sin(h3)])
    t = np.linspace(0, 1, 200)[:, None]
    pts = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
    return resample(pts, ds)


def smooth_corners(pts: np.ndarray, radius: float) -> np.ndarray:
    """Replace each interior corner of a coarse polyline by a circular-ish fillet (quadratic Bezier)."""
    pts = np.asarray(pts, float)
    if len(pts) < 3 or radius <= 0:
        return pts
    out = [pts[0]]
    for i in range(1, len(pts) - 1):
        a, b, c = pts[i - 1], pts[i], pts[i + 1]
        r = min(radius, 0.45 * np.linalg.norm(b - a), 0.45 * np.linalg.norm(c - b))
        u, w = (a - b) / np.linalg.norm(a - b), (c - b) / np.linalg.norm(c - b)
        q0, q2 = b + r * u, b + r * w
        t = np.linspace(0, 1, 24)[:, None]
        out.extend((1 - t) ** 2 * q0 + 2 * (1 - t) * t * b + t**2 * q2)
    out.append(pts[-1])
    return np.asarray(out)


@njit(cache=True, nogil=True)
def _interpolate(xy, heading, start, n_points, idx, s):
    """PolylineSet.interpolate for 1-D idx, s: point j of polyline i is at arc length j DS, the position linear
    between points, the heading the segment's. (One compiled loop: the numpy version's ~8 array ops cost ~5x.)"""
    n = len(idx)
    out = np.empty((n, 2))
    h = np.empty(n)
    for a in range(n):
        f = max(s[a], 0.0) / DS
        j = max(min(np.int64(f), n_points[idx[a]] - 2), 0)
        t = min(max(f - j, 0.0), 1.0)
        k = start[idx[a]] + j
        out[a, 0] = xy[k, 0] * (1 - t) + xy[k + 1, 0] * t
        out[a, 1] = xy[k, 1] * (1 - t) + xy[k + 1, 1] * t
        h[a] = heading[k]
    return out, h


class PolylineSet:
    """Many polylines packed in flat arrays so that positions of many agents interpolate in one numpy call.

    Every polyline is resampled at DS; point j of polyline i is at arc length j * DS (the last gap is shorter).
    """

    def __init__(self, polylines: list[np.ndarray]):
        self.count = len(polylines)
        lens = [len(p) for p in polylines]
        self.start = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)  # [P+1]
        self.xy = np.concatenate(polylines, axis=0) if polylines else np.zeros((0, 2))
        self.heading = np.concatenate([headings(p) for p in polylines]) if polylines else np.zeros(0)
        self.length = np.array([polyline_length(p) for p in polylines])  # [m]
        self.n_points = np.array(lens, dtype=np.int64)

    def points(self, i: int) -> np.ndarray:
        return self.xy[self.start[i]:self.start[i + 1]]

    def interpolate(self, idx: np.ndarray, s: np.ndarray):
        """Positions (..., 2) and headings (...) at arc lengths s along polylines idx (arrays of one shape, or
        broadcast to one)."""
        idx, s = np.asarray(idx, np.int64), np.asarray(s, np.float64)
        if idx.ndim == 1 and idx.shape == s.shape:  # every agent each step: no reshaping
            return _interpolate(self.xy, self.heading, self.start, self.n_points, idx, s)
        shape = np.broadcast_shapes(idx.shape, s.shape)
        xy, h = _interpolate(self.xy, self.heading, self.start, self.n_points,
                             np.broadcast_to(idx, shape).ravel(), np.broadcast_to(s, shape).ravel())
        return xy.reshape(*shape, 2), h.reshape(shape)

    def project(self, i: int, p: np.ndarray, lo: int = 0, hi: int | None = None):
        """Nearest point of polyline i to p within vertex window [lo, hi): (vertex index, distance)."""
        pts = self.points(i)
        hi = len(pts) if hi is None else min(hi, len(pts))
        lo = max(0, min(lo, hi - 1))
        d2 = np.sum((pts[lo:hi] - p) ** 2, axis=1)
        j = int(np.argmin(d2))
        return lo + j, float(np.sqrt(d2[j]))
