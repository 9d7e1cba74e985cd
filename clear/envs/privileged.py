"""The privileged state a backend exposes for IL targets: ground truth the VLA is taught to talk about.

Why an interface: SimLingo-style language targets (VQA about the lead vehicle, the ego's lane, the speed
limit and the route command) are ground truth, and every backend has that ground truth in its own form
(highway-env's lane graph, CARLA's map waypoints). ``clear.envs.language`` reads only this record, so it
is the same code on both. Each env provides ``privileged_state()``; ``DriveEnv`` (highway-env) and
``CarlaDriveEnv`` do.

The expert driver is the other privileged consumer. It is a driving policy, not a record, and what it
needs (the lane graph, every vehicle's intention) is backend-specific, so it is reached through the env:
``expert_action()`` and ``expert_reason``, where the env has them. ``DriveEnv`` has one
(``clear.envs.expert.PrivilegedExpert``); ``CarlaDriveEnv`` has none (a CARLA expert such as PDM-Lite
is not built in), and the simulator host reports that by name (``MissingExpertError``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable


@dataclass(frozen=True)
class PrivilegedState:
    """Ground truth at the current step, in backend-neutral units."""

    lead_gap: float | None  # bumper-to-bumper distance to the next vehicle in the ego lane [m]; None: none
    lane: int  # the ego's lane, 1 = leftmost of the lanes in its direction
    lane_count: int  # lanes in the ego's direction of travel
    speed_limit: float  # the posted limit where the ego is [m/s]
    command: int  # the route's command index (clear.envs.drive_env.COMMANDS)


@runtime_checkable
class Privileged(Protocol):
    """An env that exposes its ground truth for IL targets (both backends). An env with an expert driver
    also has ``expert_action()`` and ``expert_reason`` (highway-env only; see the module docstring)."""

    def privileged_state(self) -> PrivilegedState: ...
