"""Routes: lane sequences through a town, the dense route polyline the ego follows, and its commands.

Commands are CARLA's RoadOption as Roach remaps them (docs/reference.md §2): 0 LEFT, 1 RIGHT, 2 STRAIGHT,
3 LANEFOLLOW, 4 CHANGELANELEFT, 5 CHANGELANERIGHT. A junction command is given from APPROACH_M before the junction
and through it; a lane-change command from LANE_CHANGE_LEAD_M before the change and during it.
"""
from __future__ import annotations

import functools
import heapq
import json
import zlib
from dataclasses import asdict, dataclass
from importlib import resources

import numpy as np

from .geometry import DS, headings
from .town import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, Town, load_town

LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT, CHANGELANERIGHT = range(6)
COMMAND_NAMES = ("LEFT", "RIGHT", "STRAIGHT", "LANEFOLLOW", "CHANGELANELEFT", "CHANGELANERIGHT")
APPROACH_M = 15.0  # [m] junction command given this far ahead of the junction
LANE_CHANGE_LEAD_M = 10.0  # [m]
LANE_CHANGE_M = 25.0  # [m] length of a lane change along the road
LANE_CHANGE_COST = 30.0  # [m] planner penalty per lane change
SPLITS = ("train", "eval", "test")


@dataclass(frozen=True)
class RouteSpec:
    """A route as shipped in data/routes/routes.json (ids are stable across releases), or read from a user's route
    file (route_file.py)."""

    id: str
    town: str
    split: str  # "train" | "test" (the eval split re-uses the train routes)
    lanes: tuple  # lane ids, consecutive ones are successors or neighbours (a lane change)
    start_s: float  # [m] on the first lane
    goal_s: float  # [m] on the last lane
    length_m: float
    weather: str | None = None  # a user route's own weather (None: the env draws one of its split's)

    def to_json(self) -> dict:
        """Its fields as JSON values (a record keeps a fresh route this way: it has no benchmark id)."""
        return {**asdict(self), "lanes": list(self.lanes)}

    @classmethod
    def from_json(cls, d: dict) -> "RouteSpec":
        """The inverse of ``to_json``."""
        return cls(**{**d, "lanes": tuple(d["lanes"])})


class Route:
    """The dense polyline of a route (DS spacing) with, per point: the lane it is on and the command."""

    def __init__(self, town: Town, lanes: list[int], start_s: float, goal_s: float):
        self.town, self.lanes = town, list(lanes)
        pts, lane_of, cmd, lane_s = [], [], [], []
        s_cur = start_s
        for k, li in enumerate(lanes):
            L = town.lane_length[li]
            nxt = lanes[k + 1] if k + 1 < len(lanes) else None
            end = goal_s if nxt is None else L
            ln = town.lanes[li]
            if nxt is not None and nxt in (ln.left, ln.right):
                remaining = L - s_cur
                lc = min(LANE_CHANGE_M, 0.6 * remaining)
                s_a = s_cur + min(8.0, 0.2 * remaining)
                s_b = s_a + lc
                s_arr = np.arange(s_cur, s_a, DS)
                p, _ = town.polylines.interpolate(np.full(len(s_arr), li), s_arr)
                pts.append(p), lane_of.append(np.full(len(s_arr), li)), cmd.append(np.full(len(s_arr), LANEFOLLOW))
                lane_s.append(s_arr)
                s_arr = np.arange(s_a, s_b, DS)
                lane_s.append(s_arr)
                w = (s_arr - s_a) / max(s_b - s_a, 1e-6)
                w = (w * w * (3 - 2 * w))[:, None]  # smoothstep blend from one lane to the next
                pa, _ = town.polylines.interpolate(np.full(len(s_arr), li), s_arr)
                pb, _ = town.polylines.interpolate(np.full(len(s_arr), nxt), s_arr)
                pts.append((1 - w) * pa + w * pb)
                lane_of.append(np.where(w[:, 0] < 0.25, li, nxt))  # on the new lane early: its traffic follows
                cmd.append(np.full(len(s_arr), CHANGELANELEFT if nxt == ln.left else CHANGELANERIGHT))
                # the lead-in before the change
                lead = int(LANE_CHANGE_LEAD_M / DS)
                cmd[-2][-lead:] = cmd[-1][0]
                s_cur = s_b
                continue
            s_arr = np.arange(s_cur, end, DS)
            if len(s_arr):
                p, _ = town.polylines.interpolate(np.full(len(s_arr), li), s_arr)
                pts.append(p), lane_of.append(np.full(len(s_arr), li)), lane_s.append(s_arr)
                c = np.full(len(s_arr), LANEFOLLOW)
                if ln.kind == "connector" and ln.turn in (TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT):
                    c[:] = {TURN_LEFT: LEFT, TURN_RIGHT: RIGHT, TURN_STRAIGHT: STRAIGHT}[ln.turn]
                    lead = int(APPROACH_M / DS)  # junction command ahead of the junction
                    back = 0
                    for cc in reversed(cmd):
                        take = min(lead - back, len(cc))
                        if take <= 0:
                            break
                        seg = cc[len(cc) - take:]
                        seg[seg == LANEFOLLOW] = c[0]
                        back += take
                cmd.append(c)
            s_cur = 0.0
        self.xy = np.concatenate(pts)
        self.heading = headings(self.xy)
        self.lane = np.concatenate(lane_of).astype(np.int64)
        self.command = np.concatenate(cmd).astype(np.int64)
        self.lane_s = np.concatenate(lane_s)  # [m] arc length on self.lane of each point
        self.n = len(self.xy)
        self.length = float(np.sum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1)))
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])  # [m] arc length of each point

    @property
    def junction_turns(self) -> int:
        return int(sum(1 for li in self.lanes if self.town.lanes[li].turn in (TURN_LEFT, TURN_RIGHT)))


def plan(town: Town, start: int, goal: int, allow_lane_change: bool = True) -> list[int] | None:
    """Shortest lane sequence from lane start to lane goal (Dijkstra; lane changes cost LANE_CHANGE_COST)."""
    dist = {start: 0.0}
    prev = {}
    pq = [(0.0, start)]
    while pq:
        d, u = heapq.heappop(pq)
        if u == goal:
            break
        if d > dist.get(u, np.inf):
            continue
        ln = town.lanes[u]
        edges = [(v, town.lane_length[u]) for v in ln.successors]
        if allow_lane_change and ln.kind == "road" and town.lane_length[u] > 45:
            edges += [(v, LANE_CHANGE_COST) for v in (ln.left, ln.right) if v >= 0]
        for v, w in edges:
            nd = d + w
            if nd < dist.get(v, np.inf):
                dist[v], prev[v] = nd, u
                heapq.heappush(pq, (nd, v))
    if goal not in dist:
        return None
    path = [goal]
    while path[-1] != start:
        path.append(prev[path[-1]])
    path = path[::-1]
    # no two lane changes on one lane: drop routes that would need it
    for a, b, c in zip(path, path[1:], path[2:]):
        la = town.lanes[a]
        if b in (la.left, la.right) and c in (town.lanes[b].left, town.lanes[b].right):
            return None
    return path


def generate_routes(town: Town, n: int, rng: np.random.Generator, *, min_m=300.0, max_m=1500.0,
                    min_turns=1, exclude=()) -> list[tuple[list[int], float, float, float]]:
    """Random start/goal road lanes joined by the planner, kept when 300 m-1.5 km with junction turns."""
    road_lanes = [ln.index for ln in town.lanes if ln.kind == "road" and town.lane_length[ln.index] > 30]
    out, seen = [], set(exclude)
    tries = 0
    while len(out) < n and tries < 20000:
        tries += 1
        a, b = rng.choice(road_lanes, 2, replace=False)
        if (a, b) in seen:
            continue
        path = plan(town, int(a), int(b))
        if path is None or len(path) < 3:
            continue
        start_s = float(min(10.0, town.lane_length[a] / 3))
        goal_s = float(town.lane_length[b] / 2)
        r = Route(town, path, start_s, goal_s)
        if not (min_m <= r.length <= max_m) or r.junction_turns < min_turns:
            continue
        seen.add((a, b))
        out.append((path, start_s, goal_s, r.length))
    if len(out) < n:
        raise RuntimeError(f"{town.name}: only {len(out)} of {n} routes found")
    return out


_ROUTES: dict[str, RouteSpec] | None = None


def all_routes() -> dict[str, RouteSpec]:
    global _ROUTES
    if _ROUTES is None:
        raw = json.loads(resources.files("carlalite_env.data.routes").joinpath("routes.json").read_text())
        _ROUTES = {k: RouteSpec(id=k, town=v["town"], split=v["split"], lanes=tuple(v["lanes"]),
                                start_s=v["start_s"], goal_s=v["goal_s"], length_m=v["length_m"])
                   for k, v in raw["routes"].items()}
    return _ROUTES


def routes_of_split(split: str, town: str | None = None) -> list[RouteSpec]:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {SPLITS}")
    src = "test" if split == "test" else "train"
    return [r for r in all_routes().values() if r.split == src and (town is None or r.town == town)]


RANDOM_ROUTE = "random"  # reset option / config value: a fresh route drawn in the split's towns (training only)


@functools.lru_cache(maxsize=None)
def test_only_movements(town_name: str) -> frozenset:
    """Connector lanes (junction movements) that the town's test routes take and its train routes do not."""
    town = load_town(town_name)

    def movements(split):
        lanes = (town.lane_by_id(i) for r in routes_of_split(split, town_name) for i in r.lanes)
        return {i for i in lanes if town.lane_is_connector[i]}

    return frozenset(movements("test") - movements("train"))


def random_route(split: str, town_name: str, rng: np.random.Generator) -> RouteSpec:
    """A random route in a train town, as Roach's coach trains on (docs/reference.md §3), not a benchmark route.

    Town04 holds both train and test routes (offline Leaderboard): a random route never takes a junction
    movement (connector lane) that only the town's test routes take, so training does not drive the test
    routes' turns."""
    if split == "test":
        raise ValueError(f"random routes are for training; valid splits: ['train', 'eval'], not {split!r}")
    town, test_only = load_town(town_name), test_only_movements(town_name)
    for _ in range(200):
        path, start_s, goal_s, length = generate_routes(town, 1, rng)[0]
        if not test_only.intersection(path):
            lanes = tuple(town.lanes[i].id for i in path)
            rid = f"{RANDOM_ROUTE}-{town_name}-{zlib.crc32(' '.join(lanes).encode()):08x}"  # stable across runs
            return RouteSpec(id=rid, town=town_name, split="train", lanes=lanes, start_s=start_s, goal_s=goal_s,
                             length_m=length)
    raise RuntimeError(f"{town_name}: no random route avoids the test routes' junction movements")


def build_route(spec: RouteSpec) -> Route:
    town = load_town(spec.town)
    return Route(town, [town.lane_by_id(i) for i in spec.lanes], spec.start_s, spec.goal_s)
