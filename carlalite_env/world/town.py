"""One builder for every town: reads a town file (data/towns/TownXX.json) into lanes, junctions, lights,
crosswalks, sidewalks, scenery and lookup rasters.

A town file holds nodes (junction centres, with their control: signal | stop | none) and roads between nodes
(lane counts per direction, optional via points for curves). Everything else is derived here, the same way for
every town:
- road lanes: the road centreline offset to the right of travel (right-hand traffic, as CARLA), trimmed at
  each end by the junction radius;
- junction connectors: Bezier curves from every entering lane to the exits its lane position allows
  (left turns from the leftmost lane, right turns from the rightmost, straight lane-to-lane), each labelled
  LEFT / RIGHT / STRAIGHT for the route commands;
- a conflict matrix between the connectors of a junction (crossing paths or a shared exit lane);
- stop lines, traffic-light groups (opposite approaches share a phase), crosswalks and sidewalks;
- scenery: buildings, trees and poles, seeded by the town file, that the camera draws and the ego can hit.
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from importlib import resources

import cv2
import numpy as np

from .geometry import DS, PolylineSet, bezier, headings, offset, polyline_length, resample, smooth_corners, wrap_angle

TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, TURN_FOLLOW = "left", "right", "straight", "follow"
CONTROLS = ("signal", "stop", "none")
RASTER_RES = 0.5  # [m/px] lookup rasters (lane id, drivable, static obstacles)
CROSSWALK_DEPTH = 3.0  # [m] along the road
STOPLINE_BACK = 1.0  # [m] stop line this far before a crosswalk (or the junction entry where there is none)
CONFLICT_M = 2.8  # [m] connectors whose centre lines come closer than this conflict (two 2 m cars + margin)
CAR_BOX = (5.6, 3.0)  # [m] footprint swept along connectors to find conflicts: a large car plus ~0.5 m of tracking error a side


@dataclass
class Lane:
    index: int
    id: str
    kind: str  # "road" | "connector"
    width: float  # [m]
    speed_limit: float  # [m/s]
    node_from: str
    node_to: str
    road: int = -1  # road index (road lanes)
    direction: int = 0  # +1 along the road's from->to, -1 against (road lanes)
    slot: int = 0  # 0 = leftmost lane of its direction
    turn: str = ""  # connectors: left | right | straight
    junction: str = ""  # connectors: node id
    successors: list = field(default_factory=list)
    predecessors: list = field(default_factory=list)
    left: int = -1  # neighbour lane of the same direction (road lanes)
    right: int = -1
    stop_s: float = -1.0  # road lanes entering a controlled junction: arc length of the stop line [m]
    control: str = "none"  # control of the junction this lane enters


@dataclass
class Crossing:
    """A walker crossing of a road: a zebra at a junction approach or an unmarked mid-block crossing."""

    segment: int  # walker segment index
    lanes: np.ndarray  # lanes it crosses
    s: np.ndarray  # arc length on each lane where it crosses [m]
    signal_lanes: np.ndarray  # entering lanes whose light must be red before walkers start (signalised)
    marked: bool


class Town:
    """Static description of a town, built from its data file; shared by every episode in that town."""

    def __init__(self, spec: dict):
        self.spec = spec
        self.name = spec["name"]
        self.lane_width = float(spec.get("lane_width", 3.5))
        self.sidewalk_width = float(spec.get("sidewalk_width", 3.0))
        self.nodes = {k: dict(v) for k, v in spec["nodes"].items()}
        self.roads = spec["roads"]
        for k, v in self.nodes.items():
            if v.get("control", "none") not in CONTROLS:
                raise ValueError(f"{self.name}: node {k} control {v.get('control')!r}; valid: {CONTROLS}")
        self._build_roads()
        self._build_connectors()
        self._finalise_lanes()
        self._build_walker_network()
        self._build_lights()
        self._build_scenery()
        self._build_rasters()

    # ------------------------------------------------------------------ roads
    def _node_degree(self, n):
        return sum((r["from"] == n) + (r["to"] == n) for r in self.roads)

    def _junction_radius(self, n):
        """Distance from the node centre at which roads end: half the widest crossing road plus a margin."""
        if n in self._radius:
            return self._radius[n]
        widths = [sum(r["lanes"]) * self.lane_width / 2 for r in self.roads if n in (r["from"], r["to"])]
        deg = self._node_degree(n)
        if deg <= 2:
            # a bend between two roads: leave room for a connector of ~12 m radius
            dirs = []
            for r_ in self.roads:
                for end, nxt in ((r_["from"], ([*r_.get("via", []), self.nodes[r_["to"]]["xy"]])[0]),
                                 (r_["to"], ([self.nodes[r_["from"]]["xy"], *r_.get("via", [])])[-1])):
                    if end == n:
                        d = np.asarray(nxt, float) - np.asarray(self.nodes[n]["xy"], float)
                        dirs.append(d / np.linalg.norm(d))
            turn = np.pi - np.arccos(np.clip(dirs[0] @ dirs[1], -1, 1)) if len(dirs) == 2 else 0.0
            r = float(np.clip(12.0 * np.tan(turn / 2), 1.0, 30.0))
        else:
            r = max(widths) + float(self.nodes[n].get("margin", 3.0))
        self._radius[n] = r
        return r

    def _build_roads(self):
        self._radius = {}
        self.lanes: list[Lane] = []
        self.lane_pts: list[np.ndarray] = []
        self.road_center: list[np.ndarray] = []
        self.road_ends = []  # per road: (lanes entering 'to', lanes leaving 'from', lanes entering 'from', leaving 'to')
        default_limit = float(self.spec.get("speed_limit", 8.33))
        for ri, r in enumerate(self.roads):
            for k in ("from", "to"):
                if r[k] not in self.nodes:
                    raise ValueError(f"{self.name}: road {ri} {k} node {r[k]!r} not among {sorted(self.nodes)}")
            coarse = np.array([self.nodes[r["from"]]["xy"], *r.get("via", []), self.nodes[r["to"]]["xy"]], float)
            c = resample(smooth_corners(coarse, float(r.get("bend_radius", 20.0))), 0.25)
            a, b = self._junction_radius(r["from"]), self._junction_radius(r["to"])
            s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
            if s[-1] - a - b < 10:
                raise ValueError(f"{self.name}: road {ri} {r['from']}->{r['to']} too short ({s[-1]:.1f} m)")
            c = resample(c[(s >= a) & (s <= s[-1] - b)], DS)
            self.road_center.append(c)
            nf, nb = r["lanes"]
            w = self.lane_width
            limit = float(r.get("speed_limit", default_limit))
            oneway = nb == 0
            ends = {"in_to": [], "out_from": [], "in_from": [], "out_to": []}
            for direction, n, base in ((1, nf, c), (-1, nb, c[::-1])):
                ids = []
                for i in range(n):
                    lat = (i + 0.5 - n / 2) * w if oneway else (i + 0.5) * w
                    # slot 0 is the leftmost (innermost) lane: smallest offset to the right
                    pts = resample(offset(base, lat), DS)
                    li = len(self.lanes)
                    nf_, nt_ = (r["from"], r["to"]) if direction == 1 else (r["to"], r["from"])
                    self.lanes.append(Lane(li, f"r{ri}{'f' if direction == 1 else 'b'}{i}", "road", w, limit,
                                           nf_, nt_, road=ri, direction=direction, slot=i))
                    self.lane_pts.append(pts)
                    ids.append(li)
                for i in range(len(ids) - 1):
                    self.lanes[ids[i]].right = ids[i + 1]
                    self.lanes[ids[i + 1]].left = ids[i]
                if direction == 1:
                    ends["in_to"], ends["out_from"] = ids, ids
                else:
                    ends["in_from"], ends["out_to"] = ids, ids
            self.road_ends.append(ends)

    def _incoming(self, n):
        """(road, lanes entering n) and (road, lanes leaving n) for every road at node n."""
        inc, out = [], []
        for ri, r in enumerate(self.roads):
            e = self.road_ends[ri]
            if r["to"] == n:
                if e["in_to"]:
                    inc.append((ri, e["in_to"]))
                if e["out_to"]:
                    out.append((ri, e["out_to"]))
            if r["from"] == n:
                if e["in_from"]:
                    inc.append((ri, e["in_from"]))
                if e["out_from"]:
                    out.append((ri, e["out_from"]))
        return inc, out

    # ------------------------------------------------------------- junctions
    def _build_connectors(self):
        self.connectors_at: dict[str, list[int]] = {}
        for n in self.nodes:
            inc, out = self._incoming(n)
            conns = []
            for ri, in_lanes in inc:
                h_in = headings(self.lane_pts[in_lanes[0]])[-1]
                exits = []
                for ro, out_lanes in out:
                    if ro == ri and self.roads[ri]["lanes"][1] > 0:
                        continue  # no U-turns
                    h_out = headings(self.lane_pts[out_lanes[0]])[0]
                    d = float(wrap_angle(h_out - h_in))
                    if abs(d) > np.radians(150):
                        continue
                    turn = TURN_STRAIGHT if abs(d) < np.radians(35) else (TURN_LEFT if d > 0 else TURN_RIGHT)
                    exits.append((turn, d, out_lanes))
                if not exits:
                    raise ValueError(f"{self.name}: node {n}: road {ri} enters a dead end")
                for i_in, i_out, turn in self._assign_lanes(len(in_lanes), exits):
                    a, b = in_lanes[i_in], i_out
                    pa, pb = self.lane_pts[a], self.lane_pts[b]
                    pts = bezier(pa[-1], headings(pa)[-1], pb[0], headings(pb)[0])
                    li = len(self.lanes)
                    # a choice of exits makes a junction command (LEFT/RIGHT/STRAIGHT); one exit is LANEFOLLOW
                    turn_label = turn if len(exits) >= 2 else TURN_FOLLOW
                    self.lanes.append(Lane(li, f"{n}:{self.lanes[a].id}>{self.lanes[b].id}", "connector",
                                           self.lane_width, min(self.lanes[a].speed_limit, self.lanes[b].speed_limit),
                                           n, n, turn=turn_label, junction=n))
                    self.lane_pts.append(pts)
                    self.lanes[a].successors.append(li)
                    self.lanes[li].successors.append(b)
                    conns.append(li)
            self.connectors_at[n] = conns

    @staticmethod
    def _assign_lanes(n_in, exits):
        """Which entering lane may take which exit (left turns leftmost, right turns rightmost)."""
        pairs = []
        straight = [e for e in exits if e[0] == TURN_STRAIGHT]
        lefts = [e for e in exits if e[0] == TURN_LEFT]
        rights = [e for e in exits if e[0] == TURN_RIGHT]
        served = set()
        for _, _, out in straight:
            m = len(out)
            for i in range(n_in):
                j = i if n_in == m else (round(i * (m - 1) / (n_in - 1)) if n_in > 1 else 0)
                pairs.append((i, out[j], TURN_STRAIGHT))
                served.add(i)
        for _, _, out in lefts:
            for i in range(n_in if not straight else 1):
                if straight and i != 0:
                    continue
                if not straight and i >= max(1, n_in // 2) and rights:
                    continue
                pairs.append((i, out[min(i, len(out) - 1)], TURN_LEFT))
                served.add(i)
        for _, _, out in rights:
            for i in range(n_in):
                if straight and i != n_in - 1:
                    continue
                if not straight and i < max(1, n_in // 2) and lefts and n_in > 1:
                    continue
                pairs.append((i, out[max(len(out) - n_in + i, 0)], TURN_RIGHT))
                served.add(i)
        if len(served) < n_in:  # e.g. a 3-lane road into a T: middle lanes join the nearest turn
            for i in set(range(n_in)) - served:
                turn, _, out = (lefts or rights)[0]
                pairs.append((i, out[min(i, len(out) - 1)], turn))
        return pairs

    def _finalise_lanes(self):
        self.polylines = PolylineSet(self.lane_pts)
        for ln in self.lanes:
            for s in ln.successors:
                self.lanes[s].predecessors.append(ln.index)
        L = len(self.lanes)
        self.n_lanes = L
        self.lane_length = self.polylines.length.copy()
        self.lane_is_connector = np.array([ln.kind == "connector" for ln in self.lanes])
        self.lane_speed_limit = np.array([ln.speed_limit for ln in self.lanes])
        # connectors indexed 0..C-1 for the conflict matrix and occupancy counts
        self.connector_ids = np.flatnonzero(self.lane_is_connector)
        self.connector_of_lane = np.full(L, -1, np.int64)
        self.connector_of_lane[self.connector_ids] = np.arange(len(self.connector_ids))
        C = len(self.connector_ids)
        self.conflict = np.zeros((C, C), bool)
        for n, conns in self.connectors_at.items():
            for a in conns:
                for b in conns:
                    if a >= b:
                        continue
                    la, lb = self.lanes[a], self.lanes[b]
                    same_entry = la.predecessors == lb.predecessors
                    same_exit = la.successors == lb.successors
                    if same_entry:
                        hit = False  # vehicles on the same entry lane queue behind each other
                    elif same_exit:
                        hit = True
                    else:
                        hit = self._paths_collide(a, b)
                    if hit:
                        ca, cb = self.connector_of_lane[a], self.connector_of_lane[b]
                        self.conflict[ca, cb] = self.conflict[cb, ca] = True
        # entering lanes: where they must stop
        self.lane_control = np.array(["none"] * L, dtype=object)
        for ln in self.lanes:
            if ln.kind != "road":
                continue
            ctrl = self.nodes[ln.node_to].get("control", "none")
            ln.control = ctrl
            has_cw = self._has_crosswalks(ln.node_to)
            back = (CROSSWALK_DEPTH + STOPLINE_BACK) if has_cw else STOPLINE_BACK
            ln.stop_s = max(float(self.lane_length[ln.index]) - back, 0.0)
        self.lane_stop_s = np.array([ln.stop_s for ln in self.lanes])
        self.lane_enters_junction = np.array(
            [ln.kind == "road" and self._node_degree(ln.node_to) >= 3 for ln in self.lanes])
        self.successors = [np.array(ln.successors, np.int64) for ln in self.lanes]
        for ln in self.lanes:
            if not ln.successors:
                raise ValueError(f"{self.name}: lane {ln.id} has no successor (dead end)")
        self.total_lane_km = float(self.lane_length[~self.lane_is_connector].sum() / 1000.0)

    def _paths_collide(self, a, b):
        """Whether cars following connectors a and b can touch: oriented boxes (a 5.2 x 2.2 m car with margin)
        swept along both paths every metre, including the first and last metres of the adjacent lanes."""
        from .collision import obb_overlap

        def poses(li):
            pts, hd = self.lane_pts[li][::2], headings(self.lane_pts[li])[::2]
            return pts, hd

        pa, ha = poses(a)
        pb, hb = poses(b)
        d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
        if d.min() < CONFLICT_M:
            return True
        i, j = np.nonzero(d < 6.0)
        if not len(i):
            return False
        ca = box_corners(pa[i, 0], pa[i, 1], ha[i], CAR_BOX[0], CAR_BOX[1])
        cb = box_corners(pb[j, 0], pb[j, 1], hb[j], CAR_BOX[0], CAR_BOX[1])
        return bool(obb_overlap(ca, cb).any())

    def _has_crosswalks(self, n):
        return self._node_degree(n) >= 3 and self.nodes[n].get("crosswalks", True)

    # --------------------------------------------------------------- walkers
    def _build_walker_network(self):
        """Sidewalks on both sides of every road with sidewalks, corners, zebras and mid-block crossings."""
        segs, seg_kind = [], []
        vert_xy: list[np.ndarray] = []

        def vertex(p):
            for i, q in enumerate(vert_xy):
                if np.linalg.norm(q - p) < 0.6:
                    return i
            vert_xy.append(np.asarray(p, float))
            return len(vert_xy) - 1

        seg_ends = []
        self.crossings: list[Crossing] = []
        end_at_node = {}  # (node, road, side) -> vertex
        for ri, r in enumerate(self.roads):
            if not r.get("sidewalks", True):
                continue
            c = self.road_center[ri]
            nf, nb = r["lanes"]
            half = (nf + nb) * self.lane_width / 2
            if nb == 0:
                lat_r, lat_l = half + self.sidewalk_width / 2, -(half + self.sidewalk_width / 2)
            else:
                lat_r, lat_l = nf * self.lane_width + self.sidewalk_width / 2, -(nb * self.lane_width + self.sidewalk_width / 2)
            L = polyline_length(c)
            s = np.arange(len(c)) * DS
            for side, lat in (("R", lat_r), ("L", lat_l)):
                full = offset(c, lat)
                a = CROSSWALK_DEPTH / 2 if self._has_crosswalks(r["from"]) else 0.0
                b = L - (CROSSWALK_DEPTH / 2 if self._has_crosswalks(r["to"]) else 0.0)
                mid = 0.5 * (a + b)
                for lo, hi in ((a, mid), (mid, b)):
                    pts = resample(full[(s >= lo - 1e-6) & (s <= hi + 1e-6)], DS)
                    if len(pts) < 2:
                        continue
                    va, vb = vertex(pts[0]), vertex(pts[-1])
                    segs.append(pts), seg_kind.append("sidewalk"), seg_ends.append((va, vb))
                end_at_node[(r["from"], ri, side)] = vertex(resample(full[s >= a - 1e-6], DS)[0])
                end_at_node[(r["to"], ri, side)] = vertex(resample(full[s <= b + 1e-6], DS)[-1])
            # crossings: zebras at junction ends, one unmarked crossing mid-block on long roads
            spots = []
            if self._has_crosswalks(r["from"]):
                spots.append((CROSSWALK_DEPTH / 2, r["from"], True))
            if self._has_crosswalks(r["to"]):
                spots.append((L - CROSSWALK_DEPTH / 2, r["to"], True))
            if L > 50:
                spots.append((0.5 * L, None, False))
            for s_c, node, marked in spots:
                k = min(int(round(s_c / DS)), len(c) - 1)
                h = headings(c)[k]
                nrm = np.array([np.sin(h), -np.cos(h)])
                pa, pb = c[k] + lat_r * nrm, c[k] + lat_l * nrm
                pts = resample(np.stack([pa, pb]), DS)
                va, vb = vertex(pa), vertex(pb)
                si = len(segs)
                segs.append(pts), seg_kind.append("zebra" if marked else "jaywalk"), seg_ends.append((va, vb))
                lanes, ss, sig = [], [], []
                e = self.road_ends[ri]
                for li in e["in_to"]:  # direction +1: arc length measured from the 'from' end
                    lanes.append(li), ss.append(min(s_c, self.lane_length[li]))
                    if node == r["to"]:
                        sig.append(li)
                for li in e["in_from"]:
                    lanes.append(li), ss.append(min(max(L - s_c, 0.0), self.lane_length[li]))
                    if node == r["from"]:
                        sig.append(li)
                if node is not None and self.nodes[node].get("control") != "signal":
                    sig = []
                self.crossings.append(Crossing(si, np.array(lanes), np.array(ss), np.array(sig, np.int64), marked))
        # corners: join each sidewalk end at a node to the nearest end of another road there
        for (n, ri, side), v in list(end_at_node.items()):
            best, bd = None, 1e9
            for (n2, r2, s2), v2 in end_at_node.items():
                if n2 == n and r2 != ri:
                    d = np.linalg.norm(vert_xy[v] - vert_xy[v2])
                    if d < bd:
                        best, bd = v2, d
            if best is not None and bd < 40 and not any({v, best} == set(e) for e in seg_ends):
                pts = resample(np.stack([vert_xy[v], vert_xy[best]]), DS)
                if self._crosses_lanes(pts):
                    continue  # a corner path must stay off the carriageway (zebras are the crossings)
                segs.append(pts)
                seg_kind.append("corner"), seg_ends.append((v, best))
        self.walk = PolylineSet(segs)
        self.walk_kind = np.array(seg_kind)
        self.walk_ends = np.array(seg_ends, np.int64).reshape(-1, 2)
        self.walk_vertices = np.array(vert_xy)
        self.walk_adjacent = [[] for _ in vert_xy]  # vertex -> [(segment, +1 from start | -1 from end)]
        for si, (va, vb) in enumerate(seg_ends):
            self.walk_adjacent[va].append((si, 1))
            self.walk_adjacent[vb].append((si, -1))
        self.crossing_of_segment = np.full(len(segs), -1, np.int64)
        for ci, cr in enumerate(self.crossings):
            self.crossing_of_segment[cr.segment] = ci
        self.total_sidewalk_km = float(self.walk.length[self.walk_kind == "sidewalk"].sum() / 1000.0)

    def _crosses_lanes(self, pts, clearance=1.0):
        """Whether a walker path comes within lane_width/2 + clearance of any lane centre line."""
        allp = np.concatenate(self.lane_pts)
        near = allp[np.sum((allp - pts.mean(0)) ** 2, 1) < (np.linalg.norm(pts[-1] - pts[0]) + 10) ** 2]
        if not len(near):
            return False
        d = np.sqrt(np.min(np.sum((pts[:, None, :] - near[None, :, :]) ** 2, -1)))
        return bool(d < self.lane_width / 2 + clearance)

    # ---------------------------------------------------------------- lights
    def _build_lights(self):
        """Signalised nodes: entering roads grouped by opposite headings, one group green at a time."""
        self.light_lanes = []  # entering lanes with a traffic light
        self.light_node, self.light_group = [], []
        self.signal_nodes = [n for n, v in self.nodes.items() if v.get("control") == "signal"]
        self.signal_groups = {}
        for ni, n in enumerate(self.signal_nodes):
            inc, _ = self._incoming(n)
            groups: list[list] = []
            for ri, lanes in inc:
                h = headings(self.lane_pts[lanes[0]])[-1]
                for g in groups:
                    if abs(abs(wrap_angle(h - g[0])) - np.pi) < np.radians(40) and len(g[1]) == 1:
                        g[1].append((ri, lanes))
                        break
                else:
                    groups.append([h, [(ri, lanes)]])
            self.signal_groups[n] = len(groups)
            for gi, (_, members) in enumerate(groups):
                for ri, lanes in members:
                    for li in lanes:
                        self.light_lanes.append(li)
                        self.light_node.append(ni)
                        self.light_group.append(gi)
        self.light_lanes = np.array(self.light_lanes, np.int64)
        self.light_node = np.array(self.light_node, np.int64)
        self.light_group = np.array(self.light_group, np.int64)
        self.light_of_lane = np.full(self.n_lanes, -1, np.int64)
        self.light_of_lane[self.light_lanes] = np.arange(len(self.light_lanes))
        self.n_groups = np.array([self.signal_groups[n] for n in self.signal_nodes], np.int64)
        # stop lines (signal and stop controls): centre, lane heading, half width; for infraction checks
        ctrl = [ln for ln in self.lanes if ln.kind == "road" and ln.control in ("signal", "stop")
                and self.lane_enters_junction[ln.index]]
        self.stopline_lane = np.array([ln.index for ln in ctrl], np.int64)
        pos, hd = self.polylines.interpolate(self.stopline_lane, self.lane_stop_s[self.stopline_lane])
        self.stopline_xy, self.stopline_heading = pos.reshape(-1, 2), np.asarray(hd).reshape(-1)
        self.stopline_is_stop = np.array([ln.control == "stop" for ln in ctrl], bool)
        # the stop sign (CARLA: one per approach, its trigger volume across the approach's lanes) of each line
        approach = {}
        self.stopline_sign = np.array([approach.setdefault((ln.road, ln.direction, ln.node_to), len(approach))
                                       for ln in ctrl], np.int64)
        self.n_stop_signs = len(approach)

    # --------------------------------------------------------------- scenery
    def _build_scenery(self):
        """Buildings along town roads, trees and poles on sidewalks; seeded by the town file (deterministic)."""
        sc = self.spec.get("scenery", {})
        rng = np.random.default_rng(int(sc.get("seed", 0)))
        palette = np.array(sc.get("building_colors", [[150, 140, 130], [180, 170, 150], [120, 110, 105]]), float)
        hmin, hmax = sc.get("building_height", [6.0, 18.0])
        density = float(sc.get("building_density", 0.8))
        tree_every = float(sc.get("tree_spacing", 18.0))
        boxes = []  # (cx, cy, yaw, length, width, height, r, g, b, kind)
        mask_keepout = self._keepout_mask()
        for ri, r in enumerate(self.roads):
            c = self.road_center[ri]
            h = headings(c)
            nf, nb = r["lanes"]
            half_r = (nf * self.lane_width if nb else (nf + nb) * self.lane_width / 2)
            half_l = (nb * self.lane_width if nb else (nf + nb) * self.lane_width / 2)
            sw = self.sidewalk_width if r.get("sidewalks", True) else 1.0
            L = len(c)
            for side, half in ((1, half_r), (-1, half_l)):
                nrm = side * np.stack([np.sin(h), -np.cos(h)], 1)
                k = int(rng.integers(0, 20))
                while k < L:
                    length = float(rng.uniform(10, 24))
                    if rng.random() < density:
                        depth = float(rng.uniform(8, 16))
                        setback = float(rng.uniform(1.0, 4.0))
                        p = c[k] + nrm[k] * (half + sw + setback + depth / 2)
                        col = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15)
                        boxes.append((p[0], p[1], h[k], length, depth, float(rng.uniform(hmin, hmax)),
                                      *np.clip(col, 0, 255), 0))
                    k += int((length + rng.uniform(2, 8)) / DS)
                # trees and poles on the outer edge of the sidewalk
                k = int(rng.integers(0, 10))
                while k < L:
                    p = c[k] + nrm[k] * (half + sw - 0.5)
                    if rng.random() < 0.7:
                        boxes.append((p[0], p[1], h[k], 1.0, 1.0, float(rng.uniform(4, 8)), 40, 110, 45, 1))
                    else:
                        boxes.append((p[0], p[1], h[k], 0.3, 0.3, 4.0, 90, 90, 95, 2))
                    k += int(tree_every * rng.uniform(0.6, 1.4) / DS)
        boxes = np.array(boxes, float).reshape(-1, 10)
        # drop anything that would stand on a road or sidewalk of another street
        keep = []
        for i, b in enumerate(boxes):
            corners = box_corners(b[0], b[1], b[2], b[3], b[4])
            if not self._mask_hits(mask_keepout, corners, b[9] == 0):
                keep.append(i)
        self.scenery = boxes[keep]

    def _keepout_mask(self):
        """Roads (and for buildings, sidewalks) where no scenery may stand."""
        allc = np.concatenate(self.lane_pts + [self.walk.xy])
        self.raster_origin = np.array([allc[:, 0].min() - 60, allc[:, 1].max() + 60])
        self.raster_shape = (int((allc[:, 1].max() - allc[:, 1].min() + 120) / RASTER_RES) + 1,
                             int((allc[:, 0].max() - allc[:, 0].min() + 120) / RASTER_RES) + 1)
        m = np.zeros(self.raster_shape, np.uint8)
        for pts in self.lane_pts:
            cv2.polylines(m, [self.to_px(pts)], False, 1, int(round(self.lane_width / RASTER_RES)))
        for pts, kind in zip([self.walk.points(i) for i in range(self.walk.count)], self.walk_kind):
            if kind == "sidewalk":
                cv2.polylines(m, [self.to_px(pts)], False, 2, int(round((self.sidewalk_width - 1.0) / RASTER_RES)))
        return m

    def _mask_hits(self, m, corners, strict):
        px = self.to_px(corners)
        lo = np.maximum(px.min(0), 0)
        hi = np.minimum(px.max(0) + 1, [m.shape[1], m.shape[0]])
        if np.any(hi <= lo):
            return False
        win = m[lo[1]:hi[1], lo[0]:hi[0]]
        poly = np.zeros_like(win)
        cv2.fillConvexPoly(poly, px - lo, 1)
        vals = win[poly > 0]
        return bool(np.any(vals >= 1) if strict else np.any(vals == 1))

    # --------------------------------------------------------------- rasters
    def to_px(self, xy):
        """World [m] -> integer raster pixel (col, row) at RASTER_RES."""
        xy = np.asarray(xy, float)
        col = (xy[..., 0] - self.raster_origin[0]) / RASTER_RES
        row = (self.raster_origin[1] - xy[..., 1]) / RASTER_RES
        return np.stack([col, row], -1).round().astype(np.int32)

    def _build_rasters(self):
        """Lookup rasters at RASTER_RES: lane id (+1) of road lanes, drivable, static obstacles."""
        H, W = self.raster_shape
        self.raster_lane = np.zeros((H, W), np.uint16)
        self.raster_drivable = np.zeros((H, W), np.uint8)
        thick = max(int(round(self.lane_width / RASTER_RES)), 1)
        for li, pts in enumerate(self.lane_pts):
            cv2.polylines(self.raster_drivable, [self.to_px(pts)], False, 1, thick + 1)
        for li, pts in enumerate(self.lane_pts):
            if not self.lane_is_connector[li]:
                cv2.polylines(self.raster_lane, [self.to_px(pts)], False, li + 1, thick)
        self.raster_static = np.zeros((H, W), np.uint8)
        for b in self.scenery:
            cv2.fillConvexPoly(self.raster_static, self.to_px(box_corners(b[0], b[1], b[2], b[3], b[4])), 1)

    def lookup(self, raster, xy):
        """Raster values at world points (nearest pixel; points outside the raster read its border)."""
        xy = np.asarray(xy, float)
        c = ((xy[..., 0] - self.raster_origin[0]) * (1 / RASTER_RES) + 0.5).astype(np.int64)
        r = ((self.raster_origin[1] - xy[..., 1]) * (1 / RASTER_RES) + 0.5).astype(np.int64)
        return raster[np.clip(r, 0, self.raster_shape[0] - 1), np.clip(c, 0, self.raster_shape[1] - 1)]

    # --------------------------------------------------------------- helpers
    @functools.cached_property
    def road_network(self):
        """The town as a highway-env RoadNetwork (PolyLane lanes), for users of highway-env's API and viewer."""
        from highway_env.road.lane import LineType, PolyLaneFixedWidth
        from highway_env.road.road import RoadNetwork

        net = RoadNetwork()
        for ln, pts in zip(self.lanes, self.lane_pts):
            lane = PolyLaneFixedWidth(pts[::4].tolist() + [pts[-1].tolist()], width=ln.width,
                                      line_types=(LineType.NONE, LineType.NONE), speed_limit=ln.speed_limit)
            net.add_lane(*self._graph_nodes(ln), lane)
        return net

    def _graph_nodes(self, ln):
        """highway-env graph nodes of a lane: the lanes of one road direction share (from, to) as in its API."""
        if ln.kind == "road":
            key = f"r{ln.road}{'f' if ln.direction == 1 else 'b'}"
            return f"{ln.node_from}>{key}", f"{key}>{ln.node_to}"
        return self._graph_nodes(self.lanes[ln.predecessors[0]])[1], self._graph_nodes(self.lanes[ln.successors[0]])[0]

    def lane_by_id(self, lane_id: str) -> int:
        if not hasattr(self, "_lane_index"):
            self._lane_index = {ln.id: ln.index for ln in self.lanes}
        if lane_id not in self._lane_index:
            raise KeyError(f"{self.name}: no lane {lane_id!r}")
        return self._lane_index[lane_id]


_SX = np.array([0.5, -0.5, -0.5, 0.5])
_SY = np.array([0.5, 0.5, -0.5, -0.5])


def box_corners(cx, cy, yaw, length, width):
    """Corners of oriented boxes, counter-clockwise from front-left: (4, 2) for scalars, (N, 4, 2) for arrays."""
    cx, cy, yaw, length, width = (np.asarray(a, float)[..., None] for a in (cx, cy, yaw, length, width))
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = length * _SX, width * _SY
    return np.stack([cx + c * dx - s * dy, cy + s * dx + c * dy], -1)


TOWN_NAMES = ("Town01", "Town02", "Town03", "Town04", "Town05", "Town06")


@functools.lru_cache(maxsize=None)
def load_town(name: str) -> Town:
    """Build (once per process) the town from its data file."""
    if name not in TOWN_NAMES:
        raise ValueError(f"unknown town {name!r}; valid: {TOWN_NAMES}")
    spec = json.loads(resources.files("carlalite_env.data.towns").joinpath(f"{name}.json").read_text())
    return Town(spec)
