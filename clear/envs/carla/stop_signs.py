"""Running a stop sign on CARLA, by scenario_runner's ``RunningStopTest`` rule (written from its
description, none of its code; no real server has checked it).

A stop sign affects the ego when the sign is within ``PROXIMITY`` of it and the ego's location, or one of
the ``LOOKAHEAD_STEPS`` lane waypoints ``WAYPOINT_STEP`` apart ahead of it, lies in the sign's trigger
volume (an axis-aligned box of the volume's extent around its world centre, as the rule has it). A sign
becomes the target only while the ego heads its lane's way. Then, until the ego leaves the target's
influence: it has stopped once its speed fell below ``SPEED_THRESHOLD``, and it has entered the sign's
area once its location was in the box of the trigger extent around the sign's own location. Leaving the
influence having entered but never stopped is one ``stop_sign`` infraction (LB2.0's coefficient 0.8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from clear.envs.carla.red_lights import rotate

PROXIMITY = 50.0  # [m] signs farther from the ego are skipped (RunningStopTest.PROXIMITY_THRESHOLD)
SPEED_THRESHOLD = 0.1  # [m/s] below this the ego has stopped
WAYPOINT_STEP = 1.0  # [m] between the lane waypoints ahead that are tested
LOOKAHEAD_STEPS = 20


def inside_box(point: tuple[float, float], centre: tuple[float, float], extent: Any) -> bool:
    """Strictly inside the axis-aligned box of half sizes ``extent.x`` / ``extent.y`` around ``centre``."""
    return abs(point[0] - centre[0]) < extent.x and abs(point[1] - centre[1]) < extent.y


@dataclass(frozen=True)
class StopSign:
    """One stop sign, read once (signs do not move): where it stands and its trigger volume in the world."""

    actor: Any
    location: tuple[float, float]  # the sign's own location: the ego "entered" its area around here
    centre: tuple[float, float]  # its trigger volume's centre: the sign "affects" the ego around here
    extent: Any  # the trigger volume's half sizes (x, y)

    @classmethod
    def of(cls, actor: Any) -> StopSign:
        base = actor.get_transform()
        volume = actor.trigger_volume
        dx, dy = rotate(volume.location.x, volume.location.y, base.rotation.yaw)
        where = (base.location.x, base.location.y)
        return cls(actor, where, (where[0] + dx, where[1] + dy), volume.extent)


class StopSignCriterion:
    """Counts the ego's stop-sign runs, one tick at a time (``update``)."""

    def __init__(self, world: Any, world_map: Any):
        self.map = world_map
        self.signs = [StopSign.of(actor) for actor in world.get_actors().filter("*traffic.stop*")]
        self.target: StopSign | None = None
        self.stopped = False
        self.entered = False

    def _lane_points(self, ego_xy: tuple[float, float], ego_location: Any) -> list[tuple[float, float]]:
        """The ego's location and the LOOKAHEAD_STEPS lane waypoints ahead of it: where a sign is tested."""
        points = [ego_xy]
        waypoint = self.map.get_waypoint(ego_location)
        for _ in range(LOOKAHEAD_STEPS):
            ahead = waypoint.next(WAYPOINT_STEP) if waypoint is not None else []
            if not ahead:
                break
            waypoint = ahead[0]
            points.append((waypoint.transform.location.x, waypoint.transform.location.y))
        return points

    def _affecting(self, signs: list[StopSign], ego_xy: tuple[float, float], ego_location: Any) -> StopSign | None:
        """The first of ``signs`` that affects the ego (the lane points are walked once, for all of them)."""
        near = [s for s in signs if math.hypot(s.location[0] - ego_xy[0], s.location[1] - ego_xy[1]) <= PROXIMITY]
        if not near:
            return None
        points = self._lane_points(ego_xy, ego_location)
        return next((s for s in near if any(inside_box(p, s.centre, s.extent) for p in points)), None)

    def update(self, ego: Any) -> bool:
        """True if the ego ran a stop sign this tick."""
        if not self.signs:
            return False
        transform = ego.get_transform()
        location = transform.location
        xy = (location.x, location.y)
        if self.target is None:
            lane = self.map.get_waypoint(location)
            if lane is None:
                return False
            heading, lane_way = rotate(1.0, 0.0, transform.rotation.yaw), rotate(1.0, 0.0, lane.transform.rotation.yaw)
            if heading[0] * lane_way[0] + heading[1] * lane_way[1] > 0:  # signs of the other way do not apply
                self.target = self._affecting(self.signs, xy, location)
            return False
        velocity = ego.get_velocity()
        if math.sqrt(velocity.x**2 + velocity.y**2 + velocity.z**2) < SPEED_THRESHOLD:
            self.stopped = True
        if inside_box(xy, self.target.location, self.target.extent):
            self.entered = True
        if self._affecting([self.target], xy, location) is not None:
            return False
        ran = self.entered and not self.stopped
        self.target, self.stopped, self.entered = None, False, False
        return ran
