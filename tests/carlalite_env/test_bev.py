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
    sensor = env._sensors["bev"]
    sensor.reset(env)  # the history now holds the new vehicle
    obs = sensor.observe(env)
    col, row = sensor.pixel_of(env, w.traffic.xy[i])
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
    sensor = env._sensors["bev"]
    sensor.reset(env)
    obs = sensor.observe(env)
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
    sensor = env._sensors["bev"]
    for state in (RED, GREEN):
        w.lights.state = np.full(len(w.town.light_lanes), state)
        sensor.reset(env)
        obs = sensor.observe(env)
        col, row = sensor.pixel_of(env, w.town.stopline_xy[j])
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
    (j, k), sensor = stops[0], env._sensors["bev"]

    def red_at(line, metres_before):
        w.k = k - int(metres_before / 0.5)  # route points 0.5 m apart
        w.ego.position = w.route.xy[w.k].copy()
        w.ego.heading = float(w.route.heading[w.k])
        w._hazards_key = None
        sensor.reset(env)
        obs = sensor.observe(env)
        col, row = (int(v) for v in sensor.pixel_of(env, t.stopline_xy[line]))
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
