"""The paper's qualitative figure as a video: the VLA's plan next to the residual-corrected waypoints.

Recording goes through the same pool / episode runner as evaluation (an in-process pool of one env):
- ``PlanCarryingPolicy`` wraps a VLA-based acting policy and appends the VLA plan u_hat to every env
  action, so the env learns what the policy planned as well as what it executes;
- ``PlanOverlayEnv`` is the driving env that splits such an action, executes the command, and renders
  each step's camera view with the plan (yellow, larger) and the executed waypoint command (red) drawn
  at the anchors. At the end of an episode it writes its frames to ``record_dir`` (one ``.npz`` per episode).
For the IL row the executed command is the plan clipped to the waypoint box, so both marks coincide;
under a direct-control policy only the plan is drawn (its command is (steer, eta), not waypoints).
``compose_video`` stacks the episodes of several policies on one route (paper: pretrained plan in the
first row, residual-corrected in the second) and writes one GIF/MP4 via ``recording.write_video``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from clear.atomic import atomic_output
from clear.envs.camera import WAYPOINT_COLORS
from clear.envs.drive_env import DriveEnvConfig
from clear.envs.highway_drive import DriveEnv
from clear.envs.recording import write_video
from clear.models.policies import BASE_PLAN

CAPTION_HEIGHT = 16  # px of the label bar above each panel
CAPTION_FONT_SIZE = 16
PLAN_COLOR = WAYPOINT_COLORS["base"]  # the VLA's plan u_hat
COMMAND_COLOR = WAYPOINT_COLORS["plan"]  # the executed command u_wp (plan + residual)


class PlanCarryingPolicy:
    """An acting policy whose env actions carry the VLA plan behind them: [command, u_hat]."""

    def __init__(self, policy: Any):
        self.policy = policy

    def encode(self, observations: Sequence[Any]) -> Any:
        return self.policy.encode(observations)

    def act(self, features: Any, deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        return self.policy.act(features, deterministic)

    def value(self, features: Any) -> Tensor:
        return self.policy.value(features)

    def env_actions(self, features: dict[str, Tensor], actions: Tensor) -> list[np.ndarray]:
        plans = features[BASE_PLAN].detach().cpu().numpy().astype(np.float32)
        commands = self.policy.env_actions(features, actions)
        return [np.concatenate([np.asarray(c, dtype=np.float32), p]) for c, p in zip(commands, plans, strict=True)]


class PlanOverlayEnv(DriveEnv):
    """The driving env taking [command, u_hat] actions and recording frames with both drawn."""

    def __init__(self, config: DriveEnvConfig, record_dir: str | Path, tag: str):
        super().__init__(config, render_mode="rgb_array")
        self.record_dir, self.tag = Path(record_dir), tag
        self.command_size = int(self.action_space.shape[0])
        self.plan_size = len(self.anchors_x) + 1
        self.frames: list[np.ndarray] = []
        self.episode_seed: int | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = super().reset(seed=seed, options=options)
        self.frames, self.episode_seed = [], seed
        return obs, info

    def step(self, action: Any):
        values = np.asarray(action, dtype=np.float64).reshape(-1)
        if values.size != self.command_size + self.plan_size:
            raise ValueError(
                f"PlanOverlayEnv takes [command ({self.command_size}), VLA plan ({self.plan_size})], "
                f"got {values.size} values: wrap the policy in PlanCarryingPolicy"
            )
        command, plan = values[: self.command_size], values[self.command_size :]
        self.frames.append(self._overlay(plan, command))  # the state the plan was made in
        obs, reward, terminated, truncated, info = super().step(command)
        if terminated or truncated:
            self.frames.append(self._overlay(None, None))
            self._save(info["episode_metrics"])
        return obs, reward, terminated, truncated, info

    def _overlay(self, plan: np.ndarray | None, command: np.ndarray | None) -> np.ndarray:
        image = self.camera.render(self.road, self.ego, self.config.simulation_frequency)
        if plan is not None:
            points = np.stack([self.anchors_x, plan[:-1]], axis=-1)
            # Drawn larger than the command: where the two coincide (the IL row) a yellow rim stays visible.
            image = self.camera.draw_waypoints(image, self.ego, points, PLAN_COLOR, radius=2)
        if command is not None and self.config.action_space == "waypoint":
            # The executed command as the env clips it, drawn after (over) the plan.
            executed = self._validate_action(command)
            points = np.stack([self.anchors_x, executed[:-1]], axis=-1)
            image = self.camera.draw_waypoints(image, self.ego, points, COMMAND_COLOR)
        return image

    def _save(self, metrics: dict) -> Path:
        route = self._route()
        path = self.record_dir / episode_file(self.tag, route.suite, route.route_id, self.episode_seed)
        with atomic_output(path, suffix=".npz") as tmp:
            np.savez_compressed(
                tmp,
                frames=np.stack(self.frames),
                driving_score=float(metrics["driving_score"]),
                termination=str(metrics["termination"]),
            )
        return path


def episode_file(tag: str, suite: str, route_id: int, seed: int | None) -> str:
    return f"{tag}__{suite}__{route_id:04d}__{seed}.npz"


@dataclass(frozen=True)
class PlanOverlayEnvFactory:
    """Picklable ``index -> PlanOverlayEnv`` builder (the pool's env factory for recording)."""

    config: DriveEnvConfig
    record_dir: str
    tag: str

    def __call__(self, index: int) -> PlanOverlayEnv:
        return PlanOverlayEnv(self.config, self.record_dir, self.tag)


@dataclass(frozen=True)
class Panel:
    """One policy's recorded episode of a route."""

    label: str
    frames: np.ndarray  # (T, H, W, 3) uint8
    driving_score: float
    termination: str


def read_panel(path: str | Path, label: str) -> Panel:
    with np.load(path) as data:
        return Panel(label, data["frames"], float(data["driving_score"]), str(data["termination"]))


def subsample(panels: Sequence[Panel], max_frames: int) -> tuple[list[Panel], int]:
    """(panels showing every k-th step, k): the longest at most ``max_frames`` frames long."""
    length = max(len(p.frames) for p in panels)
    stride = max(1, math.ceil(length / max_frames))
    return [replace(p, frames=p.frames[::stride]) for p in panels], stride


def _caption(text: str, width: int) -> np.ndarray:
    """A black bar ``CAPTION_HEIGHT`` px high with ``text`` in white (cut at the bar's width)."""
    import pygame

    pygame.font.init()
    rendered = pygame.font.Font(None, CAPTION_FONT_SIZE).render(text, True, (255, 255, 255), (0, 0, 0))
    text_image = pygame.surfarray.array3d(rendered).transpose(1, 0, 2)[:CAPTION_HEIGHT, : width - 4]
    bar = np.zeros((CAPTION_HEIGHT, width, 3), dtype=np.uint8)
    top = (CAPTION_HEIGHT - text_image.shape[0]) // 2
    bar[top : top + text_image.shape[0], 4 : 4 + text_image.shape[1]] = text_image
    return bar


def compose_frames(panels: Sequence[Panel], scale: int = 2) -> list[np.ndarray]:
    """Panels stacked top to bottom, each scaled up ``scale`` x (nearest neighbour) under a caption (its
    label, DS and how the episode ended); the shorter episodes hold their last frame."""
    if not panels:
        raise ValueError("no recorded episodes to compose")
    length = max(len(p.frames) for p in panels)
    width = panels[0].frames.shape[2] * scale
    captions = [_caption(f"{p.label}: DS {p.driving_score:.1f}, {p.termination}", width) for p in panels]
    frames = []
    for t in range(length):
        rows = []
        for panel, caption in zip(panels, captions, strict=True):
            image = panel.frames[min(t, len(panel.frames) - 1)]
            rows += [caption, image.repeat(scale, axis=0).repeat(scale, axis=1)]
        frames.append(np.ascontiguousarray(np.concatenate(rows, axis=0)))
    return frames


def compose_video(panels: Sequence[Panel], path: str | Path, fps: int, scale: int = 2) -> Path:
    return write_video(compose_frames(panels, scale), path, fps=fps)
