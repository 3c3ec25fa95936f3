"""Roach's reward terms (carlalite_env/reward.py, docs/reference.md §3) in hand-made situations, and in the env."""
import numpy as np
import pytest

from carlalite_env.config import DEFAULT_CONFIG
from carlalite_env.reward import desired_speed, roach_reward
from carlalite_env.world.lights import GREEN, RED
from carlalite_env.world.world import Hazards
from tests.carlalite_env.helpers import follow, make_env

WEIGHTS = DEFAULT_CONFIG["reward"]
V_MAX = WEIGHTS["v_max"]


def hazards(**near):
    free = dict(vehicle_m=np.inf, walker_m=np.inf, light_m=np.inf, light_state=-1, stop_sign_m=np.inf, stop_sign=-1,
                stop_lines=())
    return Hazards(**{**free, **near})


def reward(speed, haz=None, **kw):
    args = dict(speed=speed, lateral_offset=0.0, heading_error=0.0, steer=0.0, last_steer=0.0,
                hazards=haz or hazards(), terminal=False, severe=False, weights=WEIGHTS)
    args.update(kw)
    return roach_reward(**args)


def test_standing_still_on_a_free_road_is_penalised_against_driving_at_v_max():
    total_stand, stand = reward(0.0)
    total_drive, drive = reward(V_MAX)
    assert stand["v_desired"] == drive["v_desired"] == V_MAX
    assert stand["r_speed"] == pytest.approx(0.0) and drive["r_speed"] == pytest.approx(1.0)
    assert total_stand < total_drive


def test_speeding_past_v_desired_is_penalised_like_driving_too_slowly():
    # a walker 8 m ahead: v_desired ramps to 0 over 5 m and stops 6 m short -> V_MAX * 2 / 5
    haz = hazards(walker_m=8.0)
    v_des = desired_speed(haz, V_MAX)
    assert v_des == pytest.approx(V_MAX * 2.0 / 5.0)
    _, at = reward(v_des, haz)
    _, fast = reward(V_MAX, haz)
    _, faster = reward(V_MAX + 2.0, hazards())  # over v_max on a free road too
    assert at["r_speed"] == pytest.approx(1.0)
    assert fast["r_speed"] == pytest.approx(1.0 - (V_MAX - v_des) / V_MAX) and fast["r_speed"] < at["r_speed"]
    assert faster["r_speed"] == pytest.approx(1.0 - 2.0 / V_MAX)


@pytest.mark.parametrize("near, v_expected", [
    (dict(vehicle_m=8.0), 0.0),  # stops 8 m short of a vehicle
    (dict(vehicle_m=20.0), V_MAX),  # beyond the ramp
    (dict(light_m=7.5, light_state=RED), V_MAX * 2.5 / 5.0),
    (dict(light_m=7.5, light_state=GREEN), V_MAX),  # a green light does not slow it
    (dict(stop_sign_m=6.0, stop_sign=0), V_MAX * 1.0 / 5.0),
    (dict(walker_m=7.0, vehicle_m=12.0), V_MAX * 1.0 / 5.0),  # the nearest constraint wins
])
def test_v_desired_drops_for_each_hazard_over_its_margin(near, v_expected):
    assert desired_speed(hazards(**near), V_MAX) == pytest.approx(v_expected)


def test_position_rotation_action_and_terminal_terms():
    _, t = reward(V_MAX, lateral_offset=-1.0, heading_error=0.3, steer=0.2, last_steer=0.0)
    assert t["r_position"] == pytest.approx(-0.5) and t["r_rotation"] == pytest.approx(-0.3)
    assert t["r_action"] == pytest.approx(-0.1)
    assert reward(V_MAX, steer=0.205, last_steer=0.2)[1]["r_action"] == 0.0  # a change of 0.005 is free
    assert reward(V_MAX, last_steer=None)[1]["r_action"] == 0.0  # the first step has no previous steer
    assert reward(4.0, terminal=True)[1]["r_terminal"] == pytest.approx(-1.0)
    assert reward(4.0, terminal=True, severe=True)[1]["r_terminal"] == pytest.approx(-5.0)  # -1 - speed
    total, terms = reward(4.0, lateral_offset=1.0, terminal=True, severe=True, steer=0.5)
    assert total == pytest.approx(sum(terms[k] for k in ("r_speed", "r_position", "r_rotation", "r_action", "r_terminal")))


def test_infraction_term_is_the_leaderboards_share_and_off_by_default():
    # Leaderboard coefficients: vehicle 0.60, pedestrian 0.50; a route deviation carries none (metrics.PENALTY)
    total, terms = reward(4.0, events=["collisions_vehicle", "collisions_pedestrian", "route_dev"])
    assert terms["r_infraction"] == pytest.approx(-0.4 - 0.5)
    assert WEIGHTS["w_infraction"] == 0.0  # Roach's reward: the term is reported and not paid
    assert total == pytest.approx(reward(4.0)[0])
    weighted = dict(WEIGHTS, w_infraction=100.0)
    total_w, _ = reward(4.0, events=["collisions_vehicle"], weights=weighted)
    assert total_w == pytest.approx(reward(4.0)[0] - 40.0)


def test_the_env_reports_the_terms_and_standing_still_earns_less_than_driving():
    env = make_env("Town01-train-00", mode="train")
    stand = [env.step(np.array([-1.0, 0.0], np.float32))[4]["reward_terms"] for _ in range(10)]
    assert all(t["r_speed"] < 0.1 for t in stand)  # v ~ 0 while v_desired = v_max on the free road
    drive = []
    for _ in range(80):
        _, r, term, trunc, info = env.step(follow(env))
        drive.append((r, info["reward_terms"], env.world.ego.speed))
        assert not (term or trunc)
    assert set(drive[-1][1]) == {"r_speed", "r_position", "r_rotation", "r_action", "r_terminal", "r_infraction",
                                 "v_desired"}
    _, terms, v = drive[-1]
    assert terms["r_speed"] == pytest.approx(1.0 - abs(v - terms["v_desired"]) / V_MAX)
    assert max(t["r_speed"] for _, t, _ in drive) > 0.8 > max(t["r_speed"] for t in stand)
