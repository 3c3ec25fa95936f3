"""Each Leaderboard infraction, provoked on purpose: counted once, penalised with its coefficient."""
import numpy as np
import pytest

from carlalite_env.metrics import PENALTY
from carlalite_env.world.lights import RED
from tests.carlalite_env.helpers import drive, make_env, route_point_ahead


def _first_route_with(predicate, split="train"):
    import carlalite_env

    for rid in carlalite_env.list_routes(split):
        env = make_env(rid, split=split)
        if predicate(env.world):
            return env
    raise AssertionError("no route with the wanted feature")


def test_vehicle_collision_counted_and_penalised():
    env = make_env("Town01-train-00")
    lane, s, _ = route_point_ahead(env.world, 25.0)
    env.world.traffic.add_vehicle(lane, s, v=0.0, v0=0.0)
    info = drive(env, 200, stop_when=lambda i: i["metrics"]["infractions"]["collisions_vehicle"] > 0)
    m = info["metrics"]
    assert m["infractions"]["collisions_vehicle"] == 1
    assert m["infraction_penalty"] == pytest.approx(PENALTY["collisions_vehicle"] * (1 - m["off_lane_pct"] / 100))
    assert "collisions_vehicle" in info["events"]


def test_collision_ends_training_episode_with_terminal_penalty():
    env = make_env("Town01-train-00", mode="train")
    lane, s, _ = route_point_ahead(env.world, 25.0)
    env.world.traffic.add_vehicle(lane, s, v=0.0, v0=0.0)
    from tests.carlalite_env.helpers import follow

    for _ in range(200):
        speed_before = env.world.ego.speed
        _, reward, term, trunc, info = env.step(follow(env))
        if term:
            break
    assert term and info["termination"] == "collisions_vehicle"
    assert info["reward_terms"]["r_terminal"] == pytest.approx(-1.0 - env.world.ego.speed)
    assert speed_before > 1.0


def test_walker_collision():
    def has_crossing(w):
        return any(np.isin(c.lanes, w.route.lanes[:3]).any() for c in w.town.crossings)

    env = _first_route_with(has_crossing)
    w = env.world
    t = w.town
    lane, s, k = route_point_ahead(w, 20.0)
    # a standing walker right on the route, 20 m ahead, on the nearest walker segment point
    p = w.route.xy[k]
    d = np.linalg.norm(t.walk.xy - p, axis=1)
    j = int(np.argmin(d))
    seg = int(np.searchsorted(t.walk.start, j, side="right") - 1)
    w.walkers.add_walker(seg, (j - t.walk.start[seg]) * 0.5, speed=0.0)
    w.walkers.xy[-1] = p  # stand exactly on the route
    w.walkers.update_pose = lambda: None  # frozen in place for the test
    info = drive(env, 200, stop_when=lambda i: i["metrics"]["infractions"]["collisions_pedestrian"] > 0)
    m = info["metrics"]
    assert m["infractions"]["collisions_pedestrian"] == 1
    assert m["infraction_penalty"] == pytest.approx(PENALTY["collisions_pedestrian"] * (1 - m["off_lane_pct"] / 100))


def test_layout_collision_with_a_building():
    env = make_env("Town01-train-00")
    w = env.world
    t = w.town
    rows, cols = np.nonzero(t.raster_static)
    xy = np.stack([t.raster_origin[0] + cols * 0.5, t.raster_origin[1] - rows * 0.5], 1)
    j = int(np.argmin(np.linalg.norm(xy - w.ego.position, axis=1)))
    d = xy[j] - w.ego.position
    w.ego.heading = float(np.arctan2(d[1], d[0]))  # face the nearest building and drive into it
    for _ in range(300):
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0]))
        if info["metrics"]["infractions"]["collisions_layout"] or term or trunc:
            break
    m = info["metrics"]
    assert m["infractions"]["collisions_layout"] == 1
    assert m["infraction_penalty"] == pytest.approx(PENALTY["collisions_layout"] * (1 - m["off_lane_pct"] / 100))
    assert m["off_lane_pct"] > 0  # it left the road to get there


def _route_with_line(is_stop):
    def pred(w):
        lines = w.route_stop_line
        return any(w.town.stopline_is_stop[j] == is_stop for j in lines)

    return _first_route_with(pred)


def test_red_light():
    env = _route_with_line(False)
    w = env.world
    red = np.full(len(w.town.light_lanes), RED)
    w.lights.update = lambda time_s: red  # every light red
    w.lights.state = red
    info = _autopilot_run(env, 3000, blind=dict(light_m=np.inf),
                          stop_when=lambda i: i["metrics"]["infractions"]["red_light"] > 0)
    m = info["metrics"]
    assert m["infractions"]["red_light"] == 1
    assert m["infraction_penalty"] == pytest.approx(PENALTY["red_light"] * (1 - m["off_lane_pct"] / 100))


def _autopilot_run(env, n, blind=None, stop_when=None):
    """The autopilot, blind to what blind names (Hazards fields and the values it sees instead)."""
    import dataclasses

    from agents.autopilot import Autopilot

    w = env.world
    real = w.hazards
    w.hazards = lambda *a, **k: dataclasses.replace(real(*a, **k), **(blind or {}))
    ap = Autopilot(env)
    info = None
    for _ in range(n):
        _, _, term, trunc, info = env.step(ap.act())
        if term or trunc or (stop_when and stop_when(info)):
            break
    w.hazards = real
    return info


def test_stop_sign_run_and_respected():
    env = _route_with_line(True)
    info = _autopilot_run(env, 3000, blind=dict(stop_sign_m=np.inf, stop_sign=-1, stop_lines=()),
                          stop_when=lambda i: i["metrics"]["infractions"]["stop_infraction"] > 0)
    m = info["metrics"]
    assert m["infractions"]["stop_infraction"] == 1
    assert m["infraction_penalty"] == pytest.approx(PENALTY["stop_infraction"] * (1 - m["off_lane_pct"] / 100))


def test_a_stop_sign_run_leaves_the_bev_until_the_ego_has_left_it():
    # Leaderboard RunningStopTest drops its target sign once the ego is through; Roach's BEV draws only the target.
    # Drawn red again at once, the line behind the ego's centre would hold a coach that stops in the junction.
    import carlalite_env
    from tests.carlalite_env.helpers import follow

    for rid in carlalite_env.list_routes("train"):
        env = make_env(rid, obs_keys=["bev"])
        w, t = env.world, env.world.town
        stops = [line for line in w.route_stop_line if t.stopline_is_stop[line]]
        if stops:
            break
    j, sensor = stops[0], env.sensors["bev"]
    sign = t.stopline_sign[j]
    for _ in range(3000):
        obs, _, term, trunc, info = env.step(follow(env, 0.6))  # never stops
        if info["metrics"]["infractions"]["stop_infraction"] or term or trunc:
            break
    assert info["metrics"]["infractions"]["stop_infraction"] == 1 and w.sign_done[sign]
    col, row = (int(v) for v in sensor.pixel_of(w, t.stopline_xy[j]))
    assert abs(row - sensor.ego_row) < 3  # just crossed: the line is under the ego, and not drawn
    assert obs["bev"][11, row - 3:row + 4, col - 5:col + 6].max() < 255
    while np.hypot(*(t.stopline_xy[j] - w.ego.position)) < 23.0:
        _, _, term, trunc, info = env.step(follow(env, 0.6))
        assert not (term or trunc)
    assert not w.sign_done[sign]  # re-armed for a later visit to that approach
    assert info["metrics"]["infractions"]["stop_infraction"] == 1


def _stop_short_of_the_first_stop_sign(env, centre_m, then_drive=True):
    """Drive towards the route's first stop sign, stand still with the centre ~centre_m before its line, then
    drive through (unless then_drive is False); returns (where it stood, the stop infractions counted)."""
    from tests.carlalite_env.helpers import follow

    w = env.world
    j = next(i for i, line in enumerate(w.route_stop_line) if w.town.stopline_is_stop[line])
    line_s = w.route.s[w.route_stop_k[j]]
    stood, info = None, None
    for _ in range(3000):
        to_line = line_s - w.route.s[w.k]  # centre to line along the route
        if stood is None and to_line < centre_m + 0.5 * w.ego.speed ** 2 / 8.0 + 0.3:
            act = np.array([-1.0, follow(env)[1]], np.float32)  # full brake (8 m/s2)
            if w.ego.speed < 0.01:
                stood = to_line
                if not then_drive:
                    break
        else:
            act = follow(env, 0.6)
        _, _, term, trunc, info = env.step(act)
        if term or trunc or to_line < -10.0:
            break
    return stood, info["metrics"]["infractions"]["stop_infraction"]


def test_a_stop_counts_anywhere_the_stop_sign_affects_the_ego():
    # Leaderboard 1.0 RunningStopTest: affected from 20 m (20 waypoints, 1 m apart) before the sign's volume
    stood, n = _stop_short_of_the_first_stop_sign(_route_with_line(True), 15.0)
    assert 13.0 < stood < 17.0 and n == 0
    stood, n = _stop_short_of_the_first_stop_sign(_route_with_line(True), 26.0)
    assert 24.0 < stood < 28.0 and n == 1


def test_a_stop_serves_the_stop_sign_of_every_lane_of_its_approach():
    # Town05's two-lane approaches: one sign per approach (CARLA), so the line beside the ego clears too
    def two_lane_stop(w):
        t = w.town
        return any(t.stopline_is_stop[j] and (t.stopline_sign == t.stopline_sign[j]).sum() > 1
                   for j in w.route_stop_line)

    env = _first_route_with(two_lane_stop, split="test")
    w, t = env.world, env.world.town
    j = next(line for line in w.route_stop_line if t.stopline_is_stop[line])
    group = np.flatnonzero(t.stopline_sign == t.stopline_sign[j])
    assert len(group) == 2 and not w.stop_done[group].any()
    stood, _ = _stop_short_of_the_first_stop_sign(env, 5.0, then_drive=False)
    assert 0.0 < stood < 7.0 and w.stop_done[group].all()
    assert w.stop_done.sum() == len(group)  # no other sign


def test_off_lane_driving_scales_the_penalty():
    env = make_env("Town01-train-00")
    w = env.world
    h = w.route.heading[0]
    left = np.array([-np.sin(h), np.cos(h)])
    w.ego.position = w.ego.position + 3.5 * left  # onto the opposite lane, still facing forward
    for _ in range(60):
        _, _, term, trunc, info = env.step(np.array([0.5, 0.0]))
    m = info["metrics"]
    assert m["off_lane_pct"] > 0
    assert m["infraction_penalty"] == pytest.approx(1 - m["off_lane_pct"] / 100)
    assert m["driving_score"] == pytest.approx(m["route_completion"] * m["infraction_penalty"])


def test_route_deviation_ends_the_route():
    env = make_env("Town01-train-00")
    w = env.world
    w.ego.position = w.ego.position + np.array([0.0, 40.0]) * 0 + 40.0 * np.array(
        [-np.sin(w.route.heading[0]), np.cos(w.route.heading[0])])
    _, _, term, trunc, info = env.step(np.array([0.0, 0.0]))
    assert term and info["termination"] == "route_dev"
    assert info["metrics"]["infractions"]["route_dev"] == 1
    assert info["metrics"]["route_completion"] < 100


def test_blocked_after_180_s_standing():
    env = make_env("Town01-train-00")
    n = 0
    while True:
        _, _, term, trunc, info = env.step(np.array([-1.0, 0.0]))
        n += 1
        if term or trunc:
            break
    assert info["termination"] == "vehicle_blocked"
    assert n == 1800  # 180 s at 10 Hz
    assert info["metrics"]["infraction_penalty"] == 1.0  # no coefficient: RC stays partial


def test_timeout_truncates():
    env = make_env("Town01-train-00")
    assert env.world.timeout_s == pytest.approx(0.8 * env.world.route.length + 5.0)
    env.world.timeout_s = 2.0
    for _ in range(25):
        _, _, term, trunc, info = env.step(np.array([0.3, 0.0]))
        if term or trunc:
            break
    assert trunc and not term and info["termination"] == "route_timeout"


def test_autopilot_respects_lights_and_stop_signs():
    env = _route_with_line(True)
    info = _autopilot_run(env, 20000)
    m = info["metrics"]
    assert info["termination"] == "completed"
    assert m["infractions"]["stop_infraction"] == 0 and m["infractions"]["red_light"] == 0
