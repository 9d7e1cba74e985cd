"""Episode rules by protocol: CaRL's training rules or CARLA Leaderboard 2.0's evaluation rules.

``train`` (CaRL): a collision with a vehicle or leaving the drivable area ends the episode.

``leaderboard`` (LB2.0, ``route_scenario.py`` of the leaderboard-2.0 branch): only route deviation,
blocked and timeout end the route; everything else is a penalty and the ego drives on.

- Collisions are counted as LB2.0's ``CollisionTest`` (scenario_runner leaderboard-2.0,
  ``atomic_criteria.py``) counts them: a contact is a new event unless it is with the same vehicle as
  the last counted one less than 5 s after it, or less than 5 m from where the ego was at the last
  counted one (a pile-up is one event), and a contact while the ego stands (< 0.1 m/s) is not the
  ego's fault. highway-env has no contact physics, so every vehicle the ego touches is removed from
  the road (the separation CARLA's physics would make) and the ego leaves the contact at the struck
  vehicle's speed along its heading (an inelastic hit: into a parked car it stops). Removal ends a
  contact at once, so the same-vehicle rule only matters within the frame that finds it.
- Leaving the drivable area: one layout collision per excursion, then the ego is put back on the
  centre of the lane it left, at rest, as after hitting a barrier (see ``metrics`` for why no metre
  is penalised twice).

When an unfinished route ends (``route_limits``, read under ``leaderboard``; ``train`` always uses
the short ones): ``lb20`` uses LB2.0's own limits (``route_scenario.py``): ``InRouteTest`` ends the
route 30 m off it, ``ActorBlockedTest`` after 180 s below 0.1 m/s, ``RouteTimeoutBehavior`` when the
time exceeds 300 s plus, for each metre of route progress, the time to drive it at 10 % of the local
speed limit. ``short`` uses the env's own, much tighter ones (``highway.route_deviation_distance``,
``blocked_timeout_s`` without route progress, the route's fixed time limit): cheaper episodes, kept
so that a verdict can be read under both rule sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from clear.envs.metrics import EpisodeMetrics

PROTOCOLS = ("train", "leaderboard")
ROUTE_LIMITS = ("lb20", "short")
LB20_ROUTE_DEVIATION = 30.0  # m: InRouteTest(offroad_max=30)
LB20_BLOCKED_SPEED = 0.1  # m/s: ActorBlockedTest(min_speed=0.1) ...
LB20_BLOCKED_TIME = 180.0  # s: ... (max_time=180)
LB20_MIN_TIMEOUT = 300.0  # s: RouteTimeoutBehavior.MIN_TIMEOUT
LB20_TIMEOUT_SPEED_SHARE = 0.1  # RouteTimeoutBehavior.TIMEOUT_ROUTE_PERC / 100
COLLISION_RADIUS = 5.0  # m: LB2.0 CollisionTest.COLLISION_RADIUS
COLLISION_MEMORY = 5.0  # s: LB2.0 CollisionTest.MAX_ID_TIME
STANDING_SPEED = 0.1  # m/s: LB2.0 CollisionTest.EPSILON, below it a contact is not the ego's fault
CONTACT_SLACK = 1.0  # m: a vehicle flagged crashed this close to the ego is its contact partner


@dataclass
class CollisionLog:
    """LB2.0's collision de-duplication for one route: which contacts are new collision events."""

    last_other: Vehicle | None = None
    last_time: float = 0.0
    last_location: np.ndarray | None = None

    def tick(self, time: float, location: np.ndarray) -> None:
        """Forget the last event's place once the ego is 5 m away, its vehicle after 5 s (per frame)."""
        if self.last_location is not None and np.linalg.norm(location - self.last_location) > COLLISION_RADIUS:
            self.last_location = None
        if self.last_other is not None and time - self.last_time > COLLISION_MEMORY:
            self.last_other = None

    def register(self, other: Vehicle, time: float, location: np.ndarray, ego_speed: float) -> bool:
        """Is this contact a new collision event? (True means: count it.)"""
        if other is self.last_other:
            return False
        if self.last_location is not None and np.linalg.norm(location - self.last_location) <= COLLISION_RADIUS:
            return False
        if ego_speed < STANDING_SPEED:
            return False
        self.last_other, self.last_time, self.last_location = other, time, np.array(location, dtype=float)
        return True


def contact_partners(road: Road, ego: Vehicle, dt: float) -> list[Vehicle]:
    """The vehicles the ego is in contact with after a frame (highway-env flags a crash, not with whom)."""
    partners = []
    for other in road.vehicles:
        if other is ego:
            continue
        near = np.linalg.norm(other.position - ego.position) <= (ego.diagonal + other.diagonal) / 2 + CONTACT_SLACK
        if not near:
            continue
        intersecting, will_intersect, _ = utils.are_polygons_intersecting(
            ego.polygon(), other.polygon(), ego.velocity * dt, other.velocity * dt
        )
        # highway-env marks both vehicles crashed one frame after a predicted intersection, by which
        # time its impact push may have separated them: a crashed neighbour is the partner too.
        if intersecting or will_intersect or other.crashed:
            partners.append(other)
    return partners


def resolve_contacts(road: Road, ego: Vehicle, log: CollisionLog, time: float, dt: float) -> int:
    """Leaderboard: count the ego's new collision events, separate it from what it hit; returns the count."""
    counted = 0
    ego_speed = float(ego.speed)
    speed_after = ego_speed
    for other in contact_partners(road, ego, dt):
        if log.register(other, time, ego.position, ego_speed):
            counted += 1
        along = float(other.speed * np.cos(other.heading - ego.heading))
        speed_after = min(speed_after, max(along, 0.0))
        road.vehicles.remove(other)
    ego.crashed = False  # a crashed highway-env vehicle brakes to a stop for good: the ego drives on
    ego.impact = None
    ego.speed = speed_after
    return counted


def return_to_lane(ego: Vehicle, lane: AbstractLane) -> None:
    """Leaderboard: after an excursion off the road, the ego stands on the centre of the lane it left."""
    s, _ = lane.local_coordinates(ego.position)
    s = float(np.clip(s, 0.0, lane.length))
    ego.position = np.array(lane.position(s, 0.0), dtype=float)
    ego.heading = float(lane.heading_at(s))
    ego.speed = 0.0
    ego.crashed = False
    ego.impact = None
    ego.on_state_update()


def contact_events(
    protocol: str, metrics: EpisodeMetrics, ego: Vehicle, lane: AbstractLane, off_road: bool, collisions: int
) -> tuple[str | None, bool]:
    """Record this step's collisions and excursion by protocol: (termination or None, penalty P due?).

    ``collisions``: the events ``resolve_contacts`` counted during the step's frames (leaderboard only).
    """
    if protocol == "leaderboard":
        for _ in range(collisions):
            metrics.add_infraction("collision_vehicle")
        if off_road:  # one layout collision per excursion; back on the lane, the route goes on
            metrics.add_infraction("collision_layout")
            return_to_lane(ego, lane)
        return None, collisions > 0 or off_road
    if ego.crashed:
        metrics.add_infraction("collision_vehicle")
        return "collision", True
    if off_road:
        metrics.add_infraction("collision_layout")
        return "off_road", True
    return None, False


class RouteClock:
    """One route's limits under a rule set: how far off the route ends it, how long it has been blocked,
    and its time limit so far (LB2.0's grows with progress)."""

    def __init__(self, lb20: bool, deviation_m: float, blocked_s: float, time_limit_s: float):
        self.lb20 = lb20
        self.deviation_m = LB20_ROUTE_DEVIATION if lb20 else deviation_m
        self.blocked_s = LB20_BLOCKED_TIME if lb20 else blocked_s
        self.time_limit = LB20_MIN_TIMEOUT if lb20 else time_limit_s
        self._valid_since = 0.0  # when the ego last moved (lb20) or last gained route progress (short)

    @classmethod
    def for_route(
        cls, protocol: str, route_limits: str, deviation_m: float, blocked_s: float, time_limit_s: float
    ) -> RouteClock:
        return cls(protocol == "leaderboard" and route_limits == "lb20", deviation_m, blocked_s, time_limit_s)

    def tick(self, time: float, gained_progress_m: float, speed: float, speed_limit: float) -> None:
        """After a step at ``time``: ``gained_progress_m`` the route progress it added (0 when none counted)."""
        if self.lb20:
            # RouteTimeoutBehavior: each metre advanced buys the time to drive it at 10 % of the limit.
            if gained_progress_m > 0:
                self.time_limit += gained_progress_m / (LB20_TIMEOUT_SPEED_SHARE * max(speed_limit, 1e-6))
            if speed >= LB20_BLOCKED_SPEED:
                self._valid_since = time
        elif gained_progress_m > 0:
            self._valid_since = time

    def stalled_s(self, time: float) -> float:
        return time - self._valid_since


def route_end(metrics: EpisodeMetrics, deviated: bool, clock: RouteClock, time: float) -> tuple[str | None, bool]:
    """The route-ending rules of every protocol and backend, in order: a route deviation, completion,
    blocked (longer than ``clock.blocked_s``), then the time limit, the one truncation.

    Records the infraction that ends the route; returns (termination or None, truncated).
    """
    if deviated:
        metrics.add_infraction("route_deviation")
        return "route_deviation", False
    if metrics.completed:
        return "route_completed", False
    if clock.stalled_s(time) > clock.blocked_s:
        metrics.add_infraction("blocked")
        return "blocked", False
    if time >= clock.time_limit:
        metrics.add_infraction("timeout")
        return "timeout", True
    return None, False
