"""Running a red light on CARLA, by the Leaderboard's rule (its ``RunningRedLightTest``).

Why the Leaderboard's rule and not ``vehicle.is_at_traffic_light()``: that flag says the ego is inside a
light's trigger volume, not that it crossed the stop line on red, and the driving score must count what
the Leaderboard counts. The rule (scenario_runner's ``atomic_criteria.RunningRedLightTest``; written here
from its description, none of its code):

* Once per episode, for every traffic light: the centre of its trigger volume, and its stop waypoints:
  points along the volume's x extent (90 %, 1 m apart, rotated by the light's yaw) projected onto the map,
  one per (road, lane), each advanced in 0.5 m steps up to the junction.
* Every tick, a light within ``DISTANCE_LIGHT`` of the ego and Red is run when the ego's "tail" segment
  (from 0.8 of the half length behind its centre to 1 m behind its rear) lies in a stop waypoint's lane,
  heads the lane's way, and crosses the stop line: 0.4 lane widths to each side of the stop waypoint.
* Each light counts once in a row: the light last run is skipped until another one is.

What it needs from the server: ``world.get_actors().filter``, each light's ``trigger_volume``, ``state``
and ``id``, ``map.get_waypoint`` and ``Waypoint.next`` / ``is_intersection`` / ``lane_width``. The tests
use the fake ``carla`` module; nothing here has met a real server.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

DISTANCE_LIGHT = 15.0  # [m] only lights this close to the ego are checked (RunningRedLightTest.DISTANCE_LIGHT)
TRIGGER_SHRINK = 0.9  # sample 90 % of the trigger volume, not to reach the adjacent lanes
STOP_LINE_HALF = 0.4  # stop line half length, in lane widths
ADVANCE_STEP = 0.5  # [m] stop waypoints walk this far per step towards the junction
MAX_ADVANCE_STEPS = 400  # 200 m: a waypoint never reaching a junction stops there instead of looping


def rotate(x: float, y: float, yaw_deg: float) -> tuple[float, float]:
    """(x, y) rotated by CARLA's yaw (degrees, x forward, y right; the same formula as the map frame)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return c * x - s * y, s * x + c * y


def segments_cross(a0, a1, b0, b1) -> bool:
    """Do the 2D segments a0-a1 and b0-b1 intersect (touching counts)?"""

    def orient(p, q, r) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def on_segment(p, q, r) -> bool:
        return min(p[0], r[0]) <= q[0] <= max(p[0], r[0]) and min(p[1], r[1]) <= q[1] <= max(p[1], r[1])

    d1, d2 = orient(b0, b1, a0), orient(b0, b1, a1)
    d3, d4 = orient(a0, a1, b0), orient(a0, a1, b1)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True
    return (
        (d1 == 0 and on_segment(b0, a0, b1))
        or (d2 == 0 and on_segment(b0, a1, b1))
        or (d3 == 0 and on_segment(a0, b0, a1))
        or (d4 == 0 and on_segment(a0, b1, a1))
    )


@dataclass
class StopLine:
    """Where one lane meets one light: the lane, its direction and the line across it (world x, y)."""

    road_id: int
    lane_id: int
    direction: tuple[float, float]  # the lane's forward unit vector at the line
    left: tuple[float, float]
    right: tuple[float, float]


@dataclass
class LightStops:
    light: Any
    centre: tuple[float, float]
    stops: list[StopLine]


def stop_waypoints(light: Any, world_map: Any) -> tuple[tuple[float, float], list[Any]]:
    """(trigger volume centre, stop waypoints) of one light (see the module docstring)."""
    base = light.get_transform()
    volume = light.trigger_volume
    dx, dy = rotate(volume.location.x, volume.location.y, base.rotation.yaw)
    centre = (base.location.x + dx, base.location.y + dy)
    z = base.location.z + volume.location.z  # the volume's height, not the pole's: multi-level maps
    extent = volume.extent.x
    found: list[Any] = []
    for x in np.arange(-TRIGGER_SHRINK * extent, TRIGGER_SHRINK * extent, 1.0):
        px, py = rotate(float(x), 0.0, base.rotation.yaw)
        location = type(base.location)(x=centre[0] + px, y=centre[1] + py, z=z)
        waypoint = world_map.get_waypoint(location)
        if waypoint is None:
            continue
        if not found or (found[-1].road_id, found[-1].lane_id) != (waypoint.road_id, waypoint.lane_id):
            found.append(waypoint)
    stops = []
    for waypoint in found:
        for _ in range(MAX_ADVANCE_STEPS):
            if waypoint.is_intersection:
                break
            ahead = waypoint.next(ADVANCE_STEP)
            if not ahead or ahead[0].is_intersection:
                break
            waypoint = ahead[0]
        stops.append(waypoint)
    return centre, stops


def stop_line(waypoint: Any) -> StopLine:
    location, yaw = waypoint.transform.location, waypoint.transform.rotation.yaw
    half = STOP_LINE_HALF * waypoint.lane_width
    lx, ly = rotate(half, 0.0, yaw - 90.0)
    rx, ry = rotate(half, 0.0, yaw + 90.0)
    forward = rotate(1.0, 0.0, yaw)
    return StopLine(
        int(waypoint.road_id),
        int(waypoint.lane_id),
        forward,
        (location.x + lx, location.y + ly),
        (location.x + rx, location.y + ry),
    )


class RedLightCriterion:
    """Counts the ego's red-light runs, one tick at a time (``update``)."""

    def __init__(self, world: Any, world_map: Any, red_state: Any):
        self.map = world_map
        self.red = red_state  # carla.TrafficLightState.Red
        self.lights: list[LightStops] = []
        for light in world.get_actors().filter("*traffic_light*"):
            centre, waypoints = stop_waypoints(light, world_map)
            self.lights.append(LightStops(light, centre, [stop_line(w) for w in waypoints]))
        self.last_run_id: int | None = None

    def update(self, ego: Any) -> bool:
        """True if the ego ran a red light this tick."""
        if not self.lights:
            return False
        transform = ego.get_transform()
        location, yaw = transform.location, transform.rotation.yaw
        half_length = ego.bounding_box.extent.x
        cx, cy = rotate(-0.8 * half_length, 0.0, yaw)
        fx, fy = rotate(-half_length - 1.0, 0.0, yaw)
        tail_close = (location.x + cx, location.y + cy)
        tail_far = (location.x + fx, location.y + fy)
        heading = rotate(1.0, 0.0, yaw)
        tail_lane = None
        for entry in self.lights:
            light = entry.light
            if self.last_run_id is not None and light.id == self.last_run_id:
                continue
            if math.hypot(entry.centre[0] - location.x, entry.centre[1] - location.y) > DISTANCE_LIGHT:
                continue
            if light.state != self.red:
                continue
            if tail_lane is None:
                waypoint = self.map.get_waypoint(type(location)(x=tail_far[0], y=tail_far[1], z=location.z))
                tail_lane = (waypoint.road_id, waypoint.lane_id) if waypoint is not None else ()
            for stop in entry.stops:
                same_way = heading[0] * stop.direction[0] + heading[1] * stop.direction[1] > 0
                if tail_lane == (stop.road_id, stop.lane_id) and same_way:
                    if segments_cross(tail_close, tail_far, stop.left, stop.right):
                        self.last_run_id = int(light.id)
                        return True
        return False
