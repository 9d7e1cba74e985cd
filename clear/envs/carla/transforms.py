"""CARLA world frame <-> the project's ego frame, and CARLA's control signs.

Frames:

* CARLA world (Unreal): left-handed, x forward, y right, z up, metres; ``Rotation.yaw`` in degrees,
  positive yaw turns from +x toward +y (clockwise seen from above).
* Project ego frame (``clear.envs.controller``, ISO 8855): x forward, y **left**, z up, metres, headings
  in radians, positive turns left. Waypoints, anchors, navigation targets and the controller's path all
  use it; this module matches ``controller.world_to_ego`` / ``ego_to_world`` exactly.

Why the controller's functions are reused for x, y: highway-env's world has the same handedness as
CARLA's (y points to the right of x, "y down" on screen, and a heading is positive toward +y), so the
CARLA conversion *is* the controller's with ``heading = radians(yaw)``. One definition means the CARLA
backend and the highway-env backend can never disagree on a sign. z is up in both frames (the ego frame
is right-handed, so only y flips), and the transform is planar: the ego's pitch and roll are ignored
(on a 10 % grade, x is off by 0.5 %), as the planner and controller work on the ground plane.
"""

from __future__ import annotations

import math

import numpy as np

from clear.envs import controller


def world_to_ego(points: np.ndarray, ego_location: np.ndarray, ego_yaw_deg: float) -> np.ndarray:
    """CARLA world points (..., 2) or (..., 3) -> ego frame (x forward, y left, z up), same shape.

    ``ego_location``: the ego's CARLA location (x, y) or (x, y, z); z is needed for 3-D points.
    """
    p = np.asarray(points, dtype=float)
    origin = np.asarray(ego_location, dtype=float)
    xy = controller.world_to_ego(p[..., :2], origin[:2], math.radians(ego_yaw_deg))
    return _with_z(xy, p, origin, sign=-1.0)


def ego_to_world(points: np.ndarray, ego_location: np.ndarray, ego_yaw_deg: float) -> np.ndarray:
    """Ego frame points (x forward, y left[, z up]) -> CARLA world, the inverse of ``world_to_ego``."""
    p = np.asarray(points, dtype=float)
    origin = np.asarray(ego_location, dtype=float)
    xy = controller.ego_to_world(p[..., :2], origin[:2], math.radians(ego_yaw_deg))
    return _with_z(xy, p, origin, sign=1.0)


def yaw_to_ego(yaw_deg: np.ndarray | float, ego_yaw_deg: float) -> np.ndarray:
    """CARLA yaws [deg] of other actors -> their headings in the ego frame [rad], left positive, in (-pi, pi]."""
    relative = -np.radians(np.asarray(yaw_deg, dtype=float) - ego_yaw_deg)  # CARLA's +yaw turns right
    return np.pi - np.mod(np.pi - relative, 2.0 * np.pi)


def steer_angle_to_carla(angle_left_rad: float, max_steer_deg: float) -> float:
    """A front-wheel angle in the project's sign (left positive, radians) -> CARLA ``VehicleControl.steer``.

    CARLA's steer is in [-1, 1], positive turns **right**, and 1 means the vehicle's own maximum wheel
    angle (``vehicle.get_physics_control().wheels[0].max_steer_angle``, degrees), so both the sign and
    the scale differ from the project's normalised steer.
    """
    if not max_steer_deg > 0:
        raise ValueError(f"max_steer_deg must be > 0, got {max_steer_deg}")
    return float(np.clip(-math.degrees(angle_left_rad) / max_steer_deg, -1.0, 1.0))


def eta_to_pedals(eta: float) -> tuple[float, float]:
    """The controller's merged pedal eta in [-1, 1] -> CARLA (throttle, brake), each in [0, 1], one of them 0."""
    eta = float(np.clip(eta, -1.0, 1.0))
    return (eta, 0.0) if eta >= 0 else (0.0, -eta)


def _with_z(xy: np.ndarray, points: np.ndarray, origin: np.ndarray, sign: float) -> np.ndarray:
    """Append z (shifted by the ego's z: ``sign`` -1 into the ego frame, +1 back) for 3-D points."""
    if points.shape[-1] == 2:
        return xy
    if points.shape[-1] != 3:
        raise ValueError(f"points must have 2 or 3 coordinates in their last axis, got shape {points.shape}")
    if origin.shape[-1] != 3:
        raise ValueError("3-D points need a 3-D ego location (x, y, z)")
    return np.concatenate([xy, points[..., 2:3] + sign * origin[2]], axis=-1)
