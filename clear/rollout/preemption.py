"""DD-PPO's straggler preemption, for a learner group that collects its rollouts in parallel.

Why: in synchronous distributed PPO every learner waits for the slowest one's rollout before the
all-reduced update. DD-PPO (Wijmans et al., 2020) lets the stragglers stop early instead: once a share
``threshold`` of the learners has finished its rollout, the others end theirs after at least
``min_fraction`` of the steps and go straight to the update. The shared count lives in a tiny Ray actor
(``RolloutBoard``); each learner polls it every ``poll_every`` steps, so it costs one small call per
poll, never a barrier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import ray

from clear.config import check


@dataclass
class PreemptionConfig:
    """When straggling learners cut their rollout short (only with two or more learners)."""

    enabled: bool = True
    threshold: float = 0.6  # share of learners done with their rollout that preempts the rest (DD-PPO: 0.6)
    min_fraction: float = 0.25  # a preempted learner still collects at least this share of its steps
    poll_every: int = 4  # group steps between looks at the board

    def validate(self) -> None:
        check(self, "threshold", "min_fraction", gt=0, le=1)
        check(self, "poll_every", ge=1)


class RolloutBoard:
    """How many learners have finished each rollout, keyed by (learner-group attempt, update).

    The attempt part keeps a learner group restarted after a failure from reading the counts its
    predecessor left for the same update numbers.
    """

    KEEP = 8  # rollouts remembered (older keys are dropped in insertion order)

    def __init__(self) -> None:
        self._done: dict[str, int] = {}

    def finish(self, key: str) -> int:
        self._done[key] = self._done.get(key, 0) + 1
        while len(self._done) > self.KEEP:
            del self._done[next(iter(self._done))]
        return self._done[key]

    def finished(self, key: str) -> int:
        return self._done.get(key, 0)


def start_rollout_board() -> Any:
    """A ``RolloutBoard`` Ray actor (no CPU: it only counts). Typed Any: Ray's stubs do not type actor handles."""
    return ray.remote(num_cpus=0)(RolloutBoard).remote()


class StragglerCheck:
    """``should_stop(steps_done)`` for one learner's rollout of one update (the sampler's callback)."""

    def __init__(self, board, config: PreemptionConfig, world_size: int, num_steps: int, update: int, attempt: int = 0):
        self.board, self.config = board, config
        self.key = f"{attempt}:{update}"
        self.needed = math.ceil(config.threshold * world_size)
        self.min_steps = max(1, math.ceil(config.min_fraction * num_steps))
        self.active = config.enabled and world_size > 1 and board is not None
        self._polls = 0

    def __call__(self, steps_done: int) -> bool:
        if not self.active or steps_done < self.min_steps:
            return False
        self._polls += 1
        if self._polls % self.config.poll_every:
            return False
        return ray.get(self.board.finished.remote(self.key)) >= self.needed

    def finished(self) -> None:
        """Tell the others this learner's rollout is done (preempted or not: it will not collect more)."""
        if self.active:
            ray.get(self.board.finish.remote(self.key))
