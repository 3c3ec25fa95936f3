"""The no-test-leakage checks (agents/cilrs/conditions.py) apply to routes from a user's route file too."""
from pathlib import Path

import gymnasium as gym
import pytest

from agents.cilrs.conditions import TestConditionError, TrainConditionsGuard, check_training_conditions
from carlalite_env.world.route_file import load_route_file

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "routes" / "my_routes.json"


def test_a_test_town_user_route_is_refused_by_a_training_stage_and_a_train_one_passes():
    specs = load_route_file(EXAMPLE)
    with pytest.raises(TestConditionError, match=r"dagger: Town02-held-out \(its split is 'test'\): not to be trained on"):
        check_training_conditions(stage="dagger", routes=[specs["Town01-left-right"], specs["Town02-held-out"]])
    check_training_conditions(stage="dagger", routes=[specs["Town01-left-right"], "Town01-train-00"])


def test_the_guard_checks_a_user_route_by_what_it_drives():
    def guarded(split):
        return TrainConditionsGuard(gym.make("LeaderboardLite-v0", split=split, obs_keys=["speed"],
                                             routes_file=str(EXAMPLE)), stage="collect")

    _, info = guarded("train").reset(seed=0, options={"route": "Town01-left-right"})  # train-tagged, in Town01
    assert info["route"] == "Town01-left-right"
    with pytest.raises(TestConditionError, match=r"collect: Town02-held-out \(its split is 'test'\): not to be trained on"):
        guarded("test").reset(seed=0, options={"route": "Town02-held-out"})
