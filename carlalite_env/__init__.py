"""LeaderboardLite: CARLA's offline Leaderboard, lite, on highway-env.

    import gymnasium as gym, carlalite_env
    env = gym.make("LeaderboardLite-v0", split="train", traffic="busy")
"""
from gymnasium.envs.registration import register, registry

from .config import DEFAULT_CONFIG, MEASUREMENT_FIELDS, OBS_KEYS, SPLITS, TRAFFIC
from .sensors.weather import SPLIT_WEATHERS, WEATHERS
from .world.routes import COMMAND_NAMES, all_routes, routes_of_split
from .world.town import TOWN_NAMES, load_town

ENV_IDS = ("LeaderboardLite-v0",)
__all__ = ["COMMAND_NAMES", "DEFAULT_CONFIG", "ENV_IDS", "MEASUREMENT_FIELDS", "OBS_KEYS", "SPLITS", "SPLIT_WEATHERS",
           "TOWN_NAMES", "TRAFFIC", "WEATHERS", "all_routes", "list_routes", "list_towns", "list_weathers", "load_town",
           "routes_of_split"]


def list_routes(split: str = "train", town: str | None = None) -> list[str]:
    """Route ids of a split (eval re-uses the train routes), optionally of one town."""
    return [r.id for r in routes_of_split(split, town)]


def list_towns(split: str | None = None) -> list[str]:
    if split is None:
        return list(TOWN_NAMES)
    return sorted({r.town for r in routes_of_split(split)})


def list_weathers(split: str = "train") -> list[str]:
    if split not in SPLIT_WEATHERS:
        raise ValueError(f"unknown split {split!r}; valid: {SPLITS}")
    return list(SPLIT_WEATHERS[split])


# one idempotent registration block for every id
if "LeaderboardLite-v0" not in registry:
    register(id="LeaderboardLite-v0", entry_point="carlalite_env.env:LeaderboardLiteEnv",
             disable_env_checker=False)
