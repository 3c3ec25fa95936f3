"""The camera's painter: every object shape of a frame (convex polygons, discs, outlines) filled in one compiled pass.

cv2 fills one shape per call, and a busy frame has several hundred (faces, windows, rear lights, lamps, tree
crowns), most of a few pixels: the calls, not the pixels, cost. DrawList gathers the shapes as arrays with a sort
key (painter's order: far to near) and `draw` paints them in key order in one numba call.

Coordinates come in fixed point with `shift` fractional bits and pixel centres on integers, as cv2's. Coverage rule:
a row y paints the polygon's x-extent over the band y +- BAND (clamped to the polygon), rounded to pixel
centres, both ends included. BAND = 0.3 px paints as many pixels as cv2.fillConvexPoly on average (its filled
edges are fat too); shapes sharing an edge leave no gap (both round the same x).
"""
from __future__ import annotations

import numpy as np
from numba import njit

BAND = 0.3  # [px] half height of the band a row covers (0: the centre line only; 0.5: every touched pixel)
POLY, DISC, OUTLINE = 0, 1, 2


@njit(cache=True, nogil=True)
def _hline(out, y, x0, x1, col):
    if x0 < 0:
        x0 = 0
    if x1 > out.shape[1] - 1:
        x1 = out.shape[1] - 1
    if x0 <= x1:  # (a negative end would slice from the other side)
        out[y, x0:x1 + 1] = col


@njit(cache=True, nogil=True)
def _poly(out, P, a, e, col):
    H = out.shape[0]
    n = e - a
    ymin, ymax = 1e300, -1e300
    for i in range(a, e):
        ymin = min(ymin, P[i, 1])
        ymax = max(ymax, P[i, 1])
    r0 = max(int(np.floor(ymin + 0.5)), 0)
    r1 = min(int(np.floor(ymax + 0.5)), H - 1)
    for y in range(r0, r1 + 1):
        lo = max(y - BAND, ymin)
        hi = min(y + BAND, ymax)
        xl, xr = 1e300, -1e300
        for i in range(n):
            j = a + i + 1 if i + 1 < n else a
            x0, y0 = P[a + i, 0], P[a + i, 1]
            x1, y1 = P[j, 0], P[j, 1]
            if lo <= y0 <= hi:  # a vertex inside the band
                xl = min(xl, x0)
                xr = max(xr, x0)
            if y0 != y1:  # where the edge crosses the band's borders
                s = (x1 - x0) / (y1 - y0)
                for yc in (lo, hi):
                    t = yc - y0
                    if (0.0 <= t <= y1 - y0) or (y1 - y0 <= t <= 0.0):
                        x = x0 + t * s
                        xl = min(xl, x)
                        xr = max(xr, x)
        if xl <= xr:
            _hline(out, y, int(np.floor(xl + 0.5)), int(np.floor(xr + 0.5)), col)


@njit(cache=True, nogil=True)
def _disc(out, cx, cy, r, col):
    H = out.shape[0]
    r0 = max(int(np.floor(cy - r + 0.5)), 0)
    r1 = min(int(np.floor(cy + r + 0.5)), H - 1)
    for y in range(r0, r1 + 1):
        dy = max(abs(y - cy) - BAND, 0.0)  # the band's row nearest the centre
        if dy <= r:
            h = np.sqrt(r * r - dy * dy)
            _hline(out, y, int(np.floor(cx - h + 0.5)), int(np.floor(cx + h + 0.5)), col)


@njit(cache=True, nogil=True)
def _outline(out, P, a, e, col):
    """A closed 1 px polyline: each edge stepped one pixel at a time along its longer axis."""
    H, W = out.shape
    n = e - a
    for i in range(n):
        j = a + i + 1 if i + 1 < n else a
        x0, y0 = P[a + i, 0], P[a + i, 1]
        x1, y1 = P[j, 0], P[j, 1]
        steps = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
        for s in range(steps + 1):
            t = s / steps
            x = int(np.floor(x0 + t * (x1 - x0) + 0.5))
            y = int(np.floor(y0 + t * (y1 - y0) + 0.5))
            if 0 <= x < W and 0 <= y < H:
                out[y, x] = col


@njit(cache=True, nogil=True)
def _draw(out, order, kind, start, end, radius, colors, P):
    """out (H, W) uint32 (RGBA pixels); P (N, 2) float64 pixel coordinates; per shape its kind, point run
    [start, end), radius [px] (discs) and colour (uint32)."""
    for o in order:
        k = kind[o]
        if k == POLY:
            if end[o] - start[o] >= 3:
                _poly(out, P, start[o], end[o], colors[o])
        elif k == DISC:
            _disc(out, P[start[o], 0], P[start[o], 1], radius[o], colors[o])
        else:
            _outline(out, P, start[o], end[o], colors[o])


class DrawList:
    """The shapes of one frame, painted in the order of their sort keys; shapes with equal keys keep the order
    they were added in. Colours are RGB; the fourth channel (the camera's surface label) is set to 0: object.

    Each call adds a block of m shapes: keys (m,) int, points (sum of counts, 2) int fixed point, counts (m,)
    (points per shape) or one count for all, colours (m, 3) int."""

    def __init__(self, shift: int):
        self.shift = shift
        self._blocks = []  # (keys, kind, points, counts, radii or None, colours)

    def polys(self, keys, pts, counts, colors):
        """Convex polygons (any winding)."""
        if len(keys):
            self._blocks.append((keys, POLY, pts, counts, None, colors))

    def discs(self, keys, centres, radii, colors):
        """Filled discs: centres (m, 2) and radii (m,) fixed point."""
        if len(keys):
            self._blocks.append((keys, DISC, centres, 1, radii, colors))

    def outlines(self, keys, pts, counts, colors):
        """Closed 1 px polylines."""
        if len(keys):
            self._blocks.append((keys, OUTLINE, pts, counts, None, colors))

    def draw(self, out: np.ndarray):
        """Paint every shape into out (H, W, 4) uint8 (C-contiguous), in key order."""
        if not self._blocks:
            return
        keys, kind, start, end, radius, colors, pts = [], [], [], [], [], [], []
        n_pts = 0
        for bk, kd, p, cnt, r, c in self._blocks:
            m = len(bk)
            keys.append(bk)
            kind.append(np.full(m, kd, np.int8))
            if np.ndim(cnt) == 0:
                s = n_pts + cnt * np.arange(m, dtype=np.int64)
                e = s + cnt
            else:
                e = n_pts + np.cumsum(cnt)
                s = e - cnt
            start.append(s)
            end.append(e)
            radius.append(np.zeros(m) if r is None else r)
            colors.append(c)
            pts.append(p)
            n_pts += len(p)
        inv = 1.0 / (1 << self.shift)
        c = np.zeros((n_shapes := sum(len(b) for b in keys), 4), np.uint8)
        c[:, :3] = np.concatenate(colors)
        col = c.view(np.uint32).reshape(n_shapes)  # RGBA pixels as one uint32 each, as out is viewed
        order = np.argsort(np.concatenate(keys), kind="stable")
        _draw(out.view(np.uint32)[..., 0], order, np.concatenate(kind), np.concatenate(start), np.concatenate(end),
              np.concatenate(radius) * inv, col, np.concatenate(pts) * inv)
        self._blocks = []
