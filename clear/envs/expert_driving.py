"""One expert episode as prep records it: the privileged expert drives a route, its samples get their labels.

The expert is the env's own (``expert_action()``): highway-env's ``clear.envs.expert``, CARLA's route
expert ``clear.envs.route_expert``. Each sample holds the camera image, speed, navigation, prompt, the
future path / speed waypoint labels, language targets (the expert's commentary, a templated VQA pair) and
the other vehicles' future positions (for the open-loop collision metric).

Expert episodes that fail (a collision, leaving the road, leaving the route) are not used as they are: the
samples whose label horizon reaches the failure are dropped (``clean_label_steps``), the earlier ones are
kept. Why frames and not whole episodes: a sample's targets are only the expert's next ``labels.horizon_s``
seconds / ``labels.horizon_m`` metres, so a sample whose horizon ends before the failure is ordinary
expert driving, while a sample whose horizon reaches it would teach driving into the collision. Nothing
after the first failure is kept.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from clear.envs.controller import world_to_ego
from clear.envs.labels import LabelConfig, clean_label_steps, episode_labels
from clear.envs.language import commentary, random_vqa

if TYPE_CHECKING:  # annotations only: importing it needs nothing of CARLA, but keep these imports light
    from clear.envs import DriveEnv
    from clear.envs.carla.env import CarlaDriveEnv

OPEN_LOOP_HORIZONS_S = (1.0, 2.0, 3.0)  # L2 and collision are reported at these horizons
MAX_LOGGED_VEHICLES = 8
# Infractions that mean the expert's own driving failed: samples whose labels reach one are dropped.
# Blocked and timeout are not among them: a waiting or slow expert is real (stopped / slow) driving.
# A sample whose label horizon reaches one of these is dropped. The traffic rules (CARLA's red lights and
# stop signs, and pedestrians) count on the backends that have them; highway-env's episodes never do.
FAILURE_INFRACTIONS = (
    "collision_vehicle",
    "collision_layout",
    "route_deviation",
    "collision_pedestrian",
    "red_light",
    "stop_sign",
)


class ExpertDrivingConfig(Protocol):
    """What ``drive_route`` reads of the prep config."""

    seed: int
    max_steps_per_route: int  # policy steps per route at most
    sample_every: int  # keep every n-th policy step as a sample
    labels: LabelConfig


def _failures(env: DriveEnv | CarlaDriveEnv) -> int:
    return sum(env.metrics.infractions.get(name, 0) for name in FAILURE_INFRACTIONS)


def drive_route(env: DriveEnv | CarlaDriveEnv, route_id: int, config: ExpertDrivingConfig) -> tuple[list[dict], dict]:
    """One expert episode on ``route_id``: (its clean samples with labels attached, the episode's record).

    The record says how the episode ended and how many samples were dropped because their label horizon
    reaches a failure of the expert (see the module docstring).
    """
    rng = np.random.default_rng([config.seed, route_id])
    obs, _ = env.reset(seed=config.seed * 100_003 + route_id, options={"route_id": route_id})
    pending = []  # (step index, observation, language) — labels need the future, so they come last
    tracks = VehicleTracks()
    termination, failed_at = "max_steps", None
    for step in range(config.max_steps_per_route):
        action = env.expert_action()
        tracks.record(env)
        if step % config.sample_every == 0:
            question, answer = random_vqa(env.privileged_state(), rng)
            pending.append((step, obs, commentary(env.expert_reason), question, answer))
        before = _failures(env)
        obs, _, terminated, truncated, info = env.step(action)
        if _failures(env) > before:  # counted per event, so this also holds if the episode goes on
            failed_at = step
            termination = info.get("episode_metrics", {}).get("termination", "failure")
            break
        if terminated or truncated:
            termination = info["episode_metrics"]["termination"]
            break
    tracks.record(env)
    trajectory, step_frames = env.trajectory, env.step_frames
    if failed_at is not None:  # labels end at the failure's frame; only horizons that end before it count
        trajectory = trajectory[: step_frames[failed_at + 1] + 1]
        step_frames = step_frames[: failed_at + 1]
        clean = clean_label_steps(trajectory, step_frames, config.labels)
        kept = [item for item in pending if clean[item[0]]]
    else:
        kept = pending
    record = {
        "route_id": route_id,
        "termination": termination,
        "failed": failed_at is not None,
        "steps": len(env.step_frames) - 1,
        "samples": len(kept),
        "samples_dropped": len(pending) - len(kept),
    }
    labels = episode_labels(trajectory, step_frames, config.labels)
    horizons = [int(round(h * env.config.policy_frequency)) for h in OPEN_LOOP_HORIZONS_S]
    rows = []
    for step, o, comment, question, answer in kept:
        path, speed = labels[step]
        pose = env.trajectory[env.step_frames[step]]
        others = tracks.future_positions(step, horizons, np.array(pose[1:3]), pose[3])
        rows.append(
            {
                "image": o["image"].tobytes(),
                "speed": float(o["speed"][0]),
                "target_points": o["target_points"].ravel().tolist(),
                "command": int(o["command"]),
                "speed_limit": float(o["speed_limit"][0]),
                "prompt": o["prompt"],
                "path": path.astype(np.float32).ravel().tolist(),
                "speed_waypoints": speed.astype(np.float32).ravel().tolist(),
                "vehicles_future": others.astype(np.float32).ravel().tolist(),
                "commentary": comment,
                "question": question,
                "answer": answer,
                "route_id": route_id,
                "step": step,
            }
        )
    return rows, record


class VehicleTracks:
    """World positions of the other vehicles at every policy step, for the open-loop collision metric."""

    def __init__(self, max_vehicles: int = MAX_LOGGED_VEHICLES, radius: float = 50.0):
        self.steps: list[dict[int, np.ndarray]] = []
        self.max_vehicles, self.radius = max_vehicles, radius

    def record(self, env) -> None:
        self.steps.append(env.other_vehicle_positions())

    def future_positions(self, step: int, horizons: list[int], position: np.ndarray, heading: float) -> np.ndarray:
        """(V, H, 2) ego-frame positions at step + h of the vehicles near the ego at ``step``."""
        now = self.steps[step]
        near = sorted(now, key=lambda i: np.linalg.norm(now[i] - position))
        near = [i for i in near if np.linalg.norm(now[i] - position) < self.radius][: self.max_vehicles]
        out = np.full((self.max_vehicles, len(horizons), 2), np.nan)
        for row, vid in enumerate(near):
            for col, h in enumerate(horizons):
                later = self.steps[step + h] if step + h < len(self.steps) else {}
                if vid in later:
                    out[row, col] = world_to_ego(later[vid], position, heading)
        return out


def expert_summary(shards: list[dict]) -> dict:
    """How the expert's episodes ended and what their failures cost in samples (for the manifest)."""
    episodes = [record for entry in shards for record in entry["episodes"]]
    endings: dict[str, int] = {}
    for record in episodes:
        endings[record["termination"]] = endings.get(record["termination"], 0) + 1
    failed = [record for record in episodes if record["failed"]]
    return {
        "episodes": len(episodes),
        "failed_episodes": len(failed),
        "failed_route_ids": sorted(record["route_id"] for record in failed),
        "samples_dropped": sum(record["samples_dropped"] for record in episodes),
        "samples_kept_from_failed": sum(record["samples"] for record in failed),
        "terminations": dict(sorted(endings.items())),
        "rule": "samples whose label horizon reaches a failure ("
        + ", ".join(FAILURE_INFRACTIONS)
        + ") are dropped; nothing after the first failure is kept",
    }
