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
* Longitudinal: IDM towards the posted limit behind the lead vehicle in the ego's lane, and towards a
  standing obstacle at the next stop line it must stop at: a red light's, an amber light's it can still
  stop before, a stop sign's until it has stopped there once.

What it does not do (PDM-Lite does): yield to crossing traffic at junctions without lights, predict other
vehicles' paths, react to pedestrians, check gaps before the planned lane changes. Its scores on a real
CARLA server are not measured (no server on the development machine).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clear.envs.idm import A_MAX, B_COMFORT, B_MAX, idm_acceleration

STOP_MARGIN = 1.0  # stop this far before the line [m]: the front bumper must not reach it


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
    """(acceleration [m/s^2], reason): IDM behind the lead, capped by the stop line's IDM."""
    desired = max(view.speed_limit, 1.0)
    accel = idm_acceleration(view.speed, desired, view.lead_gap, view.lead_speed)
    reason = "brake for lead" if view.lead_gap is not None and accel < -1.0 else "follow"
    if view.stop_distance is not None:  # the stop line as a standing lead
        stop = idm_acceleration(view.speed, desired, max(view.stop_distance - STOP_MARGIN, 0.1), 0.0)
        if stop < accel:
            accel, reason = stop, view.stop_reason or "stop"
    return float(np.clip(accel, -B_MAX, A_MAX + 1.5)), reason


def must_stop_for_amber(distance: float, speed: float) -> bool:
    """An amber light: stop if the line can be reached at comfortable braking, else drive through."""
    return distance - STOP_MARGIN > speed * speed / (2 * B_COMFORT)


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
