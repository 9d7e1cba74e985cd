"""The one stepping loop over a simulator pool: double-buffered submit / wait / collect by lanes.

Why: the PPO collector and the episode runner (and through them training, evaluation and the demo) all
drive a pool with a policy; one loop does it, so double-buffering and lost-episode reporting behave the
same everywhere and nothing else calls the pool's step API.

A *lane* is a set of pool groups stepped together: one policy call acts for all of a lane's envs, and
while it does, the other lanes' simulators step. The loop visits the lanes round-robin: collect lane r's
step (blocking), hand the rows to the consumer, ask it for the lane's next actions and submit them right
away, then move on to lane r+1, whose step was running meanwhile. Pool group q belongs to lane
``q % lanes``: with >= 2 groups per actor every actor has envs in every lane (it always has a call
queued); with one group per actor, actors alternate.

Lost episodes need nothing here: the pool reports them as ``StepBatch.lost`` rows of the lane's own
batch (``clear.platform.sim_recovery``), which the consumer drops or re-queues; the stepper counts them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from clear.platform.local_pool import Pool
from clear.platform.step_batch import StepBatch


class StepConsumer(Protocol):
    """What drives the stepper: the actions of a lane's next step and what to do with its rows."""

    def actions(self, lane: int) -> Sequence[Any] | None:
        """Actions for every env of ``lane`` (``Stepper.lane_envs`` order, None skips an env); None: the
        lane stops (it takes no further step in this run)."""

    def record(self, lane: int, batch: StepBatch) -> None:
        """The rows of ``lane``'s step (``Stepper.lane_envs`` order)."""


@dataclass
class Lane:
    """One lane: its pool groups and their envs, in row order."""

    pool_groups: list[int]
    env_indices: list[int]


class Stepper:
    """Double-buffered stepping of ``pool`` in ``num_lanes`` lanes (see module docstring)."""

    def __init__(self, pool: Pool, num_lanes: int = 2, with_expert: bool = False):
        if not 1 <= num_lanes <= pool.num_groups:
            raise ValueError(
                f"lanes must be in [1, {pool.num_groups}] (the pool's groups: {pool.num_actors} actors x "
                f"{pool.groups_per_actor}), got {num_lanes}"
            )
        self.pool = pool
        self.with_expert = with_expert  # every step asks for info["expert_action"] (the expert's next action)
        self.lanes: list[Lane] = []
        for r in range(num_lanes):
            groups = [q for q in range(pool.num_groups) if q % num_lanes == r]
            self.lanes.append(Lane(groups, [e for q in groups for e in pool.group_env_range(q)]))
        self.wait_seconds = 0.0  # cumulative time blocked on simulator replies
        self.lost_episodes = 0  # cumulative lost rows reported

    def lane_envs(self, lane: int) -> list[int]:
        return self.lanes[lane].env_indices

    def run(self, consumer: StepConsumer) -> None:
        """Step every lane until the consumer stops it; returns with nothing in flight."""
        active = [r for r in range(len(self.lanes)) if self._submit(consumer, r)]
        try:
            while active:
                for r in list(active):
                    batch = self._collect(r)
                    consumer.record(r, batch)
                    if not self._submit(consumer, r):
                        active.remove(r)
        except BaseException:
            self._drain(active)
            raise

    def _submit(self, consumer: StepConsumer, r: int) -> bool:
        actions = consumer.actions(r)
        if actions is None:
            return False
        lane = self.lanes[r]
        if len(actions) != len(lane.env_indices):
            raise ValueError(f"lane {r} has {len(lane.env_indices)} envs, the consumer gave {len(actions)} actions")
        m = self.pool.envs_per_group
        for k, q in enumerate(lane.pool_groups):
            self.pool.submit_step(q, actions[k * m : (k + 1) * m], with_expert=self.with_expert)
        return True

    def _collect(self, r: int) -> StepBatch:
        waited = time.perf_counter()
        batch = self.pool.collect(self.lanes[r].pool_groups)
        self.wait_seconds += time.perf_counter() - waited
        self.lost_episodes += int(batch.lost.sum())
        return batch

    def _drain(self, active: list[int]) -> None:
        """After a consumer error, collect what is still in flight so the pool is usable (best effort)."""
        in_flight = set(self.pool.in_flight)
        for r in active:
            groups = [q for q in self.lanes[r].pool_groups if q in in_flight]
            if groups:
                try:
                    self.pool.collect(groups)
                except Exception:  # noqa: BLE001 - the consumer's error is the one to report
                    pass
