"""The paper's weathers (its Table 1) and their split; the image augmentation that renders them."""
from __future__ import annotations

WEATHERS = ("ClearNoon", "WetNoon", "HardRainNoon", "ClearSunset", "WetSunset", "SoftRainSunset")
SPLIT_WEATHERS = {
    "train": ("ClearNoon", "WetNoon", "HardRainNoon", "ClearSunset"),
    "eval": ("WetNoon", "ClearSunset"),
    "test": ("WetSunset", "SoftRainSunset"),
}
