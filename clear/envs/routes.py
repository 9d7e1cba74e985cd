"""Route specifications and the seeded route suites (longest6-style, bench2drive-style, training).

A route is described by data only (``RouteSpec``): a chain of straight road segments along +x, each
with a lane count and a posted speed limit, plus scenario features (an on-ramp the ego starts on, an
exit ramp the route leaves by, a crossing road with priority traffic) and scripted scenario events
(cut-ins, a lead vehicle braking hard, a slow lead to overtake). ``roads.build_road_network`` turns a
spec into a highway-env road network; ``scenarios`` spawns its traffic.

Suites are generated from fixed seeds so every run sees the same routes. Training routes are drawn by
the same scenario families from a disjoint seed stream, so an evaluation route never appears in
training. The ``validation`` suite is a third stream of the training mixture, disjoint from both: RL is
tuned and its learning curves drawn on it, so the held-out suites are driven only for final tables.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

ABILITIES = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_sign")
SUITES = ("longest6", "bench2drive", "train", "validation")

# Seed streams: evaluation suites and the training generator never share a seed.
_SUITE_SEED_BASE = {"longest6": 1_000_000, "bench2drive": 2_000_000, "train": 10_000_000, "validation": 20_000_000}
SUITE_SIZES = {"longest6": 36, "bench2drive": 50, "validation": 1_000}  # 10 routes per ability in bench2drive
TRAIN_SUITE_SIZE = 100_000  # seeds 10_000_000 .. 10_099_999: below the validation stream's base


@dataclass(frozen=True)
class Segment:
    """A straight stretch of road with a fixed number of lanes (lane 0 is the leftmost)."""

    length: float
    lanes: int
    speed_limit: float  # m/s, posted for every lane of the segment


@dataclass(frozen=True)
class ScenarioEvent:
    """A scripted traffic event triggered by the ego's route progress."""

    kind: str  # "cut_in" | "hard_brake" | "slow_lead"
    at: float  # route progress [m] at which the event's actor is placed / triggered
    speed: float = 0.0  # event-specific speed [m/s] (slow lead's speed)


@dataclass(frozen=True)
class RouteSpec:
    suite: str
    route_id: int
    seed: int
    ability: str | None  # bench2drive ability this route tests, None for longest6/train mixtures
    segments: tuple[Segment, ...]
    start_on_ramp: bool = False  # ego starts on an on-ramp joining segment 0 and must merge left
    on_ramps: tuple[int, ...] = ()  # segment indices where traffic merges in from a right on-ramp
    exit_at_end: bool = False  # the route leaves the road by an exit ramp after its last segment
    crossing_at: float | None = None  # route progress [m] of a crossing road with priority traffic
    events: tuple[ScenarioEvent, ...] = ()
    traffic_density: float = 20.0  # background vehicles per km per lane
    traffic_speed_ratio: tuple[float, float] = (0.75, 0.95)  # background speed / limit
    ego_start_lane: int = 0
    ego_start_speed: float = 10.0

    @property
    def length(self) -> float:
        """Route length [m] from the ego's start to the route's end point."""
        ramp = RAMP_LENGTH if self.start_on_ramp else 0.0
        exit_ramp = EXIT_LENGTH - 10.0 if self.exit_at_end else 0.0  # ends 10 m before the ramp's end
        return float(sum(s.length for s in self.segments)) + ramp + exit_ramp

    @property
    def time_limit(self) -> float:
        """Seconds allowed: the route driven at 40 % of its mean speed limit, plus a margin."""
        mean_limit = float(np.mean([s.speed_limit for s in self.segments]))
        return self.length / (0.4 * mean_limit) + 20.0


RAMP_LENGTH = 100.0  # on-ramp length before it joins the main road [m]
EXIT_LENGTH = 100.0  # exit ramp length [m]


def _merging(rng: np.random.Generator) -> dict:
    limit = float(rng.choice([22.0, 25.0, 27.8]))
    lanes = int(rng.integers(2, 4))
    # Segment 0 carries the acceleration lane (index ``lanes``) that ends where segment 1 begins.
    segs = (
        Segment(float(rng.uniform(140, 180)), lanes + 1, limit),
        Segment(float(rng.uniform(100, 160)), lanes, limit),
    )
    return dict(
        segments=segs,
        start_on_ramp=True,
        traffic_density=float(rng.uniform(14, 22)),
        ego_start_lane=lanes,
        ego_start_speed=float(rng.uniform(12, 16)),
    )


def _overtaking(rng: np.random.Generator) -> dict:
    limit = float(rng.choice([16.7, 19.4, 22.2]))
    slow = float(rng.uniform(0.25, 0.35) * limit)
    return dict(
        segments=(Segment(float(rng.uniform(300, 380)), 2, limit),),
        events=(ScenarioEvent("slow_lead", at=float(rng.uniform(40, 60)), speed=slow),),
        traffic_density=float(rng.uniform(4, 8)),
        ego_start_lane=1,
        ego_start_speed=float(0.6 * limit),
    )


def _emergency_brake(rng: np.random.Generator) -> dict:
    limit = float(rng.choice([16.7, 19.4, 22.2]))
    return dict(
        segments=(Segment(float(rng.uniform(200, 260)), 2, limit),),
        events=(ScenarioEvent("hard_brake", at=float(rng.uniform(60, 100))),),
        traffic_density=float(rng.uniform(4, 8)),
        ego_start_lane=int(rng.integers(0, 2)),
        ego_start_speed=float(0.8 * limit),
    )


def _give_way(rng: np.random.Generator) -> dict:
    limit = float(rng.choice([11.1, 13.9]))
    length = float(rng.uniform(140, 180))
    return dict(
        segments=(Segment(length, 1, limit),),
        crossing_at=float(rng.uniform(60, 80)),
        traffic_density=0.0,
        ego_start_lane=0,
        ego_start_speed=float(0.7 * limit),
    )


def _traffic_sign(rng: np.random.Generator) -> dict:
    high = float(rng.choice([22.2, 25.0, 27.8]))
    low = float(rng.choice([8.3, 11.1, 13.9]))
    lanes = int(rng.integers(2, 4))
    segs = (
        Segment(float(rng.uniform(100, 140)), lanes, high),
        Segment(float(rng.uniform(120, 160)), lanes, low),
        Segment(float(rng.uniform(60, 100)), lanes, high),
    )
    return dict(
        segments=segs,
        traffic_density=float(rng.uniform(6, 12)),
        ego_start_lane=int(rng.integers(0, lanes)),
        ego_start_speed=float(0.7 * high),
    )


ABILITY_BUILDERS = {
    "merging": _merging,
    "overtaking": _overtaking,
    "emergency_brake": _emergency_brake,
    "give_way": _give_way,
    "traffic_sign": _traffic_sign,
}


def _longest6(rng: np.random.Generator) -> dict:
    """A long multi-segment highway route chaining several scenario events in dense fast traffic."""
    n_segments = int(rng.integers(4, 7))
    lanes = int(rng.integers(3, 5))
    segments: list[Segment] = []
    on_ramps: list[int] = []
    for k in range(n_segments):
        # Lane drops and speed-limit changes: the lane count wanders in [2, 4], limits change.
        if k > 0 and rng.random() < 0.35:
            lanes = int(np.clip(lanes + rng.choice([-1, 1]), 2, 4))
        limit = float(rng.choice([22.2, 25.0, 27.8, 30.6]))
        on_ramp = k > 0 and rng.random() < 0.3
        if on_ramp:
            on_ramps.append(k)
        segments.append(Segment(float(rng.uniform(250, 400)), lanes + (1 if on_ramp else 0), limit))
    exit_at_end = bool(rng.random() < 0.5)
    if exit_at_end:  # the last segment gains a deceleration lane that leads onto the exit ramp
        last = segments[-1]
        segments[-1] = dataclasses.replace(last, lanes=last.lanes + 1, length=max(last.length, 350.0))
    total = sum(s.length for s in segments)
    events = []
    for _ in range(int(rng.integers(3, 7))):
        kind = str(rng.choice(["cut_in", "hard_brake", "cut_in", "slow_lead"]))
        at = float(rng.uniform(120, total - 250))
        events.append(ScenarioEvent(kind, at=at, speed=float(rng.uniform(8, 12))))
    events.sort(key=lambda e: e.at)
    return dict(
        segments=tuple(segments),
        on_ramps=tuple(on_ramps),
        exit_at_end=exit_at_end,
        events=tuple(events),
        traffic_density=float(rng.uniform(20, 30)),
        ego_start_lane=int(rng.integers(0, segments[0].lanes - (1 if 0 in on_ramps else 0))),
        ego_start_speed=float(rng.uniform(15, 20)),
    )


def _spec(suite: str, route_id: int, ability: str | None, builder) -> RouteSpec:
    seed = _SUITE_SEED_BASE[suite] + route_id
    rng = np.random.default_rng(seed)
    return RouteSpec(suite=suite, route_id=route_id, seed=seed, ability=ability, **builder(rng))


def suite_size(suite: str) -> int:
    if suite not in SUITES:
        raise ValueError(f"unknown route suite {suite!r}; choose one of {', '.join(SUITES)}")
    return TRAIN_SUITE_SIZE if suite == "train" else SUITE_SIZES[suite]


def suite_seeds(suite: str) -> range:
    """The route-generator seeds of ``suite`` (disjoint between suites: ``tests/test_drive_env.py``)."""
    return range(_SUITE_SEED_BASE[suite], _SUITE_SEED_BASE[suite] + suite_size(suite))


def make_route(suite: str, route_id: int) -> RouteSpec:
    """The route ``route_id`` of ``suite``; the same arguments always give the same route."""
    size = suite_size(suite)
    if not 0 <= int(route_id) < size:
        raise ValueError(f"route id {route_id} out of range for suite {suite!r} (0..{size - 1})")
    route_id = int(route_id)
    if suite == "longest6":
        return _spec(suite, route_id, None, _longest6)
    if suite == "bench2drive":
        per_ability = SUITE_SIZES["bench2drive"] // len(ABILITIES)
        ability = ABILITIES[route_id // per_ability]
        return _spec(suite, route_id, ability, ABILITY_BUILDERS[ability])
    family = route_family(suite, route_id)
    builder = _longest6 if family == "longest6" else ABILITY_BUILDERS[family]
    return _spec(suite, route_id, None if family == "longest6" else family, builder)


FAMILIES = ("longest6", *ABILITIES)  # the generators a train / validation route is drawn from


def route_family(suite: str, route_id: int) -> str:
    """Which generator builds route ``route_id`` of ``suite``: its held-out suite's name for longest6 and
    bench2drive, else (train, validation: the same mixture, disjoint seeds) longest6 with p 0.3 or one
    Bench2Drive ability with p 0.14 each."""
    if suite == "longest6":
        return "longest6"
    if suite == "bench2drive":
        return ABILITIES[int(route_id) // (SUITE_SIZES["bench2drive"] // len(ABILITIES))]
    family_rng = np.random.default_rng(_SUITE_SEED_BASE[suite] + int(route_id))
    return str(family_rng.choice(list(FAMILIES), p=[0.3] + [0.14] * 5))


def suite_route_ids(suite: str) -> list[int]:
    return list(range(suite_size(suite)))


__all__ = [
    "ABILITIES",
    "SUITES",
    "RouteSpec",
    "Segment",
    "ScenarioEvent",
    "make_route",
    "route_family",
    "FAMILIES",
    "suite_size",
    "suite_route_ids",
    "suite_seeds",
    "RAMP_LENGTH",
    "EXIT_LENGTH",
]
