"""Road markings of a town, written once for every renderer: the camera's ground texture
(carlalite_env/sensors/camera/scene.py), the BEV's marking channel (sensors/bev.py) and the map picture
(render.py) draw these polylines.

Per road (town.roads; its centre line town.road_center at DS spacing; lateral offsets as world.geometry.offset,
> 0 to the right of the road's direction): a two-way road has nf lanes right of its centre line and nb left of
it, a one-way road its nf lanes centred on the line. Its markings, in the order they are painted:
- centre: between the two directions of a two-way road, at 0;
- broken: between the lanes of one direction, dashed (forward lanes first);
- edge: the road's two edges (road_edges), left then right.
A renderer that deliberately draws a road differently says so by these parameters, not by another copy: the
camera paints a double yellow centre line (centre_offset_m=0.15: two lines at -+0.15 m), edge lines 0.3 m inside
the edges (edge_inset_m=0.3) and 3 m dashes with 4 m gaps (CAMERA_DASHES); the BEV and the map paint one centre
line at 0, the edges on the edges and 3 m dashes with 3 m gaps (DASHES).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .geometry import DS, offset
from .town import Town

CENTRE, BROKEN, EDGE = "centre", "broken", "edge"
KINDS = (CENTRE, BROKEN, EDGE)


@dataclass(frozen=True)
class DashPattern:
    """Broken lines: dash_m of paint, then gap_m of none, from the start of the line."""

    dash_m: float
    gap_m: float

    def __post_init__(self):
        if not (self.dash_m >= DS and self.gap_m >= 0):
            raise ValueError(f"dash_m >= {DS} (one polyline step) and gap_m >= 0, got {self.dash_m}, {self.gap_m}")

    def pieces(self, xy: np.ndarray) -> list[np.ndarray]:
        """The dashes of a polyline at DS spacing: one every (dash + gap) m, each dash_m long (its end point
        included)."""
        period, n = int((self.dash_m + self.gap_m) / DS), int(self.dash_m / DS) + 1
        return [xy[k:k + n] for k in range(0, len(xy) - 1, period)]


DASHES = DashPattern(dash_m=3.0, gap_m=3.0)  # the BEV and the map
CAMERA_DASHES = DashPattern(dash_m=3.0, gap_m=4.0)  # the camera's ground texture


@dataclass(frozen=True, eq=False)
class Marking:
    """One marking line: its kind (KINDS), road index, lateral offset [m] from the road's centre line and its
    polyline (N, 2) [m] at DS spacing."""

    kind: str
    road: int
    lat: float
    xy: np.ndarray

    def pieces(self, dashes: DashPattern) -> list[np.ndarray]:
        """What to paint: the whole line, or a broken line's dashes."""
        return dashes.pieces(self.xy) if self.kind == BROKEN else [self.xy]


def road_edges(town: Town, ri: int) -> tuple[float, float]:
    """Lateral offsets [m] of road ri's left and right edges from its centre line."""
    nf, nb = town.roads[ri]["lanes"]
    w = town.lane_width
    return (-nf * w / 2, nf * w / 2) if nb == 0 else (-nb * w, nf * w)


@functools.lru_cache(maxsize=24)
def road_markings(town: Town, *, centre_offset_m: float = 0.0, edge_inset_m: float = 0.0) -> tuple[Marking, ...]:
    """Every marking of the town, road by road in painting order (see the module doc). centre_offset_m > 0: a
    double centre line at -+centre_offset_m; edge_inset_m: edge lines that far inside the road's edges."""
    if centre_offset_m < 0 or edge_inset_m < 0:
        raise ValueError(f"centre_offset_m and edge_inset_m must be >= 0, got {centre_offset_m}, {edge_inset_m}")
    out = []
    w = town.lane_width
    for ri, r in enumerate(town.roads):
        c = town.road_center[ri]
        nf, nb = r["lanes"]
        left, right = road_edges(town, ri)
        if nb == 0:
            lats = [((k - nf / 2) * w, BROKEN) for k in range(1, nf)]
        else:
            lats = [(-centre_offset_m, CENTRE), (centre_offset_m, CENTRE)] if centre_offset_m else [(0.0, CENTRE)]
            lats += [(k * w, BROKEN) for k in range(1, nf)] + [(-k * w, BROKEN) for k in range(1, nb)]
        lats += [(left + edge_inset_m, EDGE), (right - edge_inset_m, EDGE)]
        out += [Marking(kind=kind, road=ri, lat=lat, xy=offset(c, lat)) for lat, kind in lats]
    return tuple(out)
