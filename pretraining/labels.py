"""Scene classes for supervised pre-training and the k-NN monitor, derived from the simulator's labels.

A class is what a front camera can show: the state of the traffic light ahead, whether the ego car is in a
junction, and whether a vehicle is close ahead. 4 x 2 x 2 = 16 classes::

    class = light_ahead * 4 + in_junction * 2 + (vehicle_ahead_m < 20)

light_ahead: 0 none, 1 green, 2 yellow, 3 red (env ``info["scene"]``). 20 m is about where a car fills a
visible part of a 256x144 frame and where Roach starts slowing for a hazard vehicle (docs/reference.md §3, 18 m).
"""

from __future__ import annotations

from pretraining.pool import PoolRecord

VEHICLE_CLOSE_M = 20.0  # [m]
_LIGHTS = ("no_light", "green", "yellow", "red")
SCENE_CLASSES = tuple(
    f"{light}/{'junction' if j else 'road'}/{'vehicle' if v else 'clear'}" for light in _LIGHTS for j in (0, 1) for v in (0, 1)
)


def scene_class(record: PoolRecord) -> int:
    """Index into SCENE_CLASSES of a pooled frame."""
    return int(record.light_ahead) * 4 + int(bool(record.in_junction)) * 2 + int(record.vehicle_ahead_m < VEHICLE_CLOSE_M)
