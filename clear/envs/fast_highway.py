"""highway-env made faster without changing what it computes: lane projections remembered within a frame,
and no collision check for vehicle pairs too far apart to touch.

Where the time goes (cProfile, 400 expert steps, main at 3c9ff98): ``Road.neighbour_vehicles`` is about 30 %
of an env step on the train suite and on longest6. Every vehicle's IDM / MOBIL asks for its neighbours
on a lane, and each ask projects every other vehicle onto that lane and its connected segments
(``StraightLane.local_coordinates``: 480k-560k calls per 400 steps, 24 % of the step on its own). Within
one simulator frame no vehicle moves, so the same (lane, position) is projected again and again. Next,
``Road.step`` checks every vehicle pair for a collision (``_is_colliding``, ~10 %), nearly all of them
ruled out by its first line, a distance test.

- ``MemoStraightLane`` remembers each projection by the position's exact bytes, so a repeat returns the
  very floats the first computation gave;
- ``FastRoad`` empties the memos every frame (they hold one frame's positions at most) and asks
  ``handle_collisions`` only for the pairs a wider, vectorised form of that distance test keeps.
Both keep behaviour bit-identical (``tests/test_env_digests.py``). Selected by ``env.highway.engine: fast``
(the default); ``plain`` is highway-env as shipped, the digests' reference and ``benchmarks/env_speed.py``'s
baseline.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road

from clear.envs.drive_env import HIGHWAY_ENGINES

FLOAT64 = np.dtype(np.float64)


class MemoStraightLane(StraightLane):
    """A ``StraightLane`` whose ``local_coordinates`` remembers its answers until ``forget`` is called."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.frame_memo: dict[bytes, tuple[float, float]] = {}

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        if type(position) is not np.ndarray or position.dtype is not FLOAT64 or position.size != 2:
            return super().local_coordinates(position)  # only vehicle positions (2 float64s) are remembered
        key = position.tobytes()  # the exact bits: a remembered answer is the one this position gave
        found = self.frame_memo.get(key)
        if found is None:
            found = self.frame_memo[key] = super().local_coordinates(position)
        return found

    def forget(self) -> None:
        self.frame_memo.clear()


class FastRoad(Road):
    """A ``Road`` over ``MemoStraightLane`` lanes that empties their memos as the vehicles move."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.memo_lanes = [lane for lane in self.network.lanes_list() if isinstance(lane, MemoStraightLane)]

    def step(self, dt: float) -> None:
        """``Road.step``: every vehicle moves, then each pair (i < j, in order) and each object is checked for a
        collision. A pair farther apart than ``_is_colliding``'s own spherical pre-check (plus a margin far
        above rounding) would return "no contact" and change nothing, so it is not asked."""
        for lane in self.memo_lanes:
            lane.forget()  # not needed for correctness (a memo is keyed by exact position): bounds its size
        vehicles = self.vehicles
        for vehicle in vehicles:
            vehicle.step(dt)
        near = _maybe_touching(vehicles, dt)
        for i, vehicle in enumerate(vehicles):
            for j in range(i + 1, len(vehicles)):
                if near[i, j]:
                    vehicle.handle_collisions(vehicles[j], dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)


def _maybe_touching(vehicles: list[Any], dt: float) -> np.ndarray:
    """Pairs (i, j) that ``vehicles[i]._is_colliding(vehicles[j], dt)`` does not rule out at its first line:
    centre distance <= (diagonal_i + diagonal_j) / 2 + speed_i * dt. |speed| and 1 um of margin make the
    test wider than that one, never narrower."""
    positions = np.array([v.position for v in vehicles], dtype=float).reshape(-1, 2)  # (N, 2), N may be 0
    half_diagonals = np.array([v.diagonal for v in vehicles], dtype=float) / 2
    reach = np.abs(np.array([v.speed for v in vehicles], dtype=float)) * dt
    distance = np.sqrt(((positions[:, None, :] - positions[None, :, :]) ** 2).sum(-1))
    return distance <= half_diagonals[:, None] + half_diagonals[None, :] + reach[:, None] + 1e-6


def engine_types(engine: str) -> tuple[type[StraightLane], type[Road]]:
    """(lane type, road type) of ``env.highway.engine``."""
    if engine == "fast":
        return MemoStraightLane, FastRoad
    if engine == "plain":
        return StraightLane, Road
    raise ValueError(f"env.highway.engine: {engine!r} is not one of {', '.join(HIGHWAY_ENGINES)}")
