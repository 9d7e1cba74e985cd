"""The episode runner: a queue of (suite, route, seed) jobs driven to their ends over a simulator pool.

Why: evaluation, the demo and data prep need whole episodes on chosen routes, not T steps per env. Each
env of the pool takes the next job from the queue (``reset_envs`` with the job's seed and
``options={"route_id": ...}``), is stepped until its episode ends (the pool runs with autoreset off, so
the final step returns the episode's metrics and the env waits), yields one ``EpisodeResult``, then takes
the next job or goes idle (a ``None`` action). Steps run through the one stepping loop
(``clear.rollout.stepper``): double-buffered over lanes of the pool's groups by default, or on whichever
groups are ready (``collection.mode="completion"``), with one ``encode`` / ``act`` call per step of a set
of groups for all of their envs that have a job.

A job whose episode is lost to a simulator crash (``StepBatch.lost``) goes back to the front of the queue
(at most ``max_requeues`` times, then ``RuntimeError`` naming it); a lost episode never yields a result.
Results come back one per job, in job order; with a deterministic policy a job's result depends on its
route, seed and policy only, not on which env drove it or when.

The policy is a ``clear.rollout.acting.ActingPolicy`` acting with ``deterministic`` (default True:
evaluation drives the mean); ``value`` is never called. A policy declaring ``observes = "expert_action"``
(the privileged expert) is handed each env's ``info["expert_action"]`` instead of its observation; the
runner then resets and steps with ``with_expert=True``. ``run_in_process`` drives jobs on in-process envs
(no Ray): validation, the expert's suite scores, tests.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from clear.rollout.acting import ActingPolicy, observes
from clear.rollout.episode_result import IDENTITY_KEYS, EpisodeResult
from clear.rollout.local_pool import LocalSimulatorPool, Pool
from clear.rollout.pool_config import SimPoolConfig
from clear.rollout.sim_host import EnvFactory
from clear.rollout.step_batch import StepBatch
from clear.rollout.stepper import CollectionConfig, ReadyStepper, Stepper, build_stepper

log = logging.getLogger(__name__)

PROGRESS_LOGS = 10  # about this many progress lines per run


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to drive: route ``route_id`` of ``suite``, reset with ``seed``."""

    suite: str
    route_id: int
    seed: int


class EpisodeRunner:
    """Drives ``EpisodeJob``s to completion on ``pool`` with ``policy`` (see module docstring).

    ``pool``: a ``SimulatorPool`` or ``LocalSimulatorPool`` built with ``autoreset=False`` whose envs
    drive the jobs' suite. ``on_result(result, done, total)`` is called after every result.
    """

    def __init__(
        self,
        pool: Pool,
        policy: ActingPolicy[Any],
        *,
        deterministic: bool = True,
        policy_name: str = "",
        on_result: Callable[[EpisodeResult, int, int], None] | None = None,
        max_requeues: int = 3,
        collection: CollectionConfig | None = None,
    ):
        if pool.config.autoreset:
            raise ValueError(
                "the episode runner needs a pool with autoreset off (SimPoolConfig.autoreset=false): an ended "
                "episode must wait for its next job, not start a random one"
            )
        observed = observes(policy)
        if max_requeues < 0:
            raise ValueError(f"max_requeues must be >= 0, got {max_requeues}")
        self.pool, self.policy = pool, policy
        self.deterministic, self.policy_name = deterministic, policy_name
        self.on_result, self.max_requeues = on_result, max_requeues
        self.observes_expert = observed == "expert_action"
        # Default: two lanes, double-buffered; "completion" acts on whichever groups are ready.
        self.collection = collection if collection is not None else CollectionConfig()
        self.collection.validate()

    def run(self, jobs: Sequence[EpisodeJob]) -> list[EpisodeResult]:
        """One result per job, in job order."""
        jobs = list(jobs)
        if not jobs:
            return []
        suites = sorted({job.suite for job in jobs})
        if len(suites) > 1:
            raise ValueError(f"the jobs span suites {suites}; a pool's envs drive one suite: run one pool per suite")
        if self.pool.in_flight:
            raise RuntimeError(f"the pool has steps in flight on groups {self.pool.in_flight}; collect() them first")
        stepper = build_stepper(self.pool, self.collection, lanes=2, with_expert=self.observes_expert)
        drive = _Drive(self, jobs, stepper)
        stepper.run(drive)
        missing = [jobs[j] for j, result in enumerate(drive.results) if result is None]
        assert not missing, f"the stepper stopped with jobs not driven: {missing}"  # the queue was drained
        return [result for result in drive.results if result is not None]


def run_in_process(
    env_factory: EnvFactory,
    policy: ActingPolicy[Any],
    jobs: Sequence[EpisodeJob],
    *,
    envs: int = 1,
    **runner_options: Any,
) -> list[EpisodeResult]:
    """``jobs`` driven by ``policy`` on ``envs`` in-process envs (no Ray, no simulator actor); one result each.

    The pool is one "actor" of ``envs`` envs in one group, autoreset off, closed afterwards;
    ``runner_options`` go to ``EpisodeRunner`` (``deterministic``, ``policy_name``, ``on_result``, ...).
    """
    config = SimPoolConfig(num_actors=1, envs_per_actor=envs, groups_per_actor=1, backend="local", autoreset=False)
    with LocalSimulatorPool(config, env_factory) as pool:
        return EpisodeRunner(pool, policy, **runner_options).run(jobs)


class _Drive:
    """One ``run``: the job queue and per-env state, as the stepper's consumer."""

    def __init__(self, runner: EpisodeRunner, jobs: list[EpisodeJob], stepper: Stepper | ReadyStepper):
        self.runner, self.jobs, self.stepper = runner, jobs, stepper
        self.queue: deque[int] = deque(range(len(jobs)))
        self.requeues = [0] * len(jobs)
        self.results: list[EpisodeResult | None] = [None] * len(jobs)
        self.done = 0
        self.job_of: dict[int, int] = {}  # env -> the job it drives
        self.inputs: dict[int, Any] = {}  # env -> what encode() gets for its next action
        self.started = time.monotonic()

    # --- StepConsumer --------------------------------------------------------------------------------

    def actions(self, groups: Sequence[int]) -> dict[int, list[Any]]:
        envs = self.stepper.group_envs(groups)
        self._start_jobs([g for g in envs if g not in self.job_of])
        driving = [g for g in envs if g in self.job_of]
        if not driving:
            return {}  # nothing left for these groups: re-queued jobs go to the group that lost them
        policy = self.runner.policy
        with torch.no_grad():
            features = policy.encode([self.inputs[g] for g in driving])
            actions, _, _ = policy.act(features, deterministic=self.runner.deterministic)
            env_actions = policy.env_actions(features, actions)
        chosen = dict(zip(driving, env_actions, strict=True))
        out = {}
        for q in groups:
            group_envs = self.runner.pool.group_env_range(q)
            if any(g in chosen for g in group_envs):  # a group with no job left stops
                out[q] = [chosen.get(g) for g in group_envs]
        return out

    def record(self, groups: Sequence[int], batch: StepBatch) -> None:
        for row, g in enumerate(batch.env_indices.tolist()):
            j = self.job_of.get(g)
            if j is None:
                continue  # an idle env: nothing was asked of it (a loss there loses nothing)
            if batch.lost[row]:
                del self.job_of[g]
                self._requeue(j, batch.lost_episodes)
            elif not batch.active[row]:
                continue  # not stepped (a reset superseded a crash report): still at its last observation
            elif batch.terminated[row] or batch.truncated[row]:
                del self.job_of[g]
                self._finish(j, batch.infos[row])
            else:
                self.inputs[g] = self._input(batch.obs[row], batch.infos[row], g)

    # --- helpers -------------------------------------------------------------------------------------

    def _start_jobs(self, free: list[int]) -> None:
        take = min(len(free), len(self.queue))
        if not take:
            return
        envs, picked = free[:take], [self.queue.popleft() for _ in range(take)]
        obs, infos = self.runner.pool.reset_envs(
            envs,
            [self.jobs[j].seed for j in picked],
            [{"route_id": self.jobs[j].route_id} for j in picked],
            with_expert=self.runner.observes_expert,
        )
        for g, j, o, info in zip(envs, picked, obs, infos, strict=True):
            self._check_route(self.jobs[j], info, g)
            self.job_of[g] = j
            self.inputs[g] = self._input(o, info, g)

    def _input(self, obs: Any, info: dict, g: int) -> Any:
        if not self.runner.observes_expert:
            return obs
        if "expert_action" not in info:
            raise RuntimeError(f"env {g}'s info has no expert_action, which the policy observes")
        return info["expert_action"]

    def _check_route(self, job: EpisodeJob, info: dict, g: int) -> None:
        for key in ("suite", "route_id"):
            if key not in info:
                raise RuntimeError(
                    f"env {g}'s reset info has no {key!r}: the episode runner needs envs that report their suite "
                    "and route (DriveEnv does)"
                )
        if info["suite"] != job.suite:
            raise ValueError(
                f"job {job} asks for suite {job.suite!r}, but the pool's envs drive suite {info['suite']!r} (the "
                "env config's 'suite'): build the pool for that suite"
            )
        if info["route_id"] != job.route_id:
            raise RuntimeError(
                f"job {job}: env {g} was reset with options route_id={job.route_id} but drives route "
                f"{info['route_id']}; its reset must honour options['route_id']"
            )

    def _requeue(self, j: int, lost: list) -> None:
        self.requeues[j] += 1
        reasons = sorted({event.reason for event in lost})
        if self.requeues[j] > self.runner.max_requeues:
            raise RuntimeError(
                f"job {self.jobs[j]} was lost to simulator crashes {self.requeues[j]} times "
                f"(max_requeues={self.runner.max_requeues}); last: {'; '.join(reasons)}"
            )
        log.warning("job %s lost to a simulator crash (%s); re-queued", self.jobs[j], "; ".join(reasons))
        self.queue.appendleft(j)

    def _finish(self, j: int, info: dict) -> None:
        job = self.jobs[j]
        if "episode_metrics" not in info:
            raise RuntimeError(f"job {job}: the final step's info has no 'episode_metrics' (keys {sorted(info)})")
        metrics = {k: v for k, v in info["episode_metrics"].items() if k not in IDENTITY_KEYS}
        result = EpisodeResult(
            suite=job.suite,
            route_id=job.route_id,
            ability=info.get("ability"),
            seed=job.seed,
            policy=self.runner.policy_name,
            metrics=metrics,
        )
        self.results[j] = result
        self.done += 1
        total = len(self.jobs)
        if self.runner.on_result is not None:
            self.runner.on_result(result, self.done, total)
        # A caller with its own progress (evaluate's bar) gets the results; the lines are for the others.
        shown = self.runner.on_result is None
        if shown and (self.done == total or self.done % max(1, total // PROGRESS_LOGS) == 0):
            elapsed = time.monotonic() - self.started
            eta = elapsed / self.done * (total - self.done)
            log.info("%s: routes %d/%d done, %.0f s elapsed, ETA %.0f s", job.suite, self.done, total, elapsed, eta)
