"""The evaluation's qualitative video: which routes to record (``VideoConfig``), each policy's episode
recorded once more, and the policies' panels stacked into one GIF / MP4 per route (``clear.eval.qualitative``).
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass, field, replace
from pathlib import Path

from clear.config import ConfigError, check
from clear.envs.routes import suite_size
from clear.eval.closed_loop import HELD_OUT_SUITES, PROTOCOL
from clear.eval.policies import EXPERT, LoadedPolicy
from clear.eval.qualitative import (
    PlanCarryingPolicy,
    PlanOverlayEnvFactory,
    compose_video,
    episode_file,
    read_panel,
    subsample,
)
from clear.rollout import SimPoolConfig, build_pool
from clear.rollout.episode_runner import EpisodeJob, EpisodeRunner

VIDEO_FORMATS = ("gif", "mp4")

EpisodeSeed = Callable[[int, int], int]  # (seed index, route id) -> the episode's reset seed


@dataclass
class VideoRoute:
    """One route to record: ``suite`` and ``route_id``."""

    suite: str = "longest6"
    route_id: int = 0


@dataclass
class VideoConfig:
    """The qualitative figure: per route, the policies' episodes stacked, plan and command drawn."""

    routes: list[VideoRoute] = field(default_factory=lambda: [VideoRoute("longest6", 0)])  # [] records none
    policies: list[str] = field(default_factory=lambda: ["IL", "CLEAR"])  # labels with a VLA, top to bottom
    seed_index: int = 0  # which evaluation seed's reset the recording replays
    scale: int = 2  # nearest-neighbour upscaling of the camera frames
    max_frames: int = 300  # longer episodes are shown every k-th step (played at real time)
    format: str = "gif"  # gif | mp4 (mp4 needs imageio-ffmpeg)

    def validate(self, seeds: int, rows: Collection[str] = ()) -> None:
        """Also: each label in ``policies`` is one of the evaluation's ``rows`` (checked when routes are set)."""
        for index, route in enumerate(self.routes):
            if route.suite not in HELD_OUT_SUITES:
                raise ConfigError(
                    f"config key 'routes.{index}.suite': {route.suite!r} is not one of {', '.join(HELD_OUT_SUITES)}"
                )
            if not 0 <= route.route_id < suite_size(route.suite):
                raise ConfigError(
                    f"config key 'routes.{index}.route_id': {route.route_id} out of range for suite "
                    f"{route.suite!r} (0..{suite_size(route.suite) - 1})"
                )
        if self.routes and not self.policies:
            raise ConfigError("config key 'policies': a video needs at least one policy label")
        for label in self.policies if self.routes else []:
            if label not in rows:
                raise ConfigError(
                    f"config key 'policies': {label!r} is not one of the policies {sorted(rows)}; "
                    "list the rows to record, or set video.routes=[] to record none"
                )
        if not 0 <= self.seed_index < seeds:
            raise ConfigError(f"config key 'seed_index': must be in [0, seeds={seeds}), got {self.seed_index}")
        check(self, "scale", "max_frames", ge=1)
        if self.format not in VIDEO_FORMATS:
            raise ConfigError(f"config key 'format': {self.format!r} is not one of {', '.join(VIDEO_FORMATS)}")


def record_routes(video: VideoConfig, label: str, loaded: LoadedPolicy, record_dir: str, seed: EpisodeSeed) -> None:
    """Drive each video route once more on an in-process pool of one env that records its frames."""
    one_env = SimPoolConfig(num_actors=1, envs_per_actor=1, groups_per_actor=1, backend="local", autoreset=False)
    for suite in dict.fromkeys(route.suite for route in video.routes):
        env = replace(loaded.env_config, suite=suite, protocol=PROTOCOL)
        pool = build_pool(one_env, PlanOverlayEnvFactory(env, record_dir, label))
        try:
            runner = EpisodeRunner(pool, PlanCarryingPolicy(loaded.policy), deterministic=True, policy_name=label)
            runner.run(
                [
                    EpisodeJob(suite, r.route_id, seed(video.seed_index, r.route_id))
                    for r in video.routes
                    if r.suite == suite
                ]
            )
        finally:
            pool.close()


def compose_route_videos(
    video: VideoConfig, record_dir: str, seed: EpisodeSeed, policy_frequency: float, folder: Path
) -> list[Path]:
    """One video per route in ``folder``: the recorded policies' panels, top to bottom, at real time."""
    videos = []
    for route in video.routes:
        episode_seed = seed(video.seed_index, route.route_id)
        panels = [
            read_panel(Path(record_dir) / episode_file(label, route.suite, route.route_id, episode_seed), label)
            for label in video.policies
        ]
        panels, stride = subsample(panels, video.max_frames)
        name = f"{route.suite}_route{route.route_id:03d}_{'-vs-'.join(video.policies)}.{video.format}"
        fps = max(1, round(policy_frequency / stride))  # every stride-th step: still real time
        videos.append(compose_video(panels, folder / name, fps=fps, scale=video.scale))
    return videos


def check_video_kinds(video: VideoConfig, kinds: dict[str, str]) -> None:
    """A recorded row must have a VLA plan to draw: the expert has none."""
    for label in video.policies if video.routes else []:
        if kinds[label] == EXPERT:
            raise ConfigError(f"config key 'video.policies': {label!r} is the expert, which has no VLA plan to draw")
