"""The one stepping loop over a simulator pool, in two collection modes: lanes or completion-driven.

Why: the PPO collector and the episode runner (and through them training, evaluation and the demo) all
drive a pool with a policy; one loop does it, so double-buffering, readiness and lost-episode reporting
behave the same everywhere and nothing else calls the pool's step API.

The unit is a pool *group* (the envs one remote call steps). A consumer is asked for the next actions of
a set of groups at once (one batched policy call for all their envs) and is handed the rows of a set of
groups at once (one batched encode). Two modes choose those sets (``CollectionConfig.mode``):

* ``sync`` (group-synchronous lanes, ``Stepper``): a *lane* is a fixed set of groups stepped together;
  the loop visits the lanes round-robin: collect lane r's step (blocking on its slowest env), hand the
  rows to the consumer, submit its next actions, move on to lane r+1, whose step ran meanwhile. Pool
  group q belongs to lane ``q % lanes``.
* ``completion`` (``ReadyStepper``, as Sample Factory / EnvPool's async mode): the loop acts on
  whichever groups have finished their step. It blocks until one is ready, then waits up to
  ``ready_wait_s`` more for at least ``ready_envs`` envs (to batch the policy forward), takes every group
  ready by then, and hands exactly those to the consumer; the others keep stepping. A slow or stalled
  simulator holds only its own envs. A group in flight longer than the pool's ``step_timeout_s`` is
  collected at once, so the pool declares it hung (restart, lost rows) without the others waiting.

Both modes return with nothing in flight: a consumer that stops a group (leaves it out of ``actions``)
still gets the rows of the step it had in flight. Lost episodes need nothing here: the pool reports them
as ``StepBatch.lost`` rows (``clear.rollout.sim_recovery``), which the consumer drops or re-queues.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from clear.config import ConfigError, check
from clear.rollout.local_pool import Pool
from clear.rollout.step_batch import StepBatch

MODES = ("sync", "completion")


@dataclass
class CollectionConfig:
    """How the learner steps its simulators (see the module docstring)."""

    # "sync": lanes of groups stepped in turn, each waiting for its slowest env; "completion": act on
    # whichever groups are ready.
    mode: str = "sync"
    # completion: act once at least this many envs are ready (or ready_wait_s has passed since the first).
    ready_envs: int = 1
    # completion: longest extra wait after the first ready group for ready_envs (0: act on what is ready).
    ready_wait_s: float = 0.0
    # completion, PPO collection: how far a fast group may run ahead, as a multiple of the rollout's steps
    # per env (sizes its buffer; a group that reaches it waits for the rollout's end). >= 1.
    max_lead: float = 2.0

    def validate(self) -> None:
        """Raise ``ConfigError`` naming the first bad field."""
        if self.mode not in MODES:
            raise ConfigError(f"config key 'mode': must be one of {', '.join(MODES)}, got {self.mode!r}")
        check(self, "ready_envs", "max_lead", ge=1)
        check(self, "ready_wait_s", ge=0)


class StepConsumer(Protocol):
    """What drives a stepper: the next actions of a set of pool groups, and what to do with their rows."""

    def actions(self, groups: Sequence[int]) -> Mapping[int, Sequence[Any]]:
        """Next actions of those of ``groups`` that step again: group -> one action per env of
        ``pool.group_env_range(group)`` (None skips an env). A group left out stops for this run."""

    def record(self, groups: Sequence[int], batch: StepBatch) -> None:
        """The rows of one collect of ``groups``, in that order (each group's envs in order)."""


class _Loop:
    """What both modes share: submitting a consumer's actions, collecting with the bookkeeping."""

    def __init__(self, pool: Pool, with_expert: bool):
        self.pool = pool
        self.with_expert = with_expert  # every step asks for info["expert_action"] (the expert's next action)
        self.wait_seconds = 0.0  # cumulative time blocked on simulator replies
        self.lost_episodes = 0  # cumulative lost rows reported
        self.collects = 0  # collect calls (one consumer record each)
        self._submitted: dict[int, float] = {}  # group in flight -> when it was submitted

    def group_envs(self, groups: Sequence[int]) -> list[int]:
        """The global envs of ``groups``, in row order."""
        return [e for q in groups for e in self.pool.group_env_range(q)]

    def _submit(self, consumer: StepConsumer, groups: Sequence[int]) -> list[int]:
        """Ask for ``groups``' next actions and submit them; return the groups that step again."""
        chosen = consumer.actions(groups)
        unknown = sorted(set(chosen) - set(groups))
        if unknown:
            raise ValueError(f"the consumer gave actions for groups {unknown}, which it was not asked for")
        m = self.pool.envs_per_group
        stepping = []
        for q in groups:
            if q not in chosen:
                continue
            actions = chosen[q]
            if len(actions) != m:
                raise ValueError(f"group {q} has {m} envs, the consumer gave {len(actions)} actions")
            self.pool.submit_step(q, actions, with_expert=self.with_expert)
            self._submitted[q] = time.monotonic()
            stepping.append(q)
        return stepping

    def _collect(self, groups: Sequence[int], timeout_s: float | None = None) -> StepBatch:
        waited = time.perf_counter()
        try:
            batch = self.pool.collect(groups, timeout_s=timeout_s)
        finally:
            for q in groups:
                self._submitted.pop(q, None)
        self.wait_seconds += time.perf_counter() - waited
        self.lost_episodes += int(batch.lost.sum())
        self.collects += 1
        return batch

    def _drain(self) -> None:
        """After a consumer error, collect what is still in flight so the pool is usable (best effort)."""
        in_flight = [q for q in self.pool.in_flight if q in self._submitted]
        self._submitted.clear()
        if in_flight:
            try:
                self.pool.collect(in_flight)
            except Exception:  # noqa: BLE001 - the consumer's error is the one to report
                pass


class Stepper(_Loop):
    """``sync`` mode: double-buffered stepping of ``pool`` in ``num_lanes`` lanes (module docstring)."""

    def __init__(self, pool: Pool, num_lanes: int = 2, with_expert: bool = False):
        if not 1 <= num_lanes <= pool.num_groups:
            raise ValueError(
                f"lanes must be in [1, {pool.num_groups}] (the pool's groups: {pool.num_actors} actors x "
                f"{pool.groups_per_actor}), got {num_lanes}"
            )
        super().__init__(pool, with_expert)
        self.lanes = [[q for q in range(pool.num_groups) if q % num_lanes == r] for r in range(num_lanes)]

    def run(self, consumer: StepConsumer) -> None:
        """Step every lane until the consumer stops all its groups; returns with nothing in flight."""
        stepping = []
        try:
            for lane in self.lanes:
                stepping.append(self._submit(consumer, lane))
            while any(stepping):
                for r, groups in enumerate(stepping):
                    if groups:
                        consumer.record(groups, self._collect(groups))
                        stepping[r] = self._submit(consumer, groups)
        except BaseException:
            self._drain()
            raise


class ReadyStepper(_Loop):
    """``completion`` mode: act on whichever groups are ready (module docstring)."""

    def __init__(self, pool: Pool, ready_envs: int = 1, ready_wait_s: float = 0.0, with_expert: bool = False):
        if ready_envs < 1 or ready_wait_s < 0:
            raise ValueError(f"ready_envs must be >= 1 and ready_wait_s >= 0, got {ready_envs}, {ready_wait_s}")
        super().__init__(pool, with_expert)
        self.ready_envs, self.ready_wait_s = ready_envs, ready_wait_s
        self.step_timeout_s = float(pool.config.step_timeout_s)

    def run(self, consumer: StepConsumer) -> None:
        """Step every group until the consumer stops it; returns with nothing in flight."""
        try:
            in_flight = self._submit(consumer, list(range(self.pool.num_groups)))
            while in_flight:
                ready, overdue = self._ready(in_flight)
                # Overdue groups (hung past the pool's timeout) are collected without a second wait, so the
                # pool declares them hung and recovers them at once.
                groups, timeout_s = (overdue, 0.0) if overdue else (ready, None)
                consumer.record(groups, self._collect(groups, timeout_s=timeout_s))
                in_flight = [q for q in in_flight if q not in groups] + self._submit(consumer, groups)
        except BaseException:
            self._drain()
            raise

    def _ready(self, in_flight: list[int]) -> tuple[list[int], list[int]]:
        """(groups ready to collect, groups overdue); blocks until one of the two is non-empty."""
        pool = self.pool
        waited = time.perf_counter()
        try:
            while True:
                ready = pool.wait(in_flight, len(in_flight), timeout=0.0)  # everything ready now
                if ready:
                    break
                oldest = min(self._submitted[q] for q in in_flight)
                until_overdue = oldest + self.step_timeout_s - time.monotonic()
                if until_overdue <= 0:
                    now = time.monotonic()
                    return [], [q for q in in_flight if now - self._submitted[q] >= self.step_timeout_s]
                pool.wait(in_flight, 1, timeout=until_overdue)
            needed = -(-self.ready_envs // pool.envs_per_group)  # groups that hold ready_envs envs
            if self.ready_wait_s > 0 and len(ready) < min(needed, len(in_flight)):
                pool.wait(in_flight, min(needed, len(in_flight)), timeout=self.ready_wait_s)
                ready = pool.wait(in_flight, len(in_flight), timeout=0.0)
            return ready, []
        finally:
            self.wait_seconds += time.perf_counter() - waited


def build_stepper(
    pool: Pool, config: CollectionConfig, lanes: int = 2, with_expert: bool = False
) -> Stepper | ReadyStepper:
    """The stepper ``config.mode`` names; ``lanes`` (sync only) is capped at the pool's groups."""
    config.validate()
    if config.mode == "completion":
        return ReadyStepper(pool, config.ready_envs, config.ready_wait_s, with_expert)
    return Stepper(pool, min(lanes, pool.num_groups), with_expert)
