"""Routes a user writes (carlalite_env/world/route_file.py, docs/routes.md): the example file round-trips through
the env and the autopilot, and bad input is refused with a message naming what is wrong and where."""
import json
from pathlib import Path

import gymnasium as gym
import pytest

import carlalite_env
from carlalite_env.world.route_file import RouteFileError, load_route_file, parse_route, training_leak

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "routes" / "my_routes.json"
TWIN = ("Town01-left-right", "Town01-train-05")  # the example's turns-form twin of a benchmark route


def test_the_example_file_resolves_every_form():
    specs = load_route_file(EXAMPLE)
    assert list(specs) == ["Town01-left-right", "Town03-roundabout-waypoints", "Town02-held-out", "Town05-lanes"]
    bench = carlalite_env.all_routes()
    mine, theirs = specs[TWIN[0]], bench[TWIN[1]]
    assert (mine.town, mine.lanes, mine.start_s, mine.goal_s, mine.length_m) == \
        (theirs.town, theirs.lanes, theirs.start_s, theirs.goal_s, theirs.length_m)
    # waypoints taken along Town03-train-04 snap back onto its lanes
    assert specs["Town03-roundabout-waypoints"].lanes == bench["Town03-train-04"].lanes
    assert specs["Town02-held-out"].split == "test" and specs["Town02-held-out"].weather == "WetSunset"
    assert all(s.length_m >= 100 for s in specs.values())


def autopilot_episode(env, seed, route, weather=None):
    from agents.autopilot import Autopilot

    options = {"route": route} | ({"weather": weather} if weather else {})
    obs, info = env.reset(seed=seed, options=options)
    act = Autopilot(env).act
    while True:
        obs, _, term, trunc, info = env.step(act(obs))
        if term or trunc:
            return info


@pytest.mark.parametrize("split", ["train", "test"])
def test_the_autopilot_completes_the_example_routes_of_a_split(split):
    env = gym.make("LeaderboardLite-v0", split=split, traffic="regular", obs_keys=["speed"],
                   routes_file=str(EXAMPLE)).unwrapped
    for rid, spec in load_route_file(EXAMPLE).items():
        if (spec.split == "test") != (split == "test"):
            continue
        info = autopilot_episode(env, 0, rid)
        assert info["route"] == rid and info["town"] == spec.town
        assert info["weather"] == (spec.weather or info["weather"])
        assert info["metrics"]["success"], (rid, info["termination"], info["metrics"]["route_completion"])


def test_a_user_route_scores_as_the_benchmark_route_of_its_geometry():
    def env(**kw):  # a fresh env each: an env's towns keep their world between episodes
        return gym.make("LeaderboardLite-v0", split="train", traffic="busy", obs_keys=["speed"], **kw).unwrapped

    mine = autopilot_episode(env(routes_file=str(EXAMPLE)), 3, TWIN[0], "ClearNoon")
    theirs = autopilot_episode(env(), 3, TWIN[1], "ClearNoon")
    assert mine["metrics"]["success"] and mine["metrics"] == theirs["metrics"]
    assert (mine["route"], theirs["route"]) == TWIN
    # the benchmark's ids stay valid beside the file's
    assert autopilot_episode(env(routes_file=str(EXAMPLE)), 3, TWIN[1], "ClearNoon")["metrics"] == theirs["metrics"]


def test_reset_takes_an_inline_route_and_draws_from_the_file():
    env = gym.make("LeaderboardLite-v0", split="test", traffic="empty", obs_keys=["speed"],
                   routes_file=str(EXAMPLE)).unwrapped
    drawn = {env.reset(seed=s)[1]["route"] for s in range(8)}
    assert drawn == {"Town02-held-out", "Town05-lanes"}  # the file's test routes, not the benchmark's
    _, info = env.reset(seed=0, options={"route": {"id": "mine", "town": "Town02", "start": {"lane": "r7b0"},
                                                   "turns": ["left", "right"]}})
    assert info["route"] == "mine" and info["town"] == "Town02" and info["weather"] in carlalite_env.SPLIT_WEATHERS["test"]


# ------------------------------------------------------------------------------------------------ bad input

def refused(entry, match, **kw):
    with pytest.raises(RouteFileError, match=match) as e:
        parse_route(entry, "my-route", where="my_routes.json: route 'my-route'")
    assert "my_routes.json: route 'my-route'" in str(e.value)  # where
    return str(e.value)


def test_an_unknown_town_is_named_with_the_valid_ones():
    refused({"town": "Town07", "start": {"lane": "r0f0"}, "turns": ["left"]}, r"unknown town 'Town07'; valid: .*Town06")


def test_a_waypoint_off_every_road_says_how_far_the_nearest_lane_is():
    msg = refused({"town": "Town03", "waypoints": [[-130.0, -1.8], [60.0, 60.0]]},
                  r"waypoints\[1\]: \(60.0, 60.0\) is off every road of Town03")
    assert "m away" in msg


def test_a_route_too_short_gives_its_length_and_the_minimum():
    refused({"town": "Town01", "start": {"lane": "r11b0"}, "turns": [], "goal_s": 40.0},
            r"29.5 m long; a route is at least 100 m")


def test_a_turn_no_junction_allows_names_the_junction_and_its_turns():
    refused({"town": "Town01", "start": {"lane": "r11b0"}, "turns": ["left", "straight"]},
            r"turns\[1\] 'straight' at junction F \(entered on lane r8b0\): that junction allows \['left', 'right'\]")


def test_lanes_that_do_not_join_name_the_lanes_that_may_follow():
    refused({"town": "Town01", "lanes": ["r11b0", "r8b0"], "start_s": 10, "goal_s": 20},
            r"lanes\[1\] 'r8b0' does not follow 'r11b0' \(it may be followed by \['L:r11b0>r8b0'")


def test_unknown_keys_and_weathers_are_named_with_the_valid_ones():
    refused({"town": "Town01", "start": {"lane": "r11b0"}, "turns": ["left"], "goal": 3},
            r"unknown keys \['goal'\] for the turns form; valid: \['goal_s'")
    refused({"town": "Town01", "split": "train", "weather": "WetSunset", "start": {"lane": "r11b0"},
             "turns": ["left", "right"]}, r"weather 'WetSunset' is not one of a train route's")


def test_duplicate_ids_are_refused(tmp_path):
    route = {"town": "Town01", "start": {"lane": "r11b0"}, "turns": ["left", "right"]}
    path = tmp_path / "routes.json"
    path.write_text('{"version": 1, "routes": {"a": %s, "a": %s}}' % (json.dumps(route), json.dumps(route)))
    with pytest.raises(RouteFileError, match=r"routes.json: the key 'a' appears twice"):
        load_route_file(path)
    path.write_text(json.dumps({"version": 1, "routes": {"Town01-train-05": route}}))
    with pytest.raises(RouteFileError, match=r"route 'Town01-train-05': the id is taken by the benchmark's routes"):
        load_route_file(path)


def test_a_test_town_route_cannot_be_tagged_train_nor_driven_by_a_train_env():
    refused({"town": "Town02", "split": "train", "start": {"lane": "r7b0"}, "turns": ["left", "right"]},
            r"tagged split 'train' but Town02 is a test town")
    for rid, why in (("Town04-test-01", r"it takes junction movements that only Town04's test routes take: \['D1:r3f2>r4f0'\]"),
                     ("Town04-test-00", r"it drives the lanes of the test route Town04-test-00")):
        r = carlalite_env.all_routes()[rid]
        refused({"town": "Town04", "split": "train", "lanes": list(r.lanes), "start_s": r.start_s, "goal_s": r.goal_s},
                r"tagged split 'train' but " + why)
    env = gym.make("LeaderboardLite-v0", split="train", obs_keys=["speed"], routes_file=str(EXAMPLE)).unwrapped
    with pytest.raises(ValueError, match=r"route 'Town02-held-out' is tagged split 'test'"):
        env.reset(seed=0, options={"route": "Town02-held-out"})
    assert training_leak(load_route_file(EXAMPLE)["Town02-held-out"]) == "its split is 'test'"
    assert training_leak(load_route_file(EXAMPLE)["Town01-left-right"]) is None


def test_a_missing_route_file_and_a_bad_config_value_are_refused(tmp_path):
    with pytest.raises(RouteFileError, match="cannot read the route file"):
        gym.make("LeaderboardLite-v0", routes_file=str(tmp_path / "none.json"))
    with pytest.raises(ValueError, match="routes_file 3: a path"):
        gym.make("LeaderboardLite-v0", routes_file=3)


def test_turns_change_lanes_once_to_reach_a_turn_and_name_an_exit_where_one_lane_has_two():
    spec = parse_route({"town": "Town05", "start": {"lane": "r11b0"}, "turns": ["right", "straight"]}, "x")
    assert spec.lanes[:3] == ("r11b0", "r11b1", "G21:r11b1>r7b1")  # r11b0 may not turn right: one lane change
    refused({"town": "Town06", "start": {"lane": "r3f0"}, "turns": ["straight"]},
            r"'straight' at junction D3 has 2 exits \['r4f0', 'r10f0'\]; name one as 'straight>r4f0'")
    spec = parse_route({"town": "Town06", "start": {"lane": "r3f0"}, "turns": ["straight>r10f0"]}, "x")
    assert spec.lanes[1:3] == ("D3:r3f0>r10f0", "r10f0")
