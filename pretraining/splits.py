"""Which towns and weathers pre-training may see (docs/reference.md §1).

The paper's claim is generalisation to *new* towns and weathers, so no frame of a test town (Town02, Town05,
Town04's test routes) or a test weather may reach a pre-training pool. The pool checks every frame it
appends (pretraining/pool.py) and the collector refuses test conditions before it drives.
"""

from __future__ import annotations

TRAIN_TOWNS = ("Town01", "Town03", "Town04", "Town06")  # Town04 only on its train routes
TEST_ONLY_TOWNS = ("Town02", "Town05")
TRAIN_WEATHERS = ("ClearNoon", "WetNoon", "HardRainNoon", "ClearSunset")
TEST_WEATHERS = ("WetSunset", "SoftRainSunset")


class HeldOutConditionError(ValueError):
    """Raised when a test town, a test route or a non-train weather would enter pre-training."""


def check_train_condition(*, town: str, weather: str, split: str = "train") -> None:
    """Raise HeldOutConditionError unless (town, weather, split) is a training condition.

    ``split`` is the env split the frame was driven in: Town04 has train and test routes, and only the env
    knows which route is which, so a frame must come from split="train" (the env's train routes).
    """
    if split != "train":
        raise HeldOutConditionError(f"split={split!r}: pre-training only uses split='train' (train routes)")
    if town not in TRAIN_TOWNS:
        raise HeldOutConditionError(f"town={town!r} is not a training town; choose from {list(TRAIN_TOWNS)}")
    if weather not in TRAIN_WEATHERS:
        raise HeldOutConditionError(f"weather={weather!r} is not a training weather; choose from {list(TRAIN_WEATHERS)}")
