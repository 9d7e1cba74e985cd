"""Closed-loop episode metrics: route completion, infractions, driving score, success, efficiency, comfort.

Driving score follows CARLA Leaderboard 2.0: DS = RC x product of infraction penalties. Collisions with
vehicles cost 0.6 each; leaving the road is a collision with the layout (0.65, as a static collision);
speeding through a posted speed-limit zone is this simulator's traffic-sign infraction (0.8, the stop-sign
coefficient; Bench2Drive's Traffic Sign ability); the minimum-speed and outside-route-lanes infractions
are percentage penalties. Success (Bench2Drive) = the route completed with no infraction except
minimum speed. Efficiency = ego speed / surrounding traffic speed x 100. Comfort = share of 20-step
windows whose kinematics stay within Bench2Drive's (nuPlan) comfort bounds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PENALTY_COEFFICIENTS = {"collision_vehicle": 0.6, "collision_layout": 0.65, "speeding": 0.8}
# Infractions that end the route without a coefficient of their own (RC already pays for them).
ROUTE_ENDING = ("route_deviation", "blocked", "timeout")
# Bench2Drive comfort bounds (from nuPlan).
COMFORT_BOUNDS = {
    "lon_accel": (-4.05, 2.40),
    "lat_accel": (-4.89, 4.89),
    "yaw_rate": (-0.95, 0.95),
    "yaw_accel": (-1.93, 1.93),
    "lon_jerk": (-4.13, 4.13),
    "jerk_magnitude": (0.0, 8.37),
}
COMFORT_WINDOW = 20
SPEEDING_TOLERANCE = 1.1  # a speeding infraction needs > 10 % over the limit ...
SPEEDING_MIN_DURATION = 1.0  # ... sustained this many seconds
MIN_SPEED_FLOOR = 0.7  # percentage penalty: 0.7 + 0.3 * min(1, ego speed / traffic speed)


def comfort_violations(speeds: np.ndarray, headings: np.ndarray, dt: float) -> np.ndarray:
    """Per-step boolean: does the kinematics at this step break any comfort bound?"""
    n = len(speeds)
    if n < 4:
        return np.zeros(n, dtype=bool)
    yaw = np.unwrap(headings)
    lon_accel = np.gradient(speeds, dt)
    yaw_rate = np.gradient(yaw, dt)
    yaw_accel = np.gradient(yaw_rate, dt)
    lat_accel = speeds * yaw_rate
    lon_jerk = np.gradient(lon_accel, dt)
    lat_jerk = np.gradient(lat_accel, dt)
    values = {
        "lon_accel": lon_accel,
        "lat_accel": lat_accel,
        "yaw_rate": yaw_rate,
        "yaw_accel": yaw_accel,
        "lon_jerk": lon_jerk,
        "jerk_magnitude": np.hypot(lon_jerk, lat_jerk),
    }
    bad = np.zeros(n, dtype=bool)
    for name, (lo, hi) in COMFORT_BOUNDS.items():
        bad |= (values[name] < lo) | (values[name] > hi)
    return bad


@dataclass
class EpisodeMetrics:
    """Accumulates one episode's measurements step by step; ``summary`` gives the final numbers."""

    route_length: float
    dt: float
    progress: float = 0.0  # max route progress reached [m]
    distance: float = 0.0  # path length driven [m]
    outside_route_distance: float = 0.0
    steps: int = 0
    infractions: dict[str, int] = field(default_factory=lambda: {
        "collision_vehicle": 0, "collision_layout": 0, "speeding": 0,
        "route_deviation": 0, "blocked": 0, "timeout": 0,
    })
    speeds: list[float] = field(default_factory=list)
    headings: list[float] = field(default_factory=list)
    speed_ratios: list[float] = field(default_factory=list)
    _speeding_for: float = 0.0
    _speeding_counted: bool = False

    def record_step(self, speed: float, heading: float, distance: float, on_route: bool,
                    speed_limit: float, traffic_speed: float | None) -> None:
        self.steps += 1
        self.speeds.append(float(speed))
        self.headings.append(float(heading))
        self.distance += distance
        if not on_route:
            self.outside_route_distance += distance
        if traffic_speed is not None and traffic_speed > 1.0:
            self.speed_ratios.append(speed / traffic_speed)
        # Speeding: one infraction per sustained violation (re-armed once back under the limit).
        if speed > SPEEDING_TOLERANCE * speed_limit:
            self._speeding_for += self.dt
            if self._speeding_for >= SPEEDING_MIN_DURATION and not self._speeding_counted:
                self.infractions["speeding"] += 1
                self._speeding_counted = True
        else:
            self._speeding_for = 0.0
            self._speeding_counted = False

    def add_infraction(self, name: str) -> None:
        if name not in self.infractions:
            raise KeyError(f"unknown infraction {name!r}")
        self.infractions[name] += 1

    @property
    def route_completion(self) -> float:
        """RC in percent."""
        return 100.0 * float(np.clip(self.progress / self.route_length, 0.0, 1.0))

    @property
    def completed(self) -> bool:
        return self.progress >= self.route_length - 0.5

    def min_speed_factor(self) -> float:
        if not self.speed_ratios:
            return 1.0
        return MIN_SPEED_FLOOR + (1 - MIN_SPEED_FLOOR) * min(1.0, float(np.mean(self.speed_ratios)))

    def outside_route_factor(self) -> float:
        if self.distance <= 0:
            return 1.0
        return 1.0 - float(np.clip(self.outside_route_distance / self.distance, 0.0, 1.0))

    def penalty_product(self) -> float:
        product = 1.0
        for name, coefficient in PENALTY_COEFFICIENTS.items():
            product *= coefficient ** self.infractions[name]
        return product * self.min_speed_factor() * self.outside_route_factor()

    def comfort(self) -> float:
        """Share (percent) of complete 20-step windows with no comfort violation."""
        bad = comfort_violations(np.array(self.speeds), np.array(self.headings), self.dt)
        windows = len(bad) // COMFORT_WINDOW
        if windows == 0:
            return 100.0 if not bad.any() else 0.0
        ok = [not bad[i * COMFORT_WINDOW:(i + 1) * COMFORT_WINDOW].any() for i in range(windows)]
        return 100.0 * float(np.mean(ok))

    def summary(self, termination: str) -> dict:
        infraction_free = all(self.infractions[k] == 0 for k in self.infractions) and self.outside_route_distance < 1.0
        return {
            "route_completion": self.route_completion,
            "driving_score": self.route_completion * self.penalty_product(),
            "success": bool(self.completed and infraction_free),
            "infractions": dict(self.infractions),
            "min_speed_factor": self.min_speed_factor(),
            "outside_route_factor": self.outside_route_factor(),
            "efficiency": 100.0 * float(np.mean(self.speed_ratios)) if self.speed_ratios else 100.0,
            "comfort": self.comfort(),
            "distance": self.distance,
            "steps": self.steps,
            "duration_s": self.steps * self.dt,
            "termination": termination,
        }
