"""BEV channel semantics: what stands where lights the right channel at the pixels the BEV geometry predicts."""
import numpy as np

from carlalite_env.sensors.bev import LIGHT_VALUE
from carlalite_env.world.lights import GREEN, RED
from tests.carlalite_env.helpers import make_env, route_point_ahead


def _bev_env(route="Town01-train-00"):
    return make_env(route, obs_keys=["bev", "speed"])


def test_vehicle_ahead_lights_the_vehicle_channel_where_expected():
    env = _bev_env()
    w = env.world
    lane, s, k = route_point_ahead(w, 12.0)
    i = w.traffic.add_vehicle(lane, s, v=0.0, v0=0.0)
    obs = env._observe()["bev"]
    sensor = env.sensors["bev"]
    sensor.reset(w)  # the history now holds the new vehicle
    obs = sensor.observe(w)
    col, row = sensor.pixel_of(w, w.traffic.xy[i])
    cfg = env.config["bev"]
    # straight ahead: centred column, 12 m ahead of the ego row
    assert abs(col - cfg["size"] / 2) < 3
    assert abs(row - (cfg["size"] - cfg["ego_from_bottom"] - 12.0 * cfg["pixels_per_m"])) < 3
    assert obs[3, int(row), int(col)] == 255
    assert obs[3].sum() > 0 and obs[7].sum() == 0
    # an older history slot does not have it yet once it moves: drive a bit and compare t with -1.5 s
    assert obs[0, int(row), int(col)] == 255  # it stands on the road


def test_walker_is_drawn_at_twice_its_size():
    env = _bev_env()
    w = env.world
    t = w.town
    p = w.route.xy[min(w.k + 20, w.route.n - 1)]
    seg = int(np.argmin([np.min(np.linalg.norm(t.walk.points(i) - p, axis=1)) for i in range(t.walk.count)]))
    j = int(np.argmin(np.linalg.norm(t.walk.points(seg) - p, axis=1)))
    w.walkers.add_walker(seg, 0.5 * j)
    sensor = env.sensors["bev"]
    sensor.reset(w)
    obs = sensor.observe(w)
    ppm = env.config["bev"]["pixels_per_m"]
    area = (obs[7] > 0).sum()
    assert area >= 0.6 * (2.0 * ppm) ** 2  # 2 m x 2 m box, not the 1 m body


def test_red_light_lights_the_light_channel_with_its_value():
    import carlalite_env  # noqa: F401  (registers LeaderboardLite-v0)

    env = _bev_env("Town01-train-00")
    w = env.world
    j, k = next((j, k) for j, k in zip(w.route_stop_line, w.route_stop_k) if not w.town.stopline_is_stop[j])
    # put the ego 15 m before that stop line, on the route
    w.k = k - 30
    w.ego.position = w.route.xy[w.k].copy()
    w.ego.heading = float(w.route.heading[w.k])
    sensor = env.sensors["bev"]
    for state in (RED, GREEN):
        w.lights.state = np.full(len(w.town.light_lanes), state)
        sensor.reset(w)
        obs = sensor.observe(w)
        col, row = sensor.pixel_of(w, w.town.stopline_xy[j])
        patch = obs[11, int(row) - 2:int(row) + 3, int(col) - 2:int(col) + 3]
        assert patch.max() == LIGHT_VALUE[state]


def test_only_the_stop_sign_that_affects_the_ego_is_drawn():
    # Roach draws the Leaderboard's target stop sign only: on the ego's route, centre < 20 m before its line
    import carlalite_env

    for rid in carlalite_env.list_routes("train"):
        env = _bev_env(rid)
        w, t = env.world, env.world.town
        stops = [(j, k) for j, k in zip(w.route_stop_line, w.route_stop_k) if t.stopline_is_stop[j]]
        others = [i for i in np.flatnonzero(t.stopline_is_stop) if stops
                  and t.stopline_sign[i] != t.stopline_sign[stops[0][0]]
                  and np.hypot(*(t.stopline_xy[i] - t.stopline_xy[stops[0][0]])) < 25.0]
        if others:
            break
    (j, k), sensor = stops[0], env.sensors["bev"]

    def red_at(line, metres_before):
        w.k = k - int(metres_before / 0.5)  # route points 0.5 m apart
        w.ego.position = w.route.xy[w.k].copy()
        w.ego.heading = float(w.route.heading[w.k])
        w._hazards_key = None
        sensor.reset(w)
        obs = sensor.observe(w)
        col, row = (int(v) for v in sensor.pixel_of(w, t.stopline_xy[line]))
        assert 3 <= row < sensor.size - 3 and 3 <= col < sensor.size - 3  # in view
        return obs[11, row - 2:row + 3, col - 2:col + 3].max() == 255

    assert red_at(j, 12.0)  # affects the ego: drawn
    assert not red_at(others[0], 12.0)  # another approach of the same junction: the cross traffic's sign
    assert not red_at(j, 25.0)  # too far ahead to affect the ego yet
    w.sign_done[t.stopline_sign[j]] = True
    assert not red_at(j, 12.0)  # served


def test_bev_is_unaffected_by_weather():
    a = make_env("Town01-train-00", obs_keys=["bev"], weather="ClearNoon")
    b = make_env("Town01-train-00", obs_keys=["bev"], weather="HardRainNoon")
    assert np.array_equal(a._observe()["bev"], b._observe()["bev"])


def test_road_markings_kinds_and_the_renderers_parameters():
    """One source of markings (world.markings): per road one centre line at 0 (two-way), nf - 1 broken lines
    between the lanes of one direction, two edges; the camera's double centre line and inset edges are
    parameters of it, not another copy."""
    import pytest

    from carlalite_env.world.markings import BROKEN, CENTRE, EDGE, road_edges, road_markings
    from carlalite_env.world.town import load_town

    t = load_town("Town04")  # two-way (1, 1), one-way (3, 0) and (1, 0) roads
    plain = road_markings(t)
    cam = road_markings(t, centre_offset_m=0.15, edge_inset_m=0.3)
    assert {r["lanes"][1] == 0 for r in t.roads} == {True, False}
    for ri, r in enumerate(t.roads):
        nf, nb = r["lanes"]
        mine = [m for m in plain if m.road == ri]
        kinds = [m.kind for m in mine]
        assert kinds.count(CENTRE) == (nb > 0) and kinds.count(BROKEN) == max(nf - 1, 0) + max(nb - 1, 0)
        assert kinds.count(EDGE) == 2
        assert [m.lat for m in mine if m.kind == EDGE] == list(road_edges(t, ri))
        assert all(np.allclose(np.linalg.norm(m.xy - t.road_center[ri], axis=1), abs(m.lat)) for m in mine)
        theirs = [m for m in cam if m.road == ri]
        assert sorted(m.lat for m in theirs if m.kind == CENTRE) == ([-0.15, 0.15] if nb else [])
        left, right = road_edges(t, ri)
        assert [m.lat for m in theirs if m.kind == EDGE] == pytest.approx([left + 0.3, right - 0.3])
    with pytest.raises(ValueError, match="edge_inset_m"):
        road_markings(t, edge_inset_m=-1.0)


def test_dash_pattern_paints_dash_m_every_dash_plus_gap():
    import pytest

    from carlalite_env.world.geometry import DS
    from carlalite_env.world.markings import CAMERA_DASHES, DASHES, DashPattern

    xy = np.column_stack([np.arange(0, 30.0 + DS / 2, DS), np.zeros(61)])  # 30 m straight
    for pat, starts in ((DASHES, [0, 6, 12, 18, 24]), (CAMERA_DASHES, [0, 7, 14, 21, 28])):
        pieces = pat.pieces(xy)
        assert [p[0, 0] for p in pieces] == starts
        assert all(p[-1, 0] - p[0, 0] == 3.0 for p in pieces if p[-1, 0] < 30.0)  # full dashes: 3 m of paint
    with pytest.raises(ValueError, match="dash_m"):
        DashPattern(dash_m=0.1, gap_m=3.0)


def test_bev_marking_channel_draws_the_town_markings():
    """The BEV's marking raster has its solid value on the centre and edge lines and its broken value on the
    dashes of the broken lines (a few points lie under another road's marking at junctions)."""
    from carlalite_env.config import DEFAULT_CONFIG
    from carlalite_env.sensors.bev import MARK_BROKEN, MARK_SOLID, static_layers
    from carlalite_env.world.markings import BROKEN, DASHES, road_markings
    from carlalite_env.world.town import load_town

    t = load_town("Town03")
    ppm = DEFAULT_CONFIG["bev"]["pixels_per_m"]
    _, marks, (x0, y1) = static_layers(t, ppm)
    hits = {MARK_SOLID: [], MARK_BROKEN: []}
    for m in road_markings(t):
        val = MARK_BROKEN if m.kind == BROKEN else MARK_SOLID
        for piece in m.pieces(DASHES):
            p = piece[len(piece) // 2]
            u, v = int(round((p[0] - x0) * ppm)), int(round((y1 - p[1]) * ppm))
            hits[val].append((marks[v - 1:v + 2, u - 1:u + 2] == val).any())
    assert len(hits[MARK_BROKEN]) > 50 and np.mean(hits[MARK_BROKEN]) > 0.95
    assert len(hits[MARK_SOLID]) > 20 and np.mean(hits[MARK_SOLID]) > 0.95
