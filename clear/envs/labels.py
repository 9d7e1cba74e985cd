"""Future-pose labels for imitation learning, from a recorded expert rollout (SimLingo's targets).

For each policy step t, in the ego frame at t (x forward, y left):
- path waypoints: ``num_path`` points ``path_spacing`` metres apart along the path actually driven
  afterwards (geometric: independent of speed);
- speed waypoints: the ego's position at t + k * ``speed_dt`` for k = 1..num_speed (temporal: they
  encode the speed profile). The defaults cover 3 s.
Past the end of the rollout the last pose is extended along its heading at its last speed, so the
final steps of an episode still get full-length labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clear.envs.controller import world_to_ego


@dataclass
class LabelConfig:
    """Shape of the IL waypoint targets."""

    num_path: int = 20  # N_p path waypoints ...
    path_spacing: float = 1.0  # ... this many metres apart
    num_speed: int = 12  # N_w speed waypoints ...
    speed_dt: float = 0.25  # ... this many seconds apart (12 x 0.25 s = 3 s)


def _extend(trajectory: np.ndarray, seconds: float, metres: float) -> np.ndarray:
    """Append one pose far enough ahead (time and distance) along the last heading at the last speed."""
    t, x, y, heading, speed = trajectory[-1]
    reach = max(metres, speed * seconds) + 1.0
    dt = seconds + 1.0 if speed < 1e-3 else max(seconds + 1.0, reach / speed)
    dist = max(speed * dt, reach)
    tail = np.array([[t + dt, x + dist * np.cos(heading), y + dist * np.sin(heading), heading, speed]])
    return np.concatenate([trajectory, tail])


def future_waypoints(trajectory: np.ndarray, frame: int, config: LabelConfig) -> tuple[np.ndarray, np.ndarray]:
    """(path waypoints [N_p, 2], speed waypoints [N_w, 2]) for the pose at ``trajectory[frame]``.

    ``trajectory`` rows are (t, x, y, heading, speed) in the world frame, one per simulation frame.
    """
    traj = _extend(np.asarray(trajectory, dtype=float), config.num_speed * config.speed_dt,
                   config.num_path * config.path_spacing)
    t0, x0, y0, h0, _ = traj[frame]
    origin = np.array([x0, y0])
    future = traj[frame:]
    xy = future[:, 1:3]
    # Path: resample the driven polyline by arc length.
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    targets = config.path_spacing * np.arange(1, config.num_path + 1)
    if arc[-1] < targets[-1]:  # standing still to the end: the remaining path is along the heading
        arc = np.append(arc, targets[-1] + 1.0)
        xy = np.vstack([xy, origin + (targets[-1] + 1.0) * np.array([np.cos(h0), np.sin(h0)])])
    arc, unique = np.unique(arc, return_index=True)
    xy = xy[unique]
    path_world = np.stack([np.interp(targets, arc, xy[:, 0]), np.interp(targets, arc, xy[:, 1])], axis=-1)
    # Speed: positions at fixed future times.
    times = t0 + config.speed_dt * np.arange(1, config.num_speed + 1)
    speed_world = np.stack([np.interp(times, future[:, 0], future[:, 1]),
                            np.interp(times, future[:, 0], future[:, 2])], axis=-1)
    return world_to_ego(path_world, origin, h0), world_to_ego(speed_world, origin, h0)


def episode_labels(trajectory, step_frames, config: LabelConfig | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Labels for every policy step of an episode (``step_frames[i]`` = trajectory row of step i)."""
    config = config or LabelConfig()
    traj = np.asarray(trajectory, dtype=float)
    return [future_waypoints(traj, frame, config) for frame in step_frames]
