"""The no-test-leakage guarantee of the agent's training (the paper's claim is generalisation to NEW towns and
weathers, so no frame of a test town, a test route or a non-train weather may reach its training data).

Training conditions are read from the env's own data: the train split's routes (``carlalite_env.list_routes
("train")``: Town01, Town03, Town04's train routes, Town06) and weathers (``SPLIT_WEATHERS["train"]``: ClearNoon,
WetNoon, HardRainNoon, ClearSunset). Every training stage checks before it works:

    check_training_conditions(stage=..., routes=..., weathers=..., split=...)  before driving (demos, DAgger)
    check_training_shards(shards, stage=...)                                  before caching features or fitting
    TrainConditionsGuard(env, stage=...)                                      at every reset of a collection env

Each raises ``TestConditionError`` (a ValueError) naming the offending routes/towns/weathers and the valid ones.
A route that is not a benchmark id (a user's route file, a random route) is given as its RouteSpec and checked by
what it drives (``carlalite_env.world.route_file.training_leak``: tagged 'train', a train town, no test-only
junction movement).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Optional, Sequence

import gymnasium as gym


class TestConditionError(ValueError):
    """A test town, test route or non-train weather would enter a training stage."""

    __test__ = False  # not a pytest test class


def train_routes() -> list:
    import carlalite_env

    return list(carlalite_env.list_routes("train"))


def train_weathers() -> tuple:
    from carlalite_env.sensors.weather import SPLIT_WEATHERS

    return tuple(SPLIT_WEATHERS["train"])


def _town(route: str) -> str:
    return route.split("-", 1)[0]


def check_training_conditions(*, stage: str, routes: Iterable[str] = (), weathers: Iterable[Optional[str]] = (),
                              split: str = "train") -> None:
    """Raise TestConditionError unless ``split`` is "train", every route is a train route (an id, or the RouteSpec
    of a route outside the benchmark) and every weather a train weather (None: the env draws one of its split's,
    i.e. a train weather)."""
    from carlalite_env.world.route_file import training_leak

    if split != "train":
        raise TestConditionError(f"{stage}: split={split!r}; training stages only drive split='train' "
                                 f"(the 'eval' and 'test' splits are for evaluation)")
    routes = list(routes)
    leaks = [f"{r.id} ({why})" for r in routes if not isinstance(r, str) and (why := training_leak(r))]
    if leaks:
        raise TestConditionError(f"{stage}: {'; '.join(leaks)}: not to be trained on; training uses only "
                                 f"train-tagged routes in the train towns, Town04 off its test routes' junction movements")
    routes = [r for r in routes if isinstance(r, str)]
    valid = set(train_routes())
    bad = sorted({r for r in routes if r not in valid})
    if bad:
        towns = sorted({_town(r) for r in bad})
        raise TestConditionError(f"{stage}: routes {bad} (towns {towns}) are not train routes; training uses only "
                                 f"the train split's routes (towns {sorted({_town(r) for r in valid})}, Town04 on its "
                                 f"train routes only)")
    ok = train_weathers()
    badw = sorted({w for w in weathers if w is not None and w not in ok})
    if badw:
        raise TestConditionError(f"{stage}: weathers {badw} are not train weathers; valid: {list(ok)}")


def check_training_shards(shards: Sequence[Path], *, stage: str) -> None:
    """Check the route and weather every shard's meta.json records (agents/cilrs/data.py) before using it."""
    from agents.cilrs.data import read_shard_meta
    from carlalite_env.world.routes import RANDOM_ROUTE, RouteSpec

    routes, weathers, missing = [], [], []
    for s in shards:
        meta = read_shard_meta(s)
        route = meta.get("route")
        if route == RANDOM_ROUTE:  # a fresh route: checked by the lanes its meta records (collect.route_spec_record)
            spec = meta.get("route_spec")
            route = None if spec is None else RouteSpec.from_json(spec)
        if route is None:
            missing.append(str(s))
        routes.append(route)
        weathers.append(meta.get("weather"))
    if missing:
        raise TestConditionError(f"{stage}: shards {missing[:4]} record no route (a fresh route: no route_spec); "
                                 f"cannot prove they are train conditions")
    check_training_conditions(stage=stage, routes=routes, weathers=weathers)


class TrainConditionsGuard(gym.Wrapper):
    """Refuses (at reset, before a step is driven) any episode the env puts in a test route, town or weather."""

    def __init__(self, env: gym.Env, *, stage: str):
        super().__init__(env)
        self.stage = stage

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        from carlalite_env import all_routes

        spec = getattr(self.env.unwrapped, "route_spec", None)  # a route outside the benchmark: checked by its lanes
        route = spec if spec is not None and spec.id not in all_routes() else info.get("route")
        check_training_conditions(stage=self.stage, routes=[route], weathers=[info.get("weather")])
        return obs, info
