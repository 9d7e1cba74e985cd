"""Road networks for route specs, and the route geometry queries the env, reward and expert share.

Geometry: the main road runs along +x (highway-env world frame, y grows downward on screen, so lane 0
is the leftmost lane and higher lane ids are further right). Segment k spans nodes ``m{k} -> m{k+1}``.
A ``head`` segment before the route and a ``tail`` after it give traffic room to spawn and the ego
room to stop. On-ramps join from the right onto an acceleration lane, an exit ramp leaves from a
deceleration lane, and a crossing road cuts the main road at right angles.

Route progress is measured along route edges in metres; it is what route completion (RC) and the
reward's progress term are made of.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, LineType, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

from clear.envs.routes import EXIT_LENGTH, RAMP_LENGTH, RouteSpec

LANE_WIDTH = StraightLane.DEFAULT_WIDTH  # 4 m
HEAD_LENGTH = 150.0
TAIL_LENGTH = 200.0
RAMP_LATERAL_OFFSET = 12.0  # how far right of the acceleration lane the on-ramp starts [m]
EXIT_ANGLE = math.radians(8.0)
RAMP_SPEED_LIMIT = 22.0
CROSSING_HALF_LENGTH = 80.0
CROSSING_SPEED_LIMIT = 11.0
ROUTE_END_MARGIN = 20.0

C, S, N = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE


def _main_lane(
    x0: float, x1: float, lane: int, lanes: int, limit: float, lane_type: type[StraightLane] = StraightLane
) -> StraightLane:
    y = lane * LANE_WIDTH
    line_types = (C if lane == 0 else S, C if lane == lanes - 1 else N)
    return lane_type((x0, y), (x1, y), line_types=line_types, speed_limit=limit)


@dataclass(frozen=True)
class Crossing:
    """A one-lane crossing road with priority traffic, cutting the main road at ``x``."""

    x: float
    lane_index: LaneIndex
    conflict_x: tuple[float, float]  # main-road x interval the crossing occupies
    conflict_y: tuple[float, float]  # crossing-lane y interval the main road occupies


class RouteGeometry:
    """A route's road network plus the queries on it: progress, speed limit, valid lanes."""

    def __init__(self, spec: RouteSpec, lane_type: type[StraightLane] = StraightLane):
        self.spec = spec
        self.lane_type = lane_type  # every lane is straight; clear.envs.fast_highway's remembers its projections
        self.network = RoadNetwork()
        self.route_edges: list[tuple[str, str]] = []
        self.edge_offset: dict[tuple[str, str], float] = {}
        self.crossing: Crossing | None = None
        self._build()
        self.route_edge_set = set(self.route_edges)
        self.length = spec.length
        self._valid = self._valid_lanes()
        self._near_cache: dict[tuple[str, str], list[LaneIndex]] = {}

    # -- construction -------------------------------------------------------------------------
    def _build(self) -> None:
        spec, net = self.spec, self.network
        segs = spec.segments
        progress0 = RAMP_LENGTH if spec.start_on_ramp else 0.0
        head_lanes = segs[0].lanes - (1 if spec.start_on_ramp or 0 in spec.on_ramps else 0)
        for i in range(head_lanes):
            net.add_lane(
                "head", "m0", _main_lane(-HEAD_LENGTH, 0.0, i, head_lanes, segs[0].speed_limit, self.lane_type)
            )
        if spec.start_on_ramp:
            self._add_on_ramp(0, segs[0].lanes - 1, route=True)
        x = 0.0
        for k, seg in enumerate(segs):
            edge = (f"m{k}", f"m{k + 1}")
            # The route's end point lies ROUTE_END_MARGIN before the end of its last edge, so the ego
            # reaches it while still on a route lane.
            length = seg.length + (ROUTE_END_MARGIN if k == len(segs) - 1 and not spec.exit_at_end else 0.0)
            for i in range(seg.lanes):
                net.add_lane(*edge, _main_lane(x, x + length, i, seg.lanes, seg.speed_limit, self.lane_type))
            self.route_edges.append(edge)
            self.edge_offset[edge] = progress0 + x
            if k in spec.on_ramps:
                self._add_on_ramp(k, seg.lanes - 1, route=False, x_join=x)
            x += length
        self.main_end_x = x
        last = segs[-1]
        tail_lanes = last.lanes - (1 if spec.exit_at_end else 0)
        k_end = len(segs)
        for i in range(tail_lanes):
            net.add_lane(
                f"m{k_end}", "tail", _main_lane(x, x + TAIL_LENGTH, i, tail_lanes, last.speed_limit, self.lane_type)
            )
        if spec.exit_at_end:
            y = (last.lanes - 1) * LANE_WIDTH
            end = (x + EXIT_LENGTH * math.cos(EXIT_ANGLE), y + EXIT_LENGTH * math.sin(EXIT_ANGLE))
            exit_lane = self.lane_type((x, y), end, line_types=(C, C), speed_limit=RAMP_SPEED_LIMIT)
            net.add_lane(f"m{k_end}", "exit", exit_lane)
            self.route_edges.append((f"m{k_end}", "exit"))
            self.edge_offset[(f"m{k_end}", "exit")] = progress0 + x
        if spec.crossing_at is not None:
            self._add_crossing(spec.crossing_at - progress0)

    def _add_on_ramp(self, k: int, accel_lane: int, route: bool, x_join: float = 0.0) -> None:
        y = accel_lane * LANE_WIDTH
        start = (x_join - RAMP_LENGTH, y + RAMP_LATERAL_OFFSET)
        lane = self.lane_type(start, (x_join, y), line_types=(C, C), speed_limit=RAMP_SPEED_LIMIT)
        edge = (f"r{k}", f"m{k}")
        self.network.add_lane(*edge, lane)
        if route:
            self.route_edges.append(edge)
            self.edge_offset[edge] = 0.0

    def _add_crossing(self, x: float) -> None:
        top_y = -CROSSING_HALF_LENGTH
        bottom_y = CROSSING_HALF_LENGTH
        lane = self.lane_type((x, bottom_y), (x, top_y), line_types=(N, N), speed_limit=CROSSING_SPEED_LIMIT)
        self.network.add_lane("c0", "c1", lane)
        lanes = self.spec.segments[0].lanes
        road_top, road_bottom = -LANE_WIDTH / 2, (lanes - 0.5) * LANE_WIDTH
        half = LANE_WIDTH / 2
        self.crossing = Crossing(
            x=x,
            lane_index=("c0", "c1", 0),
            conflict_x=(x - half, x + half),
            conflict_y=(road_top, road_bottom),
        )

    # -- queries ---------------------------------------------------------------------------------
    def lane(self, index: LaneIndex) -> AbstractLane:
        return self.network.get_lane(index)

    def on_route(self, index: LaneIndex) -> bool:
        return (index[0], index[1]) in self.route_edge_set

    def progress(self, position: np.ndarray, index: LaneIndex) -> float | None:
        """Route progress [m] of a position on lane ``index``; None when the lane is off the route."""
        edge = (index[0], index[1])
        if edge not in self.route_edge_set:
            return None
        lane = self.network.get_lane(index)
        s, _ = lane.local_coordinates(position)
        return self.edge_offset[edge] + float(np.clip(s, 0.0, lane.length))

    def edge_at_progress(self, progress: float) -> tuple[str, str]:
        edge = self.route_edges[0]
        for candidate in self.route_edges:
            if self.edge_offset[candidate] <= progress:
                edge = candidate
        return edge

    def speed_limit_at(self, progress: float) -> float:
        edge = self.edge_at_progress(progress)
        return float(self.network.graph[edge[0]][edge[1]][0].speed_limit)

    def next_speed_limit(self, progress: float, horizon: float) -> tuple[float, float]:
        """(lowest speed limit within ``horizon`` metres ahead, distance to where it starts)."""
        best, where = self.speed_limit_at(progress), 0.0
        for edge in self.route_edges:
            start = self.edge_offset[edge]
            if progress < start <= progress + horizon:
                limit = float(self.network.graph[edge[0]][edge[1]][0].speed_limit)
                if limit < best:
                    best, where = limit, start - progress
        return best, where

    def reduced_limit_zone_end(self) -> float | None:
        """Route progress [m] where the first zone posted below the limit before it ends; None if none.

        The speed-limit sign is this simulator's traffic sign: its rule has been judged once the ego has
        driven through the whole reduced zone (Bench2Drive's Traffic_Signs rule, see ``metrics``).
        """
        limits = [float(self.network.graph[a][b][0].speed_limit) for a, b in self.route_edges]
        for k in range(1, len(limits)):
            if limits[k] < limits[k - 1]:
                last = k
                while last + 1 < len(limits) and limits[last + 1] == limits[k]:  # same posted limit: same zone
                    last += 1
                return self.edge_end_progress(self.route_edges[last])
        return None

    def edge_end_progress(self, edge: tuple[str, str]) -> float:
        return self.edge_offset[edge] + self.network.graph[edge[0]][edge[1]][0].length

    def valid_lanes(self, edge: tuple[str, str]) -> tuple[int, ...]:
        """Lane ids of ``edge`` from which the route continues without leaving the road."""
        return self._valid.get(edge, ())

    def _valid_lanes(self) -> dict[tuple[str, str], tuple[int, ...]]:
        # Walk the route backwards: a lane is valid when the same lane id continues on the next route
        # edge (main-road lanes keep their ids); the exit ramp is reached only from the rightmost lane.
        valid: dict[tuple[str, str], tuple[int, ...]] = {}
        following: tuple[str, str] | None = None
        for edge in reversed(self.route_edges):
            count = len(self.network.graph[edge[0]][edge[1]])
            if following is None:
                lanes = tuple(range(count))
            elif following[1] == "exit":
                lanes = (count - 1,)
            elif edge[0].startswith("r"):  # an on-ramp has one lane feeding the acceleration lane
                lanes = (0,)
            else:
                ahead = valid[following]
                lanes = tuple(i for i in range(count) if i in ahead)
                if not lanes:
                    lanes = (min(range(count), key=lambda i: min(abs(i - j) for j in ahead)),)
            valid[edge] = lanes
            following = edge
        return valid

    def lanes_near(self, index: LaneIndex) -> list[LaneIndex]:
        """Candidate lanes for a vehicle currently on ``index``: its edge, successors, predecessors.

        Traffic looks its lane up among these only (cached per edge), instead of highway-env's scan
        of every lane in the network at every simulation frame, which dominates the step time on
        long routes.
        """
        key = (index[0], index[1])
        cached = self._near_cache.get(key)
        if cached is None:
            cached = self._near_cache[key] = self._lanes_near(key)
        return cached

    def _lanes_near(self, edge: tuple[str, str]) -> list[LaneIndex]:
        _from, _to = edge
        edges = [(_from, _to)]
        edges += [(_to, nxt) for nxt in self.network.graph.get(_to, {})]
        edges += [(prev, _from) for prev, tos in self.network.graph.items() if _from in tos]
        out: list[LaneIndex] = []
        for a, b in edges:
            out += [(a, b, i) for i in range(len(self.network.graph[a][b]))]
        return out
