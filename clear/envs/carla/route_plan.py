"""The route a CARLA episode follows: Leaderboard keypoints densified along the map's lanes.

``DenseRoute`` is what the env measures progress, route deviation, route lanes, target points and the
command against; ``global_route_planner`` makes it as the leaderboard's ``interpolate_trajectory`` does
(CARLA's ``GlobalRoutePlanner`` between consecutive keypoints, 1 m apart).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# The route's commands, from the route planner's RoadOption names, onto DriveEnv's COMMANDS indices:
# lane changes are said; turns at junctions are carried by the target points (as TransFuser / SimLingo).
FOLLOW_LANE, CHANGE_LEFT, CHANGE_RIGHT = 0, 1, 2
ROAD_OPTION_COMMANDS = {"CHANGELANELEFT": CHANGE_LEFT, "CHANGELANERIGHT": CHANGE_RIGHT}


@dataclass(frozen=True, eq=False)
class DenseRoute:
    """The route along the map's lanes: points (N, 2) world x, y, lane keys (road, lane) and commands."""

    points: np.ndarray
    lanes: tuple[tuple[int, int], ...]
    commands: tuple[int, ...]
    cumulative: np.ndarray  # (N,) arc length at each point [m]

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    @classmethod
    def from_waypoints(cls, trace: Sequence[tuple[Any, Any]]) -> DenseRoute:
        """From a route planner trace: (carla.Waypoint, RoadOption) pairs, as ``GlobalRoutePlanner``'s."""
        if len(trace) < 2:
            raise ValueError(f"the route planner returned {len(trace)} waypoint(s); a route needs at least 2")
        points = np.array([[w.transform.location.x, w.transform.location.y] for w, _ in trace], dtype=float)
        lanes = tuple((int(w.road_id), int(w.lane_id)) for w, _ in trace)
        commands = tuple(ROAD_OPTION_COMMANDS.get(getattr(o, "name", str(o)), FOLLOW_LANE) for _, o in trace)
        cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        return cls(points, lanes, commands, cumulative)

    def index_at(self, progress: float) -> int:
        return min(int(np.searchsorted(self.cumulative, progress, side="right")), len(self.points)) - 1

    def project(self, location: np.ndarray, progress: float, window: float = 30.0) -> tuple[float, float]:
        """(progress candidate, distance) of ``location`` against the route from ``progress - window`` on."""
        lo = self.index_at(max(progress - window, 0.0))
        hi = self.index_at(progress + 2 * window) + 2
        segment = self.points[lo:hi]
        distances = np.linalg.norm(segment - location[:2], axis=1)
        nearest = int(np.argmin(distances))
        return float(self.cumulative[lo + nearest]), float(distances[nearest])

    def point_at(self, progress: float) -> np.ndarray:
        s = float(np.clip(progress, 0.0, self.length))
        return np.stack([np.interp(s, self.cumulative, self.points[:, k]) for k in range(2)])

    def lanes_near(self, progress: float, window: float = 30.0) -> set[tuple[int, int]]:
        lo, hi = self.index_at(max(progress - window, 0.0)), self.index_at(progress + window) + 1
        return set(self.lanes[lo:hi])


RoutePlanner = Callable[[Any, np.ndarray, float], list[tuple[Any, Any]]]  # (map, keypoints, resolution)


def global_route_planner(carla: Any, world_map: Any, keypoints: np.ndarray, resolution: float) -> list:
    """The leaderboard's ``interpolate_trajectory``: CARLA's ``GlobalRoutePlanner`` between keypoints.

    ``agents`` ships with CARLA's PythonAPI (``PythonAPI/carla``), not with the ``carla`` wheel: put that
    folder on PYTHONPATH on every simulator host.
    """
    try:
        planner_module = importlib.import_module("agents.navigation.global_route_planner")
    except ImportError as error:
        raise ImportError(
            "the CARLA backend plans routes with CARLA's GlobalRoutePlanner (module "
            "agents.navigation.global_route_planner): add CARLA's PythonAPI/carla folder to PYTHONPATH"
        ) from error
    planner = planner_module.GlobalRoutePlanner(world_map, resolution)
    trace: list = []
    for start, end in zip(keypoints[:-1], keypoints[1:], strict=True):
        a = carla.Location(x=float(start[0]), y=float(start[1]), z=float(start[2]))
        b = carla.Location(x=float(end[0]), y=float(end[1]), z=float(end[2]))
        trace.extend(planner.trace_route(a, b))
    return trace
