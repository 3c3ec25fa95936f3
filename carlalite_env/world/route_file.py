"""Routes a user writes: a route file (docs/routes.md) read into RouteSpecs, with errors that say what is wrong and
where.

A route file has the schema of the benchmark's own data/routes/routes.json, ``{"version": 1, "routes": {id: route}}``.
A route names its ``town`` and, optionally, its ``split`` ("train" | "test", default "test": held out) and a
``weather``; its path is given in one of three forms:

- lanes (routes.json's form): ``"lanes": [lane ids]`` (each the successor or the left/right neighbour of the one
  before), ``"start_s"`` and ``"goal_s"`` [m] on the first and the last lane;
- turns: ``"start": {"lane": id, "s": m}`` (or ``{"xy": [x, y]}``), ``"turns": ["left", "straight", ...]``, one per
  junction with a choice of exits (bends are followed), optional ``"goal_s"`` [m] on the lane after the last turn;
- waypoints: ``"waypoints": [[x, y], ...]`` [m], each snapped to the nearest road lane and joined by the planner's
  shortest lane path.

A route tagged "train" must be one a training stage may drive (``training_leak``): in a train town and, in Town04,
off the junction movements that only its test routes take, as random training routes are.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .geometry import DS
from .routes import RANDOM_ROUTE, SPLITS, Route, RouteSpec, all_routes, plan, routes_of_split, test_only_movements
from .town import TOWN_NAMES, TURN_FOLLOW, TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, Town, load_town

VERSION = 1
ROUTE_SPLITS = ("train", "test")  # a route's tag; the eval split drives the train routes under other weathers
TURNS = (TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT)
MIN_ROUTE_M = 100.0  # [m] shorter routes end before the first junction command is given and its exit scored
SNAP_M = 3.5  # [m] a waypoint lies within one lane width of a road lane's centre line
LANE_CHANGE_MIN_M = 45.0  # [m] a lane long enough to change lanes on (the planner's rule, routes.plan)
COMMON_KEYS = ("town", "split", "weather")
FORM_KEYS = {"lanes": ("lanes", "start_s", "goal_s", "length_m"), "turns": ("start", "turns", "goal_s"),
             "waypoints": ("waypoints",)}


class RouteFileError(ValueError):
    """A route file or route that cannot be driven; the message says which route and what is wrong."""


def load_route_file(path) -> dict[str, RouteSpec]:
    """The routes of a route file by id, each resolved to lanes and checked (RouteFileError names what is wrong)."""
    path = Path(path)
    where = str(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise RouteFileError(f"{where}: cannot read the route file ({e.strerror})") from e
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except json.JSONDecodeError as e:
        raise RouteFileError(f"{where}: not JSON ({e})") from e
    except RouteFileError as e:
        raise RouteFileError(f"{where}: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("routes"), dict):
        raise RouteFileError(f'{where}: a route file is {{"version": {VERSION}, "routes": {{id: route, ...}}}}')
    unknown = sorted(set(data) - {"version", "routes"})
    if unknown:
        raise RouteFileError(f"{where}: unknown keys {unknown}; valid: ['routes', 'version']")
    if data.get("version", VERSION) != VERSION:
        raise RouteFileError(f"{where}: version {data['version']!r}; this release reads version {VERSION}")
    if not data["routes"]:
        raise RouteFileError(f"{where}: no routes")
    return {rid: parse_route(entry, rid, where=f"{where}: route {rid!r}") for rid, entry in data["routes"].items()}


def _no_duplicate_keys(pairs):
    seen = {}
    for k, v in pairs:
        if k in seen:
            raise RouteFileError(f"the key {k!r} appears twice in one object: a duplicate route id?")
        seen[k] = v
    return seen


def parse_route(entry: dict, rid: str, *, where: str | None = None) -> RouteSpec:
    """One route (any of the three forms) as a RouteSpec with its lanes, checked."""
    where = where or f"route {rid!r}"
    if not isinstance(rid, str) or not rid:
        raise RouteFileError(f"{where}: a route id is a non-empty string")
    if rid in all_routes() or rid == RANDOM_ROUTE or rid.startswith(RANDOM_ROUTE + "-"):
        raise RouteFileError(f"{where}: the id is taken by the benchmark's routes; give it another")
    if not isinstance(entry, dict):
        raise RouteFileError(f"{where}: a route is an object with 'town' and one of {list(FORM_KEYS)}")
    forms = [f for f in FORM_KEYS if FORM_KEYS[f][0] in entry]
    if len(forms) != 1:
        raise RouteFileError(f"{where}: give exactly one of {[FORM_KEYS[f][0] for f in FORM_KEYS]} "
                             f"(lanes, turns or waypoints form), got {forms or 'none'}")
    form = forms[0]
    valid = COMMON_KEYS + FORM_KEYS[form]
    unknown = sorted(set(entry) - set(valid))
    if unknown:
        raise RouteFileError(f"{where}: unknown keys {unknown} for the {form} form; valid: {sorted(valid)}")
    town_name = entry.get("town")
    if town_name not in TOWN_NAMES:
        raise RouteFileError(f"{where}: unknown town {town_name!r}; valid: {list(TOWN_NAMES)}")
    split = entry.get("split", "test")
    if split not in ROUTE_SPLITS:
        raise RouteFileError(f"{where}: split {split!r}; valid: {list(ROUTE_SPLITS)}")
    weather = entry.get("weather")
    if weather is not None:
        _check_weather(weather, split, where)
    town = load_town(town_name)
    lanes, start_s, goal_s = {"lanes": _lanes_form, "turns": _turns_form, "waypoints": _waypoints_form}[form](
        town, entry, where)
    try:
        route = Route(town, lanes, start_s, goal_s)
    except ValueError as e:  # np.concatenate of nothing: the route has no points
        raise RouteFileError(f"{where}: the route has no length ({e})") from e
    if route.length < MIN_ROUTE_M:
        raise RouteFileError(f"{where}: {route.length:.1f} m long; a route is at least {MIN_ROUTE_M:.0f} m "
                             f"(lanes {[town.lanes[i].id for i in lanes]})")
    if form == "lanes" and "length_m" in entry and abs(float(entry["length_m"]) - route.length) > 1.0:
        raise RouteFileError(f"{where}: length_m {entry['length_m']} but its lanes measure {route.length:.1f} m")
    spec = RouteSpec(id=rid, town=town_name, split=split, lanes=tuple(town.lanes[i].id for i in lanes),
                     start_s=round(float(start_s), 2), goal_s=round(float(goal_s), 2),
                     length_m=round(route.length, 1), weather=weather)
    leak = training_leak(spec) if split == "train" else None
    if leak:
        raise RouteFileError(f"{where}: tagged split 'train' but {leak}; tag it 'test' or route it elsewhere")
    return spec


def _check_weather(weather, split, where):
    from ..sensors.weather import SPLIT_WEATHERS, WEATHERS

    if weather not in WEATHERS:
        raise RouteFileError(f"{where}: unknown weather {weather!r}; valid: {sorted(WEATHERS)}")
    ok = SPLIT_WEATHERS["test"] if split == "test" else tuple(dict.fromkeys(SPLIT_WEATHERS["train"] + SPLIT_WEATHERS["eval"]))
    if weather not in ok:
        raise RouteFileError(f"{where}: weather {weather!r} is not one of a {split} route's; valid: {list(ok)}")


def training_leak(spec: RouteSpec) -> str | None:
    """Why a training stage may not drive ``spec`` (None: it may): a route tagged other than 'train', one in a test
    town, one through a junction movement that only the town's test routes take (Town04), or a test route's lanes."""
    if spec.split != "train":
        return f"its split is {spec.split!r}"
    towns = sorted({r.town for r in routes_of_split("train")})
    if spec.town not in towns:
        return f"{spec.town} is a test town (train towns: {towns})"
    town = load_town(spec.town)
    moves = sorted(town.lanes[i].id for i in test_only_movements(spec.town) & {town.lane_by_id(x) for x in spec.lanes})
    if moves:
        return f"it takes junction movements that only {spec.town}'s test routes take: {moves}"
    same = [r.id for r in routes_of_split("test", spec.town) if r.lanes == spec.lanes]
    if same:
        return f"it drives the lanes of the test route {same[0]}"
    return None


def spec_fits_split(spec: RouteSpec, split: str) -> bool:
    """Whether an env of ``split`` drives spec: train-tagged routes in the train and eval splits, test ones in test."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {SPLITS}")
    return (split == "test") == (spec.split == "test")


# ------------------------------------------------------------------------------------------------ the three forms

def _lane(town: Town, lane_id, where) -> int:
    try:
        return town.lane_by_id(lane_id)
    except (KeyError, TypeError):
        roads = sorted(ln.id for ln in town.lanes if ln.kind == "road")
        raise RouteFileError(f"{where}: {town.name} has no lane {lane_id!r}; its road lanes: {roads[:12]}"
                             f"{' ...' if len(roads) > 12 else ''} (docs/routes.md: lane ids)") from None


def _metres(entry: dict, key: str, where, lo: float, hi: float, default=None) -> float:
    v = entry.get(key, default)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo <= v <= hi:
        raise RouteFileError(f"{where}: {key} = {v!r}; a number of metres in [{lo:.1f}, {hi:.1f}] on its lane")
    return float(v)


def _lanes_form(town: Town, entry: dict, where):
    ids = entry["lanes"]
    if not isinstance(ids, list) or not ids:
        raise RouteFileError(f"{where}: lanes is a non-empty list of lane ids")
    lanes = [_lane(town, i, where) for i in ids]
    for k, (a, b) in enumerate(zip(lanes, lanes[1:]), start=1):
        la = town.lanes[a]
        if b not in la.successors and b not in (la.left, la.right):
            nxt = [town.lanes[i].id for i in la.successors] + [town.lanes[i].id for i in (la.left, la.right) if i >= 0]
            raise RouteFileError(f"{where}: lanes[{k}] {ids[k]!r} does not follow {ids[k - 1]!r} (it may be "
                                 f"followed by {nxt})")
    start_s = _metres(entry, "start_s", where, 0.0, float(town.lane_length[lanes[0]]))
    goal_s = _metres(entry, "goal_s", where, 0.0, float(town.lane_length[lanes[-1]]))
    return lanes, start_s, goal_s


def _snap(town: Town, xy, where) -> tuple[int, float]:
    """The road lane nearest to a point and the arc length there: (lane index, s [m])."""
    if (not isinstance(xy, (list, tuple)) or len(xy) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xy)):
        raise RouteFileError(f"{where}: {xy!r} is not a point [x, y] in metres")
    road = np.flatnonzero(~town.lane_is_connector)
    poly = town.polylines
    owner = np.repeat(np.arange(poly.count), poly.n_points)
    on_road = np.isin(owner, road)
    d = np.hypot(*(poly.xy[on_road] - np.asarray(xy, float)).T)
    j = int(np.argmin(d))
    lane = int(owner[on_road][j])
    if d[j] > SNAP_M:
        raise RouteFileError(f"{where}: ({xy[0]}, {xy[1]}) is off every road of {town.name}: the nearest lane, "
                             f"{town.lanes[lane].id}, is {d[j]:.1f} m away (a waypoint is within {SNAP_M} m of a "
                             f"lane's centre line)")
    s = (np.flatnonzero(on_road)[j] - poly.start[lane]) * DS
    return lane, float(min(s, town.lane_length[lane]))


def _start(town: Town, start, where) -> tuple[int, float]:
    if not isinstance(start, dict) or ("lane" in start) == ("xy" in start) or set(start) - {"lane", "s", "xy"}:
        raise RouteFileError(f'{where}: start is {{"lane": id, "s": m}} or {{"xy": [x, y]}}, got {start!r}')
    if "xy" in start:
        return _snap(town, start["xy"], f"{where}: start")
    lane = _lane(town, start["lane"], f"{where}: start")
    if town.lane_is_connector[lane]:
        raise RouteFileError(f"{where}: start lane {start['lane']!r} is a junction connector; start on a road lane")
    L = float(town.lane_length[lane])
    return lane, _metres(start, "s", f"{where}: start", 0.0, L, default=min(10.0, L / 3))  # routes.generate_routes'


def _turns_form(town: Town, entry: dict, where):
    turns = entry["turns"]
    if not isinstance(turns, list) or not all(isinstance(t, str) for t in turns):
        raise RouteFileError(f"{where}: turns is a list of {list(TURNS)} (one per junction)")
    cur, start_s = _start(town, entry.get("start"), where)
    lanes = [cur]
    for k, spec in enumerate(turns):
        turn, _, exit_id = spec.lower().partition(">")
        if turn not in TURNS:
            raise RouteFileError(f"{where}: turns[{k}] {spec!r}; valid: {list(TURNS)} (or 'TURN>exit lane id')")
        cur = _follow_bends(town, lanes, cur, where)
        ln = town.lanes[cur]
        node = ln.node_to

        def options(lane):
            return [c for c in town.lanes[lane].successors if town.lanes[c].turn == turn
                    and (not exit_id or town.lanes[town.lanes[c].successors[0]].id == exit_id.strip())]

        cand = options(cur)
        if not cand and town.lane_length[cur] > LANE_CHANGE_MIN_M:  # one lane change onto a lane that may turn
            for nb in (ln.left, ln.right):
                if nb >= 0 and options(nb):
                    lanes.append(nb)
                    cur, cand = nb, options(nb)
                    break
        if not cand:
            road = _road_lanes(town, cur)
            allowed = sorted({town.lanes[c].turn for li in road for c in town.lanes[li].successors} - {TURN_FOLLOW})
            where_k = f"{where}: turns[{k}] {spec!r} at junction {node} (entered on lane {ln.id})"
            if turn not in allowed or exit_id:
                raise RouteFileError(f"{where_k}: that junction allows {allowed} from this road"
                                     + (f" (exit {exit_id!r} is not one of them)" if exit_id else ""))
            turners = [town.lanes[li].id for li in road if options(li)]
            raise RouteFileError(f"{where_k}: only lanes {turners} of this road turn {turn}, more than one lane change "
                                 f"away (or on a lane under {LANE_CHANGE_MIN_M:.0f} m); start on one of them")
        if len(cand) > 1:
            exits = [town.lanes[town.lanes[c].successors[0]].id for c in cand]
            raise RouteFileError(f"{where}: turns[{k}] {spec!r} at junction {node} has {len(cand)} exits {exits}; "
                                 f"name one as '{turn}>{exits[0]}'")
        conn = cand[0]
        cur = town.lanes[conn].successors[0]
        lanes += [conn, cur]
    L = float(town.lane_length[cur])
    goal_s = _metres(entry, "goal_s", where, 0.0, L, default=L / 2)  # routes.generate_routes' goal
    return lanes, start_s, goal_s


def _road_lanes(town: Town, lane: int) -> list[int]:
    """The lanes of one road direction: lane and its left and right neighbours, all the way across."""
    out, ln = [lane], town.lanes[lane]
    for side in ("left", "right"):
        nb = getattr(ln, side)
        while nb >= 0:
            out.append(nb)
            nb = getattr(town.lanes[nb], side)
    return out


def _follow_bends(town: Town, lanes: list, cur: int, where) -> int:
    """Follow single-exit nodes (bends, merges) from road lane cur to the next junction with a choice of exits."""
    for _ in range(town.n_lanes):
        succ = town.lanes[cur].successors
        if any(town.lanes[c].turn != TURN_FOLLOW for c in succ):
            return cur
        lanes += [succ[0], town.lanes[succ[0]].successors[0]]
        cur = lanes[-1]
    raise RouteFileError(f"{where}: from lane {town.lanes[lanes[0]].id} the road loops without a junction")


def _waypoints_form(town: Town, entry: dict, where):
    pts = entry["waypoints"]
    if not isinstance(pts, list) or len(pts) < 2:
        raise RouteFileError(f"{where}: waypoints is a list of at least two points [x, y]")
    snapped = [_snap(town, p, f"{where}: waypoints[{k}]") for k, p in enumerate(pts)]
    lanes = [snapped[0][0]]
    for k, ((a, sa), (b, sb)) in enumerate(zip(snapped, snapped[1:]), start=1):
        if a == b and sb >= sa:
            continue
        # back on the same lane behind the last point: round the block, from one of its successors
        paths = [plan(town, a, b)] if a != b else [plan(town, s, b) for s in town.lanes[a].successors]
        paths = [p if a != b else [a, *p] for p in paths if p is not None]
        if not paths:
            raise RouteFileError(f"{where}: no lane path from waypoints[{k - 1}] (lane {town.lanes[a].id}) to "
                                 f"waypoints[{k}] (lane {town.lanes[b].id}): unreachable, or only by two lane changes on one lane")
        lanes += min(paths, key=lambda p: sum(town.lane_length[i] for i in p))[1:]
    return lanes, snapped[0][1], snapped[-1][1]
