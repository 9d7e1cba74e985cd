"""A route-following expert driver from backend-neutral inputs: the CARLA backend's expert.

Why not PDM-Lite (the expert SimLingo's data comes from): it is carla_garage's code, not a library, and
needs the Leaderboard's scenario runner. This expert is the simpler rule set CARLA's own ``BasicAgent``
follows, on the project's IDM (``clear.envs.idm``), so that prep can label CARLA routes and the evaluate
stage has an expert row on CARLA. It reads one ``RouteView`` per step, which the backend fills from its
ground truth (``CarlaDriveEnv.route_view``):

* Lateral: the route's centreline at the waypoint anchors (the route planner already placed the lane
  changes the route needs). Where the route turns away before an anchor's distance (a junction turn),
  the anchor takes the lateral offset of the farthest route point still ahead, clipped to the action
  space's bound.
* Longitudinal: IDM towards the posted limit behind the lead vehicle in the ego's lane (on the route's
  lanes), and towards a standing obstacle at the next stop line it must stop at: a red light's it can
  still stop before (at full braking), an amber light's it can stop before at comfortable braking
  (decided once per amber phase), and a stop sign's until it has stood still once before that sign.

What it does not do (PDM-Lite does): yield to crossing traffic at junctions without lights, predict other
vehicles' paths, react to pedestrians, check gaps before the planned lane changes. On a sharp junction
turn the fixed-x anchors cut the corner only as far as the lateral bound allows (untested: the fake road
is straight). Two stop signs with overlapping areas cost one infraction (the rule judges the second only
once the ego is inside its area). Its scores on a real
CARLA server are not measured (no server on the development machine).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clear.envs.idm import A_MAX, B_COMFORT, B_MAX, JAM_GAP, idm_acceleration

STOP_MARGIN = 1.0  # the front bumper halts this far before a stop line [m]
RED_OVERSHOOT_M = 1.0  # a red light is still stopped for if full braking halts the front this far past it [m]


@dataclass(frozen=True)
class RouteView:
    """What the route expert sees at one step (ego frame: x forward, y left; metres, m/s)."""

    path: np.ndarray  # (N, 2) the route's centreline from the ego's progress on, ego frame
    speed: float  # the ego's speed
    speed_limit: float  # the posted limit where the ego is
    lead_gap: float | None  # bumper to bumper to the lead vehicle in the ego's lane; None: none
    lead_speed: float  # the lead's speed along the ego's heading (0 without a lead)
    stop_distance: float | None  # front bumper to the next stop line the ego must stop at; None: none
    stop_reason: str = ""  # why it must stop there ("red light", "stop sign"), IL commentary


def anchors_on_path(path: np.ndarray, anchors_x: np.ndarray, lateral_limit: float) -> np.ndarray:
    """The path's lateral offset at each anchor's forward distance (see the module docstring)."""
    ahead = np.asarray(path, dtype=float)
    ahead = ahead[ahead[:, 0] > 0.0]
    if len(ahead) == 0:
        return np.zeros(len(anchors_x))
    # The part of the path that keeps moving forward: a turn's far side folds back in x.
    forward = np.maximum.accumulate(ahead[:, 0])
    keep = np.concatenate([[True], ahead[1:, 0] > forward[:-1]])
    xs, ys = ahead[keep, 0], ahead[keep, 1]
    lateral = np.interp(anchors_x, np.concatenate([[0.0], xs]), np.concatenate([[0.0], ys]))
    return np.clip(lateral, -lateral_limit, lateral_limit)


def longitudinal(view: RouteView) -> tuple[float, str]:
    """(acceleration [m/s^2], reason): IDM behind the lead, capped by IDM behind the stop line.

    The stop line is a standing lead placed JAM_GAP beyond the halt point, so IDM (which settles JAM_GAP
    behind its lead) halts the front bumper STOP_MARGIN before the line: the point ``must_stop_for_amber``
    and ``must_stop_for_amber`` reason about.
    """
    desired = max(view.speed_limit, 1.0)
    accel = idm_acceleration(view.speed, desired, view.lead_gap, view.lead_speed)
    reason = "brake for lead" if view.lead_gap is not None and accel < -1.0 else "follow"
    if view.stop_distance is not None:
        gap = max(view.stop_distance - STOP_MARGIN + JAM_GAP, 0.1)
        stop = idm_acceleration(view.speed, desired, gap, 0.0)
        if stop < accel:
            accel, reason = stop, view.stop_reason or "stop"
    return float(np.clip(accel, -B_MAX, A_MAX + 1.5)), reason


def stopping_distance(speed: float, deceleration: float) -> float:
    return speed * speed / (2 * deceleration)


def must_stop_for_red(distance: float, speed: float) -> bool:
    """A red light: stop unless even full braking would carry the front bumper more than RED_OVERSHOOT_M
    past the line (the Leaderboard counts the tail crossing it, so a short overshoot is still no run)."""
    return stopping_distance(speed, B_MAX) <= distance + RED_OVERSHOOT_M


def must_stop_for_amber(distance: float, speed: float) -> bool:
    """An amber light: stop if the halt point can be reached at comfortable braking, else drive through.
    The caller decides once per amber phase, so the choice does not flip while braking."""
    return stopping_distance(speed, B_COMFORT) < distance - STOP_MARGIN


def plan(
    view: RouteView, anchors_x: np.ndarray, lateral_limit: float, speed_kp: float
) -> tuple[np.ndarray, float, str]:
    """(lateral offsets at the anchors, commanded speed, reason): the waypoint command u_wp.

    The commanded speed is the speed the controller's P term turns into this acceleration, as the
    highway-env expert does (``PrivilegedExpert.plan``).
    """
    lateral = anchors_on_path(view.path, np.asarray(anchors_x, dtype=float), lateral_limit)
    accel, reason = longitudinal(view)
    return lateral, max(0.0, view.speed + accel / speed_kp), reason
