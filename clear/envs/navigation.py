"""Route navigation on highway-env: the command and target points the route gives the ego where it is.

These are what a navigation system would tell a driver (CARLA's route planner gives the same two), read
from the route's lane graph (``RouteGeometry``) at the ego's lane and route progress.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.vehicle.kinematics import Vehicle

from clear.envs.controller import world_to_ego
from clear.envs.drive_env import CHANGE_LEFT, CHANGE_RIGHT, FOLLOW_LANE, TAKE_EXIT
from clear.envs.roads import RouteGeometry


def target_lane_id(geometry: RouteGeometry, lane_index: LaneIndex, edge: tuple[str, str]) -> int:
    """The valid lane of ``edge`` nearest to the ego's current lane id ``lane_index[2]`` (lane ids persist)."""
    valid = geometry.valid_lanes(edge) or (0,)
    current = lane_index[2] if geometry.on_route(lane_index) else valid[0]
    return min(valid, key=lambda i: (abs(i - current), i))


def route_target_points(geometry: RouteGeometry, ego: Vehicle, progress: float, distances: list[float]) -> np.ndarray:
    """The route's points ``distances`` ahead of ``progress`` in the lane to be in, in the ego frame."""
    points = []
    for distance in distances:
        p = min(progress + distance, geometry.length)
        edge = geometry.edge_at_progress(p)
        lane = geometry.network.get_lane(edge + (target_lane_id(geometry, ego.lane_index, edge),))
        points.append(lane.position(p - geometry.edge_offset[edge], 0.0))
    return world_to_ego(np.array(points), ego.position, ego.heading)


def route_command(geometry: RouteGeometry, lane_index: LaneIndex, progress: float, speed: float) -> int:
    """The high-level command (a ``COMMANDS`` index) for an ego in ``lane_index`` at ``progress``, ``speed``."""
    if not geometry.on_route(lane_index):
        return FOLLOW_LANE
    edge = lane_index[:2]
    if edge[0].startswith("r"):
        return CHANGE_LEFT  # on an on-ramp: merge into the main road
    if edge[1] == "exit":
        return TAKE_EXIT
    valid = geometry.valid_lanes(edge)
    to_end = geometry.edge_end_progress(edge) - progress
    if lane_index[2] in valid:
        follows = geometry.route_edges.index(edge) + 1
        if follows < len(geometry.route_edges) and geometry.route_edges[follows][1] == "exit" and to_end < 200:
            return TAKE_EXIT
        return FOLLOW_LANE
    need = min(valid, key=lambda i: abs(i - lane_index[2])) - lane_index[2]
    if to_end < 150.0 * abs(need) + 5.0 * speed:
        return CHANGE_RIGHT if need > 0 else CHANGE_LEFT
    return FOLLOW_LANE
