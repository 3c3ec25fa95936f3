"""CARLA Leaderboard 1.0 scoring (leaderboard-1.0: statistics_manager.py, route_scenario.py; docs/reference.md §2).

- Route completion RC: % of the route's distance completed (the paper calls its mean "distance completion").
- Success: the route fully completed (RC = 100); the share of successes is the paper's "route completion".
- Infraction penalty P = product over infractions of their coefficient, times (1 - off-lane % / 100).
- Driving score DS = RC x P.
Route deviation (> 30 m), blocked (< 0.1 m/s for 180 s) and timeout (0.8 s/m x length + 5 s) end a route and
carry no coefficient: RC simply stays partial.
"""
from __future__ import annotations


PENALTY = {  # Leaderboard 1.0 coefficients
    "collisions_pedestrian": 0.50,
    "collisions_vehicle": 0.60,
    "collisions_layout": 0.65,
    "red_light": 0.70,
    "stop_infraction": 0.80,
}
INFRACTIONS = tuple(PENALTY) + ("outside_route_lanes", "route_dev", "vehicle_blocked", "route_timeout")
ROUTE_DEVIATION_M = 30.0  # [m]
BLOCKED_SPEED = 0.1  # [m/s]
BLOCKED_S = 180.0  # [s]
TIMEOUT_S_PER_M = 0.8  # [s/m]
TIMEOUT_EXTRA_S = 5.0  # [s]


class LeaderboardStatistics:
    """Accumulates one route's infractions and progress; `metrics()` gives the Leaderboard numbers so far."""

    def __init__(self, route_length_m: float):
        self.route_length = float(route_length_m)
        self.counts = {k: 0 for k in INFRACTIONS}
        self.off_lane_m = 0.0
        self.progress_m = 0.0
        self.distance_m = 0.0
        self.events: list[dict] = []
        self.completed = False

    def add(self, kind: str, time_s: float, **detail):
        if kind not in self.counts:
            raise ValueError(f"unknown infraction {kind!r}; valid: {INFRACTIONS}")
        self.counts[kind] += 1
        self.events.append({"type": kind, "time_s": round(time_s, 2), **detail})

    @property
    def route_completion(self) -> float:
        """[%] of the route distance completed."""
        return 100.0 if self.completed else min(max(100.0 * self.progress_m / self.route_length, 0.0), 100.0)

    @property
    def off_lane_pct(self) -> float:
        return min(max(100.0 * float(self.off_lane_m) / self.route_length, 0.0), 100.0)

    @property
    def infraction_penalty(self) -> float:
        p = 1.0
        for k, coef in PENALTY.items():
            p *= coef ** self.counts[k]
        return p * (1.0 - self.off_lane_pct / 100.0)

    def metrics(self) -> dict:
        rc = self.route_completion
        p = self.infraction_penalty
        km = max(self.distance_m / 1000.0, 1e-9)
        return {
            "route_completion": rc,
            "success": bool(self.completed),
            "driving_score": rc * p,
            "infraction_penalty": p,
            "infractions": dict(self.counts),
            "infractions_per_km": {k: v / km for k, v in self.counts.items()} if self.distance_m > 0 else
            {k: 0.0 for k in self.counts},
            "off_lane_pct": self.off_lane_pct,
            "distance_m": self.distance_m,
            "route_length_m": self.route_length,
        }
