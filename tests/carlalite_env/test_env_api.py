"""The env's public contract: registration, checkers, spaces, configuration errors, determinism, commands."""
import gymnasium as gym
import numpy as np
import pytest

import carlalite_env
from carlalite_env.world.routes import CHANGELANELEFT, CHANGELANERIGHT, LANEFOLLOW, LEFT, RIGHT, STRAIGHT, build_route

FAST_KEYS = ["speed", "command", "measurements"]


@pytest.mark.parametrize("env_id", carlalite_env.ENV_IDS)
def test_checkers_pass_on_every_registered_id(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, obs_keys=FAST_KEYS, traffic="regular")
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(env_id, obs_keys=FAST_KEYS, traffic="regular").unwrapped, warn=True)


def test_split_sizes_follow_the_offline_leaderboard():
    train, test = carlalite_env.list_routes("train"), carlalite_env.list_routes("test")
    assert len(train) == 50 and len(test) == 26
    assert carlalite_env.list_routes("eval") == train
    per_town = {t: len(carlalite_env.list_routes("train", t)) for t in carlalite_env.list_towns("train")}
    assert per_town == {"Town01": 10, "Town03": 20, "Town04": 10, "Town06": 10}
    per_town = {t: len(carlalite_env.list_routes("test", t)) for t in carlalite_env.list_towns("test")}
    assert per_town == {"Town02": 6, "Town04": 10, "Town05": 10}
    routes = carlalite_env.all_routes()
    town04_train = {routes[r].lanes for r in carlalite_env.list_routes("train", "Town04")}
    town04_test = {routes[r].lanes for r in carlalite_env.list_routes("test", "Town04")}
    assert not town04_train & town04_test
    for rid in train + test:
        assert 300 <= routes[rid].length_m <= 1500


def test_route_ids_are_stable():
    # a route id names the same route in every release: guard the first and last ids' content
    r = carlalite_env.all_routes()
    assert r["Town01-train-00"].town == "Town01" and r["Town05-test-09"].split == "test"


def test_bad_configuration_names_the_valid_choices():
    with pytest.raises(ValueError, match="valid"):
        gym.make("LeaderboardLite-v0", trafic="busy")
    with pytest.raises(ValueError, match="busy"):
        gym.make("LeaderboardLite-v0", traffic="heavy")
    with pytest.raises(ValueError, match="Town02"):
        gym.make("LeaderboardLite-v0", split="test", town="Town01")
    with pytest.raises(ValueError, match="WetSunset"):
        gym.make("LeaderboardLite-v0", split="test", weather="ClearNoon")
    with pytest.raises(ValueError, match="Town01-train-00"):
        gym.make("LeaderboardLite-v0", route="Town02-test-00")
    with pytest.raises(ValueError, match="camera"):
        gym.make("LeaderboardLite-v0", obs_keys=["lidar"])
    env = gym.make("LeaderboardLite-v0", obs_keys=FAST_KEYS)
    with pytest.raises(ValueError, match="route"):
        env.reset(seed=0, options={"rout": "x"})


def test_actions_are_validated_and_clipped():
    env = gym.make("LeaderboardLite-v0", obs_keys=FAST_KEYS, traffic="empty").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    env.step(np.array([5.0, 0.0]))  # clipped to full throttle
    assert env.world.last_action[0] == 1.0
    assert env.world.ego.speed == pytest.approx(0.3, abs=0.05)  # 3 m/s2 for 0.1 s


def test_same_seed_same_actions_same_episode():
    def run():
        env = gym.make("LeaderboardLite-v0", obs_keys=FAST_KEYS, traffic="busy", route="Town03-train-04")
        obs, _ = env.reset(seed=7)
        from agents.autopilot import Autopilot

        ap = Autopilot(env)
        out = []
        for _ in range(150):
            obs, r, term, trunc, info = env.step(ap.act(obs))
            w = env.unwrapped.world
            out.append((obs["measurements"].tobytes(), r, w.traffic.xy.tobytes(), w.walkers.xy.tobytes()))
        return out

    assert run() == run()


def test_reset_seed_draws_route_and_weather_from_the_split():
    env = gym.make("LeaderboardLite-v0", split="test", obs_keys=FAST_KEYS, traffic="empty")
    seen = {env.reset(seed=s)[1]["route"] for s in range(12)}
    assert len(seen) > 3 and all(r in carlalite_env.list_routes("test") for r in seen)
    _, info = env.reset(seed=0, options={"route": "Town05-test-03", "weather": "WetSunset"})
    assert info["route"] == "Town05-test-03" and info["weather"] == "WetSunset"
    assert set(info["metrics"]) >= {"route_completion", "success", "driving_score", "infraction_penalty",
                                    "infractions", "distance_m"}


def test_commands_follow_the_route():
    for rid in carlalite_env.list_routes("train"):
        r = build_route(carlalite_env.all_routes()[rid])
        t = r.town
        for li in set(r.lanes):
            ln = t.lanes[li]
            pts = r.command[r.lane == li]
            if ln.kind == "connector" and ln.turn in ("left", "right", "straight"):
                want = {"left": LEFT, "right": RIGHT, "straight": STRAIGHT}[ln.turn]
                assert np.all(pts == want), (rid, ln.id)
                # and the command comes 15 m ahead of the junction
                first = np.flatnonzero(r.lane == li)[0]
                if first >= 30:
                    assert np.all(r.command[first - 25:first] == want)
        assert set(np.unique(r.command)) <= {LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT, CHANGELANERIGHT}
    # lane changes show up where the route changes lane
    saw_change = False
    for rid in carlalite_env.list_routes("train") + carlalite_env.list_routes("test"):
        r = build_route(carlalite_env.all_routes()[rid])
        if np.any((r.command == CHANGELANELEFT) | (r.command == CHANGELANERIGHT)):
            saw_change = True
    assert saw_change


def test_random_routes_are_drawn_in_train_towns_and_avoid_the_test_routes_movements():
    from carlalite_env.world.routes import random_route, test_only_movements
    from carlalite_env.world.town import load_town

    env = gym.make("LeaderboardLite-v0", split="train", traffic="empty", obs_keys=["speed"]).unwrapped
    seen = {}
    for seed in range(12):
        env.reset(seed=seed, options={"route": "random"})
        seen[env.route_id] = env.town_name
        assert env.route_id.startswith(f"random-{env.town_name}-")
        assert 300.0 <= env.world.route.length <= 1500.0
    assert set(seen.values()) <= {"Town01", "Town03", "Town04", "Town06"} and len(set(seen.values())) >= 3
    env.reset(seed=3, options={"route": "random"})
    again = env.route_id
    env.reset(seed=3, options={"route": "random"})
    assert env.route_id == again  # the reset seed draws the route
    t = load_town("Town04")
    test_only = test_only_movements("Town04")
    assert test_only  # the check below means something
    rng = np.random.default_rng(0)
    for _ in range(40):
        spec = random_route("train", "Town04", rng)
        assert not test_only & {t.lane_by_id(i) for i in spec.lanes}
    with pytest.raises(ValueError, match="train or eval split"):
        gym.make("LeaderboardLite-v0", split="test", route="random")
    with pytest.raises(ValueError, match="valid splits"):
        random_route("test", "Town02", rng)
