"""Future-pose labels for imitation learning, from a recorded expert rollout (SimLingo's targets).

For each policy step t, in the ego frame at t (x forward, y left):
- path waypoints: ``num_path`` points ``path_spacing`` metres apart along the path actually driven
  afterwards (geometric: independent of speed);
- speed waypoints: the ego's position at t + k * ``speed_dt`` for k = 1..num_speed (temporal: they
  encode the speed profile). The defaults cover 3 s.

Past the end of the rollout the two kinds are continued differently, because they mean different things:
- speed waypoints (time): the last pose moves on at its *last speed* along its heading, so an ego that
  ended stopped keeps standing (zero displacement) and a slow one stays slow. Inventing motion here
  would teach the model to drive off where the expert stood still;
- path waypoints (geometry): the driven polyline is continued along the last heading by the missing
  distance, so a stopped ego still gets the path ahead of it (where it would go), as SimLingo's
  geometric path does.
Episodes that end in a failure (collision, off-road) are not labelled past it: ``clean_label_steps``
says which steps have a label horizon that ends before the failure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clear.config import check
from clear.envs.controller import world_to_ego


@dataclass
class LabelConfig:
    """Shape of the IL waypoint targets."""

    num_path: int = 20  # N_p path waypoints ...
    path_spacing: float = 1.0  # ... this many metres apart
    num_speed: int = 12  # N_w speed waypoints ...
    speed_dt: float = 0.25  # ... this many seconds apart (12 x 0.25 s = 3 s)

    @property
    def horizon_s(self) -> float:
        """Time the speed waypoints cover [s]."""
        return self.num_speed * self.speed_dt

    @property
    def horizon_m(self) -> float:
        """Distance the path waypoints cover [m]."""
        return self.num_path * self.path_spacing

    def validate(self) -> None:
        """Keys are named relative to this config; the stage holding it adds ``labels.``."""
        check(self, "num_path", "num_speed", ge=1)
        check(self, "path_spacing", "speed_dt", gt=0)


def _extend(trajectory: np.ndarray, seconds: float) -> np.ndarray:
    """Append one pose ``seconds`` + 1 s after the last one, moved at the last speed along the last heading.

    Constant last speed (not a minimum reach): a stopped ego stays where it is, a slow one stays slow.
    """
    t, x, y, heading, speed = trajectory[-1]
    dt = seconds + 1.0
    dist = max(float(speed), 0.0) * dt
    tail = np.array([[t + dt, x + dist * np.cos(heading), y + dist * np.sin(heading), heading, speed]])
    return np.concatenate([trajectory, tail])


def future_waypoints(trajectory: np.ndarray, frame: int, config: LabelConfig) -> tuple[np.ndarray, np.ndarray]:
    """(path waypoints [N_p, 2], speed waypoints [N_w, 2]) for the pose at ``trajectory[frame]``.

    ``trajectory`` rows are (t, x, y, heading, speed) in the world frame, one per simulation frame.
    """
    traj = np.asarray(trajectory, dtype=float)
    t0, x0, y0, h0, _ = traj[frame]
    origin = np.array([x0, y0])
    future = _extend(traj, config.horizon_s)[frame:]
    # Path: resample the driven polyline by arc length; continue it along the last heading if short.
    xy = traj[frame:, 1:3]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    targets = config.path_spacing * np.arange(1, config.num_path + 1)
    missing = targets[-1] + 1.0 - arc[-1]
    if missing > 0:
        heading = traj[-1, 3]
        xy = np.vstack([xy, xy[-1] + missing * np.array([np.cos(heading), np.sin(heading)])])
        arc = np.append(arc, arc[-1] + missing)
    arc, unique = np.unique(arc, return_index=True)
    xy = xy[unique]
    path_world = np.stack([np.interp(targets, arc, xy[:, 0]), np.interp(targets, arc, xy[:, 1])], axis=-1)
    # Speed: positions at fixed future times.
    times = t0 + config.speed_dt * np.arange(1, config.num_speed + 1)
    speed_world = np.stack(
        [np.interp(times, future[:, 0], future[:, 1]), np.interp(times, future[:, 0], future[:, 2])], axis=-1
    )
    return world_to_ego(path_world, origin, h0), world_to_ego(speed_world, origin, h0)


def episode_labels(trajectory, step_frames, config: LabelConfig | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Labels for every policy step of an episode (``step_frames[i]`` = trajectory row of step i)."""
    config = config or LabelConfig()
    traj = np.asarray(trajectory, dtype=float)
    return [future_waypoints(traj, frame, config) for frame in step_frames]


def clean_label_steps(trajectory, step_frames, config: LabelConfig) -> list[bool]:
    """Per policy step: does its label horizon end before the episode's last recorded pose?

    For an episode that ended in a failure (the last pose is the collision / off-road frame), a step's
    labels are clean only if both horizons are covered by real driving before the failure: the speed
    waypoints' time (t + ``horizon_s`` <= t_fail) and the path waypoints' distance (the ego drove at
    least ``horizon_m`` before the failure). Otherwise its labels would encode driving into the
    failure (or extrapolate past it).
    """
    traj = np.asarray(trajectory, dtype=float)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(traj[:, 1:3], axis=0), axis=1))])
    t_end, arc_end = traj[-1, 0], arc[-1]
    return [
        bool(traj[f, 0] + config.horizon_s <= t_end + 1e-9 and arc[f] + config.horizon_m <= arc_end + 1e-9)
        for f in step_frames
    ]
