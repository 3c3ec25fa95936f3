"""The autopilot completes every route of every split in empty traffic (RC 100), without infractions, and keeps its
own stop memory."""
import pytest

import carlalite_env
from agents.autopilot import Autopilot
from carlalite_env.env import LeaderboardLiteEnv
from carlalite_env.world.world import EGO_LENGTH


@pytest.mark.parametrize("split", ["train", "test"])
def test_autopilot_completes_every_route_in_empty_traffic(split):
    env = LeaderboardLiteEnv(split=split, traffic="empty", obs_keys=["speed"])
    ap = Autopilot(env)
    failures = []
    for rid in carlalite_env.list_routes(split):
        obs, _ = env.reset(seed=0, options={"route": rid})
        while True:
            obs, _, term, trunc, info = env.step(ap.act(obs))
            if term or trunc:
                break
        m = info["metrics"]
        bad = {k: v for k, v in m["infractions"].items() if v}
        if m["route_completion"] < 100 or not m["success"] or bad:
            failures.append((rid, m["route_completion"], bad))
    assert not failures


def test_the_autopilot_keeps_its_own_stop_memory():
    # policies keep their own memory: the world has no stop-line state for the autopilot; the autopilot marks
    # the stop sign's line once it has stopped at it, forgets it once through, and starts each episode empty
    env = LeaderboardLiteEnv(split="train", route="Town01-train-00", traffic="empty", obs_keys=["speed"])
    obs, _ = env.reset(seed=0)
    w, ap = env.world, Autopilot(env)
    assert not hasattr(w, "stop_at_line")
    i = next(i for i, j in enumerate(w.route_stop_line) if w.town.stopline_is_stop[j])
    line, line_k = w.route_stop_line[i], w.route_stop_k[i]
    marked_at = None
    while w.k < line_k + 10:
        action = ap.act(obs)
        if ap._stopped_at_line[line] and marked_at is None:
            marked_at = (w.ego.speed, float(w.route.s[line_k] - w.route.s[w.k]))
        obs, _, term, trunc, info = env.step(action)
        assert not (term or trunc)
    ap.act(obs)
    speed, centre_to_line_m = marked_at
    assert speed < 0.1 and 0.0 < centre_to_line_m < 6.0 + 0.5 * EGO_LENGTH  # a full stop, the front at the line
    assert not ap._stopped_at_line.any() and info["metrics"]["infractions"]["stop_infraction"] == 0
    ap._stopped_at_line[line] = True
    obs, _ = env.reset(seed=0)
    ap.act(obs)
    assert not ap._stopped_at_line.any()  # a new episode forgets
