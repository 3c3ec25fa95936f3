"""The no-test-leakage guarantee of the agent's training (the paper's claim is generalisation to NEW towns and
weathers, so no frame of a test town, a test route or a non-train weather may reach its training data).

Training conditions are read from the env's own data: the train split's routes (``carlalite_env.list_routes
("train")``: Town01, Town03, Town04's train routes, Town06) and weathers (``SPLIT_WEATHERS["train"]``: ClearNoon,
WetNoon, HardRainNoon, ClearSunset). Every training stage checks before it works:

    check_training_conditions(stage=..., routes=..., weathers=..., split=...)  before driving (demos, DAgger)
    check_training_shards(shards, stage=...)                                  before caching features or fitting
    TrainConditionsGuard(env, stage=...)                                      at every reset of a collection env

Each raises ``TestConditionError`` (a ValueError) naming the offending routes/towns/weathers and the valid ones.
"""
from __future__ import annotations

import json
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
    """Raise TestConditionError unless ``split`` is "train", every route is a train route and every weather a
    train weather (None: the env draws one of its split's, i.e. a train weather)."""
    if split != "train":
        raise TestConditionError(f"{stage}: split={split!r}; training stages only drive split='train' "
                                 f"(the 'eval' and 'test' splits are for evaluation)")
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
    routes, weathers = [], []
    for s in shards:
        meta = json.loads((Path(s) / "meta.json").read_text())
        routes.append(meta.get("route"))
        weathers.append(meta.get("weather"))
    missing = [str(s) for s, r in zip(shards, routes) if r is None]
    if missing:
        raise TestConditionError(f"{stage}: shards {missing[:4]} record no route; cannot prove they are train conditions")
    check_training_conditions(stage=stage, routes=routes, weathers=weathers)


class TrainConditionsGuard(gym.Wrapper):
    """Refuses (at reset, before a step is driven) any episode the env puts in a test route, town or weather."""

    def __init__(self, env: gym.Env, *, stage: str):
        super().__init__(env)
        self.stage = stage

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        check_training_conditions(stage=self.stage, routes=[info.get("route")], weathers=[info.get("weather")])
        return obs, info
