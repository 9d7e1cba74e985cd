"""CARLA sensor and criterion events -> the project's infraction names, scored by ``clear.envs.metrics``.

Why: a CARLA episode must be scored by the same code as a highway-env one (``EpisodeMetrics``: RC,
penalty product, LB2.0 minimum speed, outside-route-lanes share, Bench2Drive success), so CARLA's events
are translated into ``EpisodeMetrics`` infractions here and nothing else about scoring is CARLA-specific.

Names. The names ``metrics`` already has keep their meaning (``collision_vehicle``, ``collision_layout``
= LB2.0's static collision, ``speeding``, and the route-ending ``route_deviation`` / ``blocked`` /
``timeout``). CARLA has what highway-env lacks, so five LB2.0 penalties join them, with the values of
LB2.0's ``statistics_manager.PENALTY_VALUE_DICT`` (leaderboard-2.0 branch): pedestrian collision 0.5,
red light 0.7, stop sign 0.8, scenario timeout 0.7, failing to yield to an emergency vehicle 0.7. They
are not in ``metrics``, so they are defined here (``LB20_EXTRA_COEFFICIENTS``) and every coefficient
that ``metrics`` has is imported, never restated. ``EpisodeMetrics.summary`` only knows its own
coefficients, so ``carla_summary`` recomputes both driving scores with the extended sets through the same
``EpisodeMetrics.penalty_product``; everything else in the summary (success counts every infraction but
minimum speed, as Bench2Drive) is ``summary``'s own.

Collisions, as LB2.0's ``CollisionTest`` (scenario_runner leaderboard-2.0 ``atomic_criteria.py``):
the sensor's ``CollisionEvent.other_actor`` is first de-duplicated (``protocol.CollisionLog``: same actor
within 5 s, within 5 m of the last counted one, or the ego standing), then classified by its ``type_id``:
``static.*`` or ``traffic.*`` except sidewalks -> ``collision_layout``; ``vehicle.*`` ->
``collision_vehicle``; ``walker.*`` -> ``collision_pedestrian``; anything else (``static.sidewalk``, an
unknown or empty type) is a counted contact that LB2.0 does not penalise, so it blocks a double count
but adds no infraction. Static geometry has actor id 0: like LB2.0 it is never remembered as "the last
actor".

Leaving the road. Under ``leaderboard`` CARLA needs no ``protocol.return_to_lane``: its physics report
what the ego hits (a static collision) and LB2.0 counts off-road metres as outside route lanes, so
``lane_flags`` passes them to ``record_step`` that way. Under ``train`` (CaRL) off-road ends the
episode, with one ``collision_layout``, as ``protocol.contact_events`` does. Red lights and stop signs
come from a criterion that knows the map's trigger volumes, not from a sensor (red lights:
``red_lights.RedLightCriterion``, the Leaderboard's rule; stop signs: ``stop_signs.StopSignCriterion``,
scenario_runner's ``RunningStopTest`` rule): this module only counts them.

Which infractions end an episode (``ends_episode``). ``leaderboard`` (LB2.0): route deviation, blocked and
timeout; every other infraction is a penalty and the route goes on. ``train`` (CaRL, whose hard penalty
on "collision, red light/stop sign infraction" the CLEAR paper adopts and which terminates the episode):
those three plus every collision, red light and stop sign (``TRAIN_ENDING``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from clear.envs.metrics import LB20_COEFFICIENTS, PENALTY_COEFFICIENTS, ROUTE_ENDING, EpisodeMetrics
from clear.envs.protocol import PROTOCOLS, CollisionLog

# LB2.0 penalties that highway-env never has, so ``metrics`` has no coefficient for them.
LB20_EXTRA_COEFFICIENTS = {
    "collision_pedestrian": 0.5,
    "red_light": 0.7,
    "stop_sign": 0.8,
    "scenario_timeout": 0.7,
    "yield_emergency_vehicle": 0.7,
}
CARLA_PENALTY_COEFFICIENTS = {**PENALTY_COEFFICIENTS, **LB20_EXTRA_COEFFICIENTS}  # our DS (speeding included)
CARLA_LB20_COEFFICIENTS = {**LB20_COEFFICIENTS, **LB20_EXTRA_COEFFICIENTS}  # LB2.0's own penalty set
COLLISIONS = ("collision_vehicle", "collision_pedestrian", "collision_layout")
# Under ``train`` (CaRL) these end the episode too, besides ``ROUTE_ENDING`` (see the module docstring).
TRAIN_ENDING = (*COLLISIONS, "red_light", "stop_sign")
# Infractions a criterion reports (not the collision sensor), each counted once per report.
CRITERION_EVENTS = ("red_light", "stop_sign", "scenario_timeout", "yield_emergency_vehicle", *ROUTE_ENDING)
ROAD_EDGE_MARKINGS = ("Curb", "Grass")  # carla.LaneMarkingType names that bound the road, not a lane
STATIC_ACTOR_ID = 0  # CARLA's id for map geometry (buildings, poles, fences)


def collision_infraction(type_id: str) -> str | None:
    """The infraction a collision with an actor of ``type_id`` is, or None where LB2.0 penalises none."""
    if ("static" in type_id or "traffic" in type_id) and "sidewalk" not in type_id:
        return "collision_layout"
    if "vehicle" in type_id:
        return "collision_vehicle"
    if "walker" in type_id:
        return "collision_pedestrian"
    return None


def new_episode_metrics(route_length: float, dt: float, protocol: str) -> EpisodeMetrics:
    """``EpisodeMetrics`` for a CARLA episode: its own infraction counters plus the CARLA-only ones."""
    _check_protocol(protocol)
    metrics = EpisodeMetrics(route_length=route_length, dt=dt, protocol=protocol)
    for name in LB20_EXTRA_COEFFICIENTS:
        metrics.infractions[name] = 0
    return metrics


def carla_summary(metrics: EpisodeMetrics, termination: str) -> dict[str, Any]:
    """``metrics.summary`` with both driving scores over the CARLA penalty sets (see module docstring)."""
    missing = [name for name in LB20_EXTRA_COEFFICIENTS if name not in metrics.infractions]
    if missing:
        raise ValueError(f"metrics have no counters for {missing}: build them with new_episode_metrics")
    summary = metrics.summary(termination)
    rc = metrics.route_completion
    summary["driving_score"] = rc * metrics.penalty_product(CARLA_LB20_COEFFICIENTS)
    summary["driving_score_extended"] = rc * metrics.penalty_product(CARLA_PENALTY_COEFFICIENTS)
    return summary


def ends_episode(infraction: str, protocol: str) -> bool:
    """Does this infraction end the episode? ``leaderboard``: route deviation, blocked, timeout (LB2.0);
    ``train`` (CaRL): also every collision, red light and stop sign (``TRAIN_ENDING``)."""
    _check_protocol(protocol)
    return infraction in ROUTE_ENDING or (protocol == "train" and infraction in TRAIN_ENDING)


def lane_flags(on_route_lane: bool, on_driving_lane: bool, protocol: str) -> tuple[bool, bool]:
    """(on_route, off_road) for ``EpisodeMetrics.record_step`` from the map's lane under the ego.

    ``leaderboard``: off-road metres are outside-route-lane metres (LB2.0), never ``off_road``;
    ``train``: off-road is reported, and the caller ends the episode with a ``collision_layout``.
    """
    _check_protocol(protocol)
    off_road = protocol == "train" and not on_driving_lane
    return bool(on_route_lane and on_driving_lane), off_road


def crossed_road_edge(crossed_lane_markings: Iterable[Any]) -> bool:
    """Did a ``LaneInvasionEvent`` cross a road edge (curb, grass) rather than a lane line?

    A hint to look the ego's lane up on the map this frame (crossing an edge back onto the road reads
    the same); ``carla.LaneMarking.type`` is an enum whose ``name`` is compared, so no carla import.
    """
    for marking in crossed_lane_markings:
        kind = getattr(marking, "type", marking)
        if getattr(kind, "name", str(kind)) in ROAD_EDGE_MARKINGS:
            return True
    return False


@dataclass
class CarlaInfractions:
    """One episode's CARLA events counted into ``metrics`` (build it with ``new_episode_metrics``)."""

    metrics: EpisodeMetrics
    log: CollisionLog = field(default_factory=CollisionLog)
    # One stand-in object per actor id: CollisionLog tells contact partners apart by identity.
    _partners: dict[int, object] = field(default_factory=dict)

    def tick(self, time: float, ego_location: np.ndarray) -> None:
        """Every simulation frame, as LB2.0's criterion updates: forget old collision places and actors."""
        self.log.tick(time, np.asarray(ego_location, dtype=float))

    def collision(
        self, other_id: int, other_type_id: str, time: float, ego_location: np.ndarray, ego_speed: float
    ) -> str | None:
        """A ``CollisionEvent`` (``other_actor.id``, ``other_actor.type_id``): the infraction counted, or None."""
        static = other_id == STATIC_ACTOR_ID
        partner = object() if static else self._partners.setdefault(other_id, object())
        remembered = self.log.last_other
        # CollisionLog is typed for highway-env vehicles but only compares partners by identity.
        if not self.log.register(cast(Any, partner), time, np.asarray(ego_location, dtype=float), ego_speed):
            return None
        if static:  # LB2.0 keeps the last actor id across a hit on map geometry (id 0)
            self.log.last_other = remembered
        name = collision_infraction(other_type_id)
        if name is not None:
            self.metrics.add_infraction(name)
        return name

    def event(self, name: str) -> None:
        """A criterion's infraction (red light, stop sign, ..., or a route-ending one), counted once."""
        if name not in CRITERION_EVENTS:
            raise ValueError(f"unknown CARLA criterion event {name!r}; expected one of {', '.join(CRITERION_EVENTS)}")
        self.metrics.add_infraction(name)


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r} is not one of {', '.join(PROTOCOLS)}")
