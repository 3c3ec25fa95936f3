"""Traffic-light phases: at each signalised junction one group of opposite approaches is green at a time."""
from __future__ import annotations

import numpy as np

from .town import Town

GREEN, YELLOW, RED = 0, 1, 2
GREEN_S, YELLOW_S, ALL_RED_S = 12.0, 3.0, 2.0  # [s] per group of approaches


class TrafficLights:
    def __init__(self, town: Town):
        self.town = town
        self.period = GREEN_S + YELLOW_S + ALL_RED_S
        self.cycle = town.n_groups * self.period  # [s] per signalised node
        self.state = np.full(len(town.light_lanes), RED, np.int64)

    def reset(self, rng: np.random.Generator):
        self.offset = rng.uniform(0, 1, len(self.town.signal_nodes)) * self.cycle  # junctions out of phase
        self.update(0.0)

    def update(self, time_s: float):
        t = self.town
        if not len(t.light_lanes):
            return self.state
        tn = (time_s + self.offset[t.light_node]) % self.cycle[t.light_node]
        u = tn - t.light_group * self.period
        self.state = np.where((u >= 0) & (u < GREEN_S), GREEN,
                              np.where((u >= GREEN_S) & (u < GREEN_S + YELLOW_S), YELLOW, RED))
        return self.state

    def lane_state(self, lane: int) -> int:
        """State of the light on a lane; -1 where there is none."""
        k = self.town.light_of_lane[lane]
        return int(self.state[k]) if k >= 0 else -1
