"""Crash recovery of the Ray simulator pool: replies that never came become lost episodes, not hangs.

Why: simulators crash (segfaults, OOM kills, node loss) or hang. The pool must neither block nor splice
a transition of a dead episode onto a fresh one. ``ActorRecovery`` is the part of ``SimulatorPool`` that
gathers replies (a dead, restarted or hung actor gives a ``_Failure``), waits for Ray to restart the actor
(``max_restarts``), resets its envs with fresh deterministic seeds and reports every one of its envs lost
exactly once, in the batch of its own group:

* One step may be in flight per group. When any group's call fails, every other call in flight on that
  actor is settled first (each failed, or finished on the dead process describing episodes that are gone;
  the replies are discarded), then the actor is recovered once (one restart count, one reset of all its
  envs) and all its envs are lost.
* The collect that noticed the failure returns the lost rows of the groups it was asked for; another
  group of the actor with a call in flight keeps its slot, now holding its lost rows (``wait`` reports it
  ready at once); a group with no call in flight gets its lost rows on its next ``submit_step``, whose
  actions are not executed (the episodes they were meant for are gone).
* If the actor fails again before a group's lost rows were collected, that group's envs are reset again
  and still reported lost once (same replacement episode id and seed, fresh observation).
* ``reset_envs`` of an env whose loss is still unreported supersedes that loss: the caller chose the new
  episode, so the env's row in the lost report is an inactive row (its action was not executed; the env
  is still at the observation ``reset_envs`` returned), not a lost one.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import ray
from ray.exceptions import ActorDiedError, ActorUnavailableError, GetTimeoutError, RayActorError

from clear.rollout.pool_base import SimulatorPoolBase
from clear.rollout.pool_config import SimPoolConfig
from clear.rollout.sim_host import EnvsNotReset, derive_seed, gcs_actor_field
from clear.rollout.step_batch import EpisodeBook, LostEpisode, Rows
from clear.sim_link import SimulatorLost

log = logging.getLogger(__name__)

# Spawn-key branch for the seeds of episodes that replace lost ones, kept apart from autoreset seeds.
RECOVERY_STREAM = 2**31 - 1
# Pause between polls while Ray restarts a dead actor.
_RESTART_POLL_S = 0.05
# Longest wait for the GCS to count a restart after ray.kill (measured: ~30 ms on an idle machine).
_KILL_SEEN_TIMEOUT_S = 10.0


class SimulatorUnavailable(RuntimeError):
    """A simulator actor is gone for good (restarts exhausted, cannot be scheduled, or too slow to restart)."""

    def __init__(self, actor_index: int, reason: str):
        super().__init__(f"simulator actor {actor_index} is unavailable: {reason}")
        self.actor_index = actor_index
        self.reason = reason

    def __reduce__(self):  # keep it picklable despite the two-argument constructor
        return (type(self), (self.actor_index, self.reason))


@dataclass
class _Failure:
    """An actor's reply that never came: it died, restarted underneath us, or hung."""

    reason: str
    hung: bool = False


@dataclass
class _Lost:
    """A group's envs after their actor was recovered: reset replies waiting to be reported as lost rows."""

    actor_index: int
    reason: str
    replies: list[tuple[Any, dict]]  # (obs, info) of each env's replacement episode
    prev_episode_ids: list[int]  # the episodes the caller last saw (the lost ones)
    episode_ids: list[int]  # the replacement episodes
    with_expert: bool = False  # infos already carry expert_action
    superseded: set[int] = field(default_factory=set)  # group positions reset by reset_envs since: not lost


@dataclass
class _Call:
    """A group's step in flight: the Ray reply to come, or (``lost``) the lost rows that replace it."""

    ref: ray.ObjectRef | None
    with_expert: bool
    lost: _Lost | None = None
    # This group's rows in the reply when one call stepped all groups of the actor (``step``).
    part: slice | None = None

    def live_ref(self) -> ray.ObjectRef:
        """The reply to come; only for calls without lost rows (``ref`` is None exactly when ``lost`` is set)."""
        assert self.ref is not None, "a call holding lost rows has no reply in flight"
        return self.ref


class ActorRecovery(SimulatorPoolBase):
    """Reply gathering and lost-actor recovery of ``SimulatorPool`` (see module docstring)."""

    config: SimPoolConfig
    _actors: list[Any]
    _pending: dict[int, _Call]  # group -> its step in flight
    _lost_idle: dict[int, _Lost]  # group with no call in flight whose envs were reset by a recovery
    _book: EpisodeBook
    _restarts: list[int]

    def _gather(self, refs: list[ray.ObjectRef], timeout_s: float) -> list[Any]:
        """Fetch all replies; each one is the result or a ``_Failure``. Other errors propagate."""
        if not refs:
            return []
        deadline = time.monotonic() + timeout_s
        try:
            return ray.get(refs, timeout=timeout_s)  # common case: one call, no per-reply overhead
        except (GetTimeoutError, RayActorError, EnvsNotReset, SimulatorLost):
            pass
        remaining = max(0.0, deadline - time.monotonic())
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=remaining)
        ready_set = set(ready)
        replies: list[Any] = []
        for ref in refs:
            if ref not in ready_set:
                replies.append(_Failure(f"no reply within {timeout_s}s (simulator hung?)", hung=True))
                continue
            try:
                replies.append(ray.get(ref))
            except EnvsNotReset:
                replies.append(_Failure("actor was restarted before this call (its envs were never reset)"))
            except SimulatorLost as error:
                # The actor's process holds a client of a dead server: kill it (hung) so that Ray restarts
                # it and its envs connect again, exactly as after a crashed actor.
                replies.append(_Failure(f"simulator server lost: {error}", hung=True))
            except RayActorError as error:
                replies.append(_Failure(f"actor died: {type(error).__name__}: {str(error).splitlines()[0]}"))
        return replies

    def _add_lost_rows(self, rows: Rows, group_index: int, lost: _Lost) -> None:
        envs = self.group_env_range(group_index)
        for i, (g, (obs, info), prev, new) in enumerate(
            zip(envs, lost.replies, lost.prev_episode_ids, lost.episode_ids, strict=True)
        ):
            if i in lost.superseded:
                rows.add(g, None, 0.0, False, False, {}, False, new, new, active=False)
                continue
            rows.add(g, obs, 0.0, False, False, info, True, new, prev)
            rows.lost_episodes.append(LostEpisode(env_index=g, actor_index=lost.actor_index, reason=lost.reason))

    def _lose_actor(self, actor_index: int, failure: _Failure, settled: dict[int, Any]) -> None:
        """Recover a failed actor once and turn every one of its groups into lost rows.

        ``settled``: groups whose replies this collect already has (their results are discarded too).
        """
        log.warning("simulator actor %d lost its episodes (%s); restarting it", actor_index, failure.reason)
        if failure.hung:
            self._kill_for_restart(actor_index)
        groups = list(self.actor_groups(actor_index))
        calls = {q: self._pending[q] for q in groups if q in self._pending}
        # Settle the actor's other calls before resetting it, so that none can still run afterwards on
        # the reset envs: each one failed with the process, or finished on it before the crash.
        unsettled = list(dict.fromkeys(c.ref for q, c in calls.items() if c.lost is None and q not in settled))
        if unsettled:
            _, stuck = ray.wait(unsettled, num_returns=len(unsettled), timeout=self.config.step_timeout_s)
            for ref in stuck:  # cannot happen once the process is gone; never let one run later
                ray.cancel(ref, force=False)
        # Groups whose earlier loss was not reported yet keep their replacement episode (id and seed),
        # except for envs a reset_envs superseded since: their new episode is lost now.
        undelivered: dict[int, _Lost] = {q: c.lost for q, c in calls.items() if c.lost is not None}
        undelivered.update({q: self._lost_idle[q] for q in groups if q in self._lost_idle})
        book = self._book
        m = self.envs_per_group
        prev_ids: dict[int, list[int]] = {}
        for q in groups:
            old = undelivered.get(q)
            prev_ids[q] = []
            for i, g in enumerate(self.group_env_range(q)):
                if old is not None and i not in old.superseded:
                    prev_ids[q].append(old.prev_episode_ids[i])
                else:
                    prev_ids[q].append(int(book.episode_ids[g]))
                    book.episode_ids[g] += 1
        envs = self.env_range(actor_index)
        book.finished[envs.start : envs.stop] = False  # the restarted process resets all of them
        # A fresh, deterministic seed per replacement episode, distinct from every autoreset seed.
        seeds = [derive_seed(book.roots[g], RECOVERY_STREAM, int(book.episode_ids[g])) for g in envs]
        replies = self._recover(actor_index, seeds, failure)
        for g_local, q in enumerate(groups):
            reason = undelivered[q].reason if q in undelivered else failure.reason
            lost = _Lost(
                actor_index,
                reason,
                replies[g_local * m : (g_local + 1) * m],
                prev_ids[q],
                [int(i) for i in book.episode_ids[q * m : (q + 1) * m]],
            )
            if q in calls:
                calls[q].ref, calls[q].lost = None, lost
            else:
                self._lost_idle[q] = lost
        # The caller feeds expert actions back every step: lost rows of with_expert calls need them too.
        expert_groups = [q for q, c in calls.items() if c.with_expert]
        if expert_groups:
            experts = ray.get(self._actors[actor_index].expert_actions.remote(), timeout=self.config.step_timeout_s)
            for q in expert_groups:
                g_local = q - groups[0]
                group_lost = calls[q].lost
                assert group_lost is not None  # every call of the actor got its lost rows just above
                group_lost.replies = [
                    (obs, {**info, "expert_action": e})
                    for (obs, info), e in zip(group_lost.replies, experts[g_local * m : (g_local + 1) * m], strict=True)
                ]
                group_lost.with_expert = True

    def _supersede_losses(self, envs: Sequence[int], replies: Sequence[tuple[Any, dict]]) -> None:
        """``reset_envs`` replaced the envs ``envs``: their unreported losses become inactive rows."""
        m = self.envs_per_group
        for g, reply in zip(envs, replies, strict=True):
            lost = self._lost_idle.get(self.group_of(g))
            if lost is None:
                continue
            i = g - self.group_of(g) * m
            lost.replies[i] = reply
            lost.prev_episode_ids[i] = lost.episode_ids[i] = int(self._book.episode_ids[g])
            lost.superseded.add(i)

    def _attach_experts(self, lost: _Lost, actor_index: int, slots: slice) -> None:
        experts = ray.get(self._actors[actor_index].expert_actions.remote(slots), timeout=self.config.step_timeout_s)
        lost.replies = [
            (obs, {**info, "expert_action": e}) for (obs, info), e in zip(lost.replies, experts, strict=True)
        ]
        lost.with_expert = True

    def _kill_for_restart(self, actor_index: int) -> None:
        """Kill a hung actor so that Ray restarts it (counts against max_restarts).

        ``ray.kill`` returns before the process is gone: for a few tens of ms the GCS still shows the old
        incarnation ALIVE, and a ``reset`` sent then can run on the doomed process, succeed, and leave
        the new process with envs never reset (the next step is then lost a second time). So wait until
        the GCS counts the restart (or the actor is dead for good) before anything is sent to it.
        """
        actor = self._actors[actor_index]
        actor_id = actor._actor_id.hex()
        restarts_before = gcs_actor_field(actor_id, "NumRestarts")
        ray.kill(actor, no_restart=False)
        if restarts_before is None:  # no GCS view: _recover's retries are all that is left
            return
        # Tens of ms in practice; past the bound _recover's own wait and retries take over (with a warning).
        deadline = time.monotonic() + min(self.config.restart_timeout_s, _KILL_SEEN_TIMEOUT_S)
        while time.monotonic() < deadline:
            restarts = gcs_actor_field(actor_id, "NumRestarts")
            if gcs_actor_field(actor_id, "State") == "DEAD" or restarts is None or restarts > restarts_before:
                return
            time.sleep(_RESTART_POLL_S)
        log.warning("simulator actor %d: no restart in the GCS %.0f s after kill", actor_index, _KILL_SEEN_TIMEOUT_S)

    def _recover(self, actor_index: int, seeds: Sequence[int | None], failure: _Failure) -> list[tuple[Any, dict]]:
        """Wait for Ray to restart the actor, then reset its envs with ``seeds``; return the reset replies."""
        actor = self._actors[actor_index]
        self._restarts[actor_index] += 1
        timeout_s = self.config.restart_timeout_s
        deadline = time.monotonic() + timeout_s
        last_error: BaseException | None = None
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                # While Ray restarts the actor, this call queues and runs on the new process.
                return ray.get(actor.reset.remote(seeds), timeout=remaining)
            except GetTimeoutError as error:
                last_error = error
            except ActorUnavailableError as error:  # restart still in progress
                last_error = error
                time.sleep(_RESTART_POLL_S)
            except SimulatorLost as error:  # restarted, but its server did not come back either
                raise SimulatorUnavailable(
                    actor_index, f"its simulator server did not come back ({error}) after: {failure.reason}"
                ) from error
            except ActorDiedError as error:
                last_error = error
                if self._is_permanently_dead(actor_index):
                    raise SimulatorUnavailable(
                        actor_index,
                        f"it will not be restarted (max_restarts={self.config.max_restarts} exhausted or its "
                        f"constructor failed) after: {failure.reason}",
                    ) from error
                time.sleep(_RESTART_POLL_S)
        raise SimulatorUnavailable(
            actor_index, f"not back within restart_timeout_s={timeout_s}s after: {failure.reason}"
        ) from last_error

    def _is_permanently_dead(self, actor_index: int) -> bool:
        state = gcs_actor_field(self._actors[actor_index]._actor_id.hex(), "State")
        if state is not None:
            return state == "DEAD"
        # No GCS view: fall back to our own count of the restarts Ray granted.
        limit = self.config.max_restarts
        return limit != -1 and self._restarts[actor_index] > limit
