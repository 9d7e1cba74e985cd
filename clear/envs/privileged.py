"""The privileged state a backend exposes for IL targets: ground truth the VLA is taught to talk about.

Why an interface: SimLingo-style language targets (VQA about the lead vehicle, the ego's lane, the speed
limit and the route command) are ground truth, and every backend has that ground truth in its own form
(highway-env's lane graph, CARLA's map waypoints). ``clear.envs.language`` reads only this record, so it
is the same code on both. Each env provides ``privileged_state()``; ``DriveEnv`` (highway-env) and
``CarlaDriveEnv`` do.

The expert driver is the other privileged consumer. It is a driving policy, not a record, and what it
needs (the lane graph, every vehicle's intention, the lights) is backend-specific, so it is reached
through the env: ``expert_action()`` and ``expert_reason``. ``DriveEnv`` (highway-env) drives by
``clear.envs.expert.PrivilegedExpert``; ``CarlaDriveEnv`` by the route expert
(``clear.envs.route_expert``, its rules backend-neutral, its inputs from ``CarlaDriveEnv.route_view()``).
An env without one is reported by name by the simulator host (``MissingExpertError``).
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
    """An env that exposes its ground truth for IL targets (both backends). Both backends' envs also have
    an expert driver: ``expert_action()`` and ``expert_reason`` (see the module docstring)."""

    def privileged_state(self) -> PrivilegedState: ...
