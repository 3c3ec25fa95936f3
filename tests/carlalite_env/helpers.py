"""Small scenario helpers shared by the env tests."""
import numpy as np

from carlalite_env.env import LeaderboardLiteEnv


def make_env(route="Town01-train-00", split="train", **kw):
    kw.setdefault("obs_keys", ["speed", "command", "measurements"])
    kw.setdefault("traffic", "empty")
    env = LeaderboardLiteEnv(split=split, route=route, **kw)
    env.reset(seed=0)
    return env


def follow(env, acc=1.0):
    """Steer along the route (pure pursuit) with a fixed acc: drives through whatever is ahead."""
    from agents.autopilot import Autopilot

    a = Autopilot(env).act()
    return np.array([acc, a[1]], np.float32)


def drive(env, n, acc=1.0, stop_when=None):
    info = None
    for _ in range(n):
        _, _, term, trunc, info = env.step(follow(env, acc))
        if term or trunc or (stop_when is not None and stop_when(info)):
            break
    return info


def route_point_ahead(world, metres):
    """(lane, s) of the route point `metres` ahead of the ego."""
    r = world.route
    k = min(world.k + int(metres / 0.5), r.n - 1)
    return int(r.lane[k]), float(r.lane_s[k]), k
