"""Busy traffic holds up over a long episode: no gridlock, (almost) no NPC-NPC collisions."""
import numpy as np
import pytest

from agents.autopilot import Autopilot
from carlalite_env.env import LeaderboardLiteEnv
from carlalite_env.world.lights import GREEN, RED, YELLOW, TrafficLights
from carlalite_env.world.town import load_town


@pytest.mark.parametrize("route", ["Town01-train-01", "Town03-train-00"])
def test_busy_traffic_keeps_moving(route):
    env = LeaderboardLiteEnv(route=route, traffic="busy", obs_keys=["speed"])
    obs, _ = env.reset(seed=0)
    ap = Autopilot(env)
    moving, km, collisions = [], 0.0, 0
    for i in range(3000):  # 5 simulated minutes
        obs, _, term, trunc, info = env.step(ap.act(obs))
        if i % 100 == 0:
            moving.append(np.mean(env.world.traffic.v > 0.5))
        if term or trunc or i == 2999:
            km, collisions = km + info["npc_km"], collisions + info["npc_collisions"]
            obs, _ = env.reset(seed=i)
    assert np.mean(moving[-10:]) > 0.3  # most of the town still flows
    assert km > 20.0
    assert collisions / km < 0.2


def test_light_phases_cycle_and_never_show_two_greens_at_once(rng):
    town = load_town("Town01")
    lights = TrafficLights(town)
    lights.reset(rng)
    seen = set()
    for step in range(600):
        st = lights.update(step * 0.1)
        seen |= set(st.tolist())
        for ni in range(len(town.signal_nodes)):
            m = town.light_node == ni
            greens = set(town.light_group[m][st[m] != RED].tolist())
            assert len(greens) <= 1  # one group of approaches at a time
    assert seen == {GREEN, YELLOW, RED}


def test_npcs_stop_at_red_lights():
    env = LeaderboardLiteEnv(route="Town01-train-00", traffic="busy", obs_keys=["speed"])
    env.reset(seed=0)
    w = env.world
    red = np.full(len(w.town.light_lanes), RED)
    w.lights.update = lambda t: red
    tr = w.traffic
    tr.granted[:] = False
    tr.occ[:] = 0
    for _ in range(300):
        env.step(np.array([-1.0, 0.0]))
    # nobody on a signalised approach has passed its stop line since
    on_light = w.town.light_of_lane[tr.lane] >= 0
    past = tr.s > w.town.lane_stop_s[tr.lane] + 0.5
    assert not np.any(on_light & past & ~tr.granted)
