"""Closed-loop episode metrics after CARLA Leaderboard 2.0 (LB2.0) and Bench2Drive, and what differs.

Sources (read, not copied): LB2.0's ``leaderboard/utils/statistics_manager.py`` and scenario_runner's
``srunner/scenariomanager/scenarioatomics/atomic_criteria.py`` (leaderboard-2.0 branches), Bench2Drive's
``tools/ability_benchmark.py``.

Driving score. DS = RC x product of penalties, RC in percent of the route's length by route progress.
- Collision with a vehicle 0.6 per event, with the layout 0.65 per event (LB2.0's static collision:
  here, leaving the drivable area). Events are de-duplicated as LB2.0 does (``protocol.CollisionLog``).
- Minimum speed, exactly as LB2.0's ``MinimumSpeedRouteTest`` with ``checkpoints=4``: the route is cut
  into 4 segments of equal route distance; in each, pct = 100 x (sum of ego speeds) / (sum of the mean
  background-traffic speed) over the steps that have background traffic (100 when none), rounded to
  2 decimals. A segment is closed when the ego's progress enters the next one; the segment the route
  ends in counts only if the ego got past 95 % of the route. Each segment with pct < 100 is one
  ``min_speed`` infraction with factor ``0.7 + 0.3 * pct / 100`` (statistics_manager's 'decreases'
  penalty), and the factors multiply: two segments at 93.39 % and 19.75 % give 0.9802 x 0.75925 =
  0.744. Checked against a recorded LB2.0 result: one segment at 42.58 % gives its score_penalty
  0.82774. Background means not scripted: scenario actors (cut-in, hard brake, slow lead, crossing
  stream) are left out, as LB2.0 averages only ``role_name == 'background'`` vehicles.
- Outside route lanes: DS x (1 - share of the distance driven in lanes that are not route lanes).
- Speeding (not an LB2.0 infraction; only our extended DS, ``driving_score_extended``, applies it): 0.8 per
  infraction, LB2.0's stop-sign coefficient.
  Why: a posted speed-limit zone is the only traffic-sign rule this simulator has, the one the
  ``traffic_sign`` routes test, and the stop sign is LB2.0's sign infraction. An infraction is > 10 %
  over the limit sustained for 1 s, at most once per violation and once per speed-limit zone (LB2.0
  counts a stop sign once). The headline ``driving_score`` is LB2.0's: without it, LB2.0's penalties only.
- What this simulator cannot have, so these LB2.0 penalties never occur and our DS never applies them:
  pedestrian collisions (0.5), red lights (0.7), stop signs (0.8), yielding to emergency vehicles
  (0.7), scenario timeouts (0.7). There are no pedestrians, cyclists, traffic lights, stop signs or
  emergency vehicles.

Leaving the drivable area: one rule per event, so no metre is penalised twice. Under ``leaderboard``
an excursion (vehicle centre more than ``highway.off_road_margin`` beyond its lane's edge) is one
``collision_layout`` and the ego is put back on that lane (``protocol.return_to_lane``); the metres
driven on the step that left the road are not added to the outside-route-lanes distance, which only
counts metres driven on lanes that are not route lanes (a wrong exit ramp, the crossing road). LB2.0
also counts off-road metres as outside-route-lanes and then adds the collision: we do not. Under
``train`` an excursion ends the episode (CaRL), with the same single layout collision.

Episode rules (``protocol``): under ``leaderboard`` only route deviation, blocked and timeout end the
route, as in LB2.0, by LB2.0's own limits unless ``route_limits: short`` (``protocol.RouteClock``). They add
no coefficient: RC pays.

Success (Bench2Drive): the route completed with no infraction except minimum speed (speeding counts,
as a stop sign does there), and under 1 m driven outside route lanes (tolerance for lane assignment
at lane joins). Bench2Drive's Traffic_Signs ability passes a route that succeeds, or whose RC passed
the first junction plus 8 route waypoints with no red-light or stop infraction. For our speed-limit
zones the same rule reads: a ``traffic_sign`` route passes when it succeeds, or when the ego's
progress got 8 m past the end of the first reduced speed-limit zone with no speeding infraction
(``DriveEnv.ability_success``). Efficiency = ego speed / surrounding traffic speed x 100
(vehicles within 50 m, heading along the ego). Comfort = share of 20-step windows whose kinematics
stay within Bench2Drive's (nuPlan) comfort bounds.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable
from dataclasses import dataclass, field

import numpy as np

PENALTY_COEFFICIENTS = {"collision_vehicle": 0.6, "collision_layout": 0.65, "speeding": 0.8}
LB20_COEFFICIENTS = {"collision_vehicle": 0.6, "collision_layout": 0.65}  # what LB2.0 itself applies here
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
MIN_SPEED_FLOOR = 0.7  # LB2.0 PENALTY_PERC_DICT[MIN_SPEED_INFRACTION]
MIN_SPEED_SEGMENTS = 4  # LB2.0 route_scenario: MinimumSpeedRouteTest(checkpoints=4)
MIN_SPEED_LAST_SEGMENT = 0.95  # the segment the route ends in counts past this share of the route
OUTSIDE_ROUTE_TOLERANCE = 1.0  # m outside route lanes that still allow success


def min_speed_factor(percentages: Iterable[float]) -> float:
    """LB2.0's penalty for per-segment speed percentages: prod of 0.7 + 0.3 pct/100 over pct < 100."""
    factor = 1.0
    for pct in percentages:
        if pct < 100.0:
            factor *= MIN_SPEED_FLOOR + (1.0 - MIN_SPEED_FLOOR) * pct / 100.0
    return factor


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
class _SpeedSegment:
    """Running sums of one minimum-speed segment (LB2.0 averages over ticks with background traffic)."""

    ego: float = 0.0
    background: float = 0.0
    points: int = 0

    def percentage(self) -> float:
        if self.points == 0 or self.background <= 0:
            return 100.0
        return round(100.0 * self.ego / self.background, 2)


@dataclass
class EpisodeMetrics:
    """Accumulates one episode's measurements step by step; ``summary`` gives the final numbers."""

    route_length: float
    dt: float
    protocol: str = "train"
    progress: float = 0.0  # max route progress reached [m]
    distance: float = 0.0  # path length driven [m]
    outside_route_distance: float = 0.0
    steps: int = 0
    infractions: dict[str, int] = field(
        default_factory=lambda: {
            "collision_vehicle": 0,
            "collision_layout": 0,
            "speeding": 0,
            "route_deviation": 0,
            "blocked": 0,
            "timeout": 0,
        }
    )
    speeds: list[float] = field(default_factory=list)
    headings: list[float] = field(default_factory=list)
    speed_ratios: list[float] = field(default_factory=list)
    min_speed_segments: list[float] = field(default_factory=list)  # pct of each closed segment
    _segment_index: int = 0
    _segment: _SpeedSegment = field(default_factory=_SpeedSegment)
    _speeding_for: float = 0.0
    _speeding_counted: bool = False
    _speeding_zones: set = field(default_factory=set)

    def record_step(
        self,
        speed: float,
        heading: float,
        distance: float,
        on_route: bool,
        speed_limit: float,
        traffic_speed: float | None,
        background_speed: float | None = None,
        off_road: bool = False,
        speed_zone: Hashable | None = None,
    ) -> None:
        """One policy step, after ``progress`` was updated. ``traffic_speed``: nearby traffic (efficiency);
        ``background_speed``: mean speed of all background traffic (minimum speed, as LB2.0)."""
        self.steps += 1
        self.speeds.append(float(speed))
        self.headings.append(float(heading))
        self.distance += distance
        if not on_route and not off_road:  # off-road metres pay the layout collision, not this
            self.outside_route_distance += distance
        if traffic_speed is not None and traffic_speed > 1.0:
            self.speed_ratios.append(speed / traffic_speed)
        self._record_min_speed(speed, background_speed)
        self._record_speeding(speed, speed_limit, speed_zone)

    def _record_min_speed(self, speed: float, background_speed: float | None) -> None:
        segment = min(int(self.progress / (self.route_length / MIN_SPEED_SEGMENTS)), MIN_SPEED_SEGMENTS - 1)
        while self._segment_index < segment:  # entering a new segment closes the one before
            self.min_speed_segments.append(self._segment.percentage())
            self._segment = _SpeedSegment()
            self._segment_index += 1
        if background_speed is not None:
            self._segment.ego += float(speed)
            self._segment.background += float(background_speed)
            self._segment.points += 1

    def _record_speeding(self, speed: float, speed_limit: float, zone: Hashable | None) -> None:
        # One infraction per sustained violation (re-armed once back under the limit), one per zone.
        if speed > SPEEDING_TOLERANCE * speed_limit:
            self._speeding_for += self.dt
            fresh_zone = zone is None or zone not in self._speeding_zones
            if self._speeding_for >= SPEEDING_MIN_DURATION and not self._speeding_counted and fresh_zone:
                self.infractions["speeding"] += 1
                self._speeding_counted = True
                if zone is not None:
                    self._speeding_zones.add(zone)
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

    def speed_segments(self) -> list[float]:
        """Percentages of the segments that count now: the closed ones, and the open one past 95 %."""
        segments = list(self.min_speed_segments)
        if self.progress / self.route_length > MIN_SPEED_LAST_SEGMENT:
            segments.append(self._segment.percentage())
        return segments

    def min_speed_factor(self) -> float:
        return min_speed_factor(self.speed_segments())

    def outside_route_factor(self) -> float:
        if self.distance <= 0:
            return 1.0
        return 1.0 - float(np.clip(self.outside_route_distance / self.distance, 0.0, 1.0))

    def penalty_product(self, coefficients: dict[str, float] = PENALTY_COEFFICIENTS) -> float:
        product = 1.0
        for name, coefficient in coefficients.items():
            product *= coefficient ** self.infractions[name]
        return product * self.min_speed_factor() * self.outside_route_factor()

    def comfort(self) -> float:
        """Share (percent) of complete 20-step windows with no comfort violation."""
        bad = comfort_violations(np.array(self.speeds), np.array(self.headings), self.dt)
        windows = len(bad) // COMFORT_WINDOW
        if windows == 0:
            return 100.0 if not bad.any() else 0.0
        ok = [not bad[i * COMFORT_WINDOW : (i + 1) * COMFORT_WINDOW].any() for i in range(windows)]
        return 100.0 * float(np.mean(ok))

    def summary(self, termination: str) -> dict:
        segments = self.speed_segments()
        infractions = dict(self.infractions)
        infractions["min_speed"] = sum(pct < 100.0 for pct in segments)
        # Bench2Drive: every infraction but minimum speed fails the route (min_speed is not in self.infractions).
        infraction_free = (
            all(count == 0 for count in self.infractions.values())
            and self.outside_route_distance < OUTSIDE_ROUTE_TOLERANCE
        )
        return {
            "protocol": self.protocol,
            "route_completion": self.route_completion,
            "driving_score": self.route_completion * self.penalty_product(LB20_COEFFICIENTS),
            "driving_score_extended": self.route_completion * self.penalty_product(),
            "success": bool(self.completed and infraction_free),
            "infractions": infractions,
            "min_speed_factor": min_speed_factor(segments),
            "min_speed_segments": segments,
            "outside_route_factor": self.outside_route_factor(),
            "efficiency": 100.0 * float(np.mean(self.speed_ratios)) if self.speed_ratios else 100.0,
            "comfort": self.comfort(),
            "distance": self.distance,
            "steps": self.steps,
            "duration_s": self.steps * self.dt,
            "termination": termination,
        }
