"""The autopilot completes every route of every split in empty traffic (RC 100), without infractions."""
import pytest

import carlalite_env
from agents.autopilot import Autopilot
from carlalite_env.env import LeaderboardLiteEnv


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
