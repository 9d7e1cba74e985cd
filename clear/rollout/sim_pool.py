"""The Ray simulator pool: batched env actors pinned to simulator nodes, stepped in parallel.

Why: simulators (highway-env locally, CARLA at scale) run on their own nodes, selected by a Ray custom
resource tag, while the learner runs elsewhere. Each ``SimulatorActor`` (``clear.rollout.sim_host``)
hosts K gymnasium envs so that one remote call steps several envs, amortising Ray's per-call cost (the
target is <= 5% overhead over raw env stepping). An actor's envs are split into ``groups_per_actor``
groups stepped by separate calls, so that an actor always has the next group's call queued while the
driver handles the previous reply (double-buffering: half its simulators step while the other half waits
for actions). ``SimulatorPool`` fans calls out to every actor, gathers the replies, and turns simulator
crashes (segfaults, OOM kills, node loss, hangs) into typed ``LostEpisode`` events instead of hangs or
opaque Ray errors (``clear.rollout.sim_recovery``). ``clear.rollout.local_pool`` is the same interface
in-process, without Ray.

Conventions (shared by both pools):

* Layout: env indexing is actor-major and groups are contiguous (``clear.rollout.pool_layout``).
* Autoreset (``SimPoolConfig.autoreset``, on by default) is gymnasium's "same-step" mode: when a step
  ends an episode, the actor resets that env at once. ``reward``/``terminated``/``truncated`` are those of
  the final transition, ``obs`` is the *first observation of the next episode*, and ``info`` is the reset
  info plus ``info["final_obs"]`` and ``info["final_info"]``. With autoreset off the final observation and
  info come back as they are and the env is finished until ``reset_envs``; pass ``None`` as its action
  meanwhile (its row is inactive: ``StepBatch.active`` False, obs None, reward 0).
* Seeding: ``reset(seed)`` gives env ``g`` the seed ``derive_seed(seed, g)``; ``reset_envs`` uses the
  seeds it is given; the n-th autoreset after an explicit reset uses ``derive_seed(that seed, n)``. Every
  reset info carries the seed used under ``info["episode_seed"]``. Same seeds (and same crash pattern) ->
  same episodes.
* Episode ids: see ``clear.rollout.step_batch`` (0 after the first reset, +1 on every reset).
* Lost episodes: if an actor dies or hangs mid-step, its in-flight episodes are gone. The pool waits for
  Ray to restart it (``max_restarts``), resets its envs, and reports one ``LostEpisode`` per env; those
  rows have ``lost=True``, ``new_episode=True``, a fresh reset observation, reward 0 and no termination
  flags. The caller must drop the unfinished trajectory rather than splice it onto the new episode. If
  the actor cannot come back, ``SimulatorUnavailable`` is raised.

Observations travel as numpy arrays (or dicts of them): Ray deserialises large arrays zero-copy, so they
arrive read-only; copy before writing into them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import ray
from ray.exceptions import ActorUnavailableError, GetTimeoutError, RayActorError

from clear.config import ConfigError
from clear.rollout.pool_config import SimPoolConfig
from clear.rollout.sim_host import EnvFactory, SimulatorActor
from clear.rollout.sim_recovery import ActorRecovery, SimulatorUnavailable, _Call, _Failure
from clear.rollout.step_batch import EpisodeBook, Rows, StepBatch

log = logging.getLogger(__name__)


def actor_resources(config: SimPoolConfig, simulator_resource: str) -> dict[str, Any]:
    """What each simulator actor asks Ray for (``num_cpus``, ``num_gpus``, custom ``resources``); also
    what ``clear.cluster.resource_fit`` packs onto a cluster's nodes, so the two cannot drift apart."""
    pinned = {simulator_resource: config.simulator_resource_per_actor} if config.simulator_resource_per_actor else {}
    return {"resources": pinned, "num_cpus": config.num_cpus_per_actor, "num_gpus": config.num_gpus_per_actor}


class SimulatorPool(ActorRecovery):
    """``num_actors`` simulator actors x ``envs_per_actor`` envs, stepped in parallel with crash recovery.

    Each actor's envs form ``groups_per_actor`` contiguous groups; a group is the unit of one remote
    call. Global group ``q = actor * groups_per_actor + g`` holds the global envs ``group_env_range(q)``.
    ``step`` steps every env and waits (one call per actor: nothing to overlap). A double-buffering
    driver (``clear.rollout.stepper``) calls ``submit_step(q, ...)`` / ``wait`` / ``collect([q])`` per
    group instead: since Ray runs an actor's calls in submission order, the actor steps group g+1 while
    the driver handles group g's reply, and the resubmitted group g queues behind it, so the actor never
    idles between calls. With ``parallel_envs`` the actor is threaded and runs its groups' calls at the
    same time instead, in no guaranteed order: each call touches only its own envs (a ``reset_envs`` of
    some envs may run beside a step of others), and the host locks its shared counters.
    ``clear.rollout.sim_recovery`` has the crash semantics with several groups.
    """

    def __init__(self, config: SimPoolConfig, env_factory: EnvFactory, simulator_resource: str = "sim"):
        config.validate()
        if not simulator_resource or not simulator_resource.strip():
            raise ConfigError("simulator_resource must be a non-empty resource name")
        super().__init__(config.num_actors, config.envs_per_actor, config.groups_per_actor)
        self.config = config
        self.simulator_resource = simulator_resource
        actor_class = SimulatorActor.options(
            **actor_resources(config, simulator_resource),
            max_restarts=config.max_restarts,
            max_task_retries=0,  # a step must never be silently replayed on a restarted simulator
            # parallel_envs: the groups' calls run concurrently (each touches only its own envs).
            max_concurrency=config.groups_per_actor if config.parallel_envs else 1,
        )
        # Handles typed Any: Ray's stubs do not type the methods of an actor class built by ray.remote(Cls).
        self._actors = [
            actor_class.remote(env_factory, list(self.env_range(a)), config.autoreset, config.parallel_envs)
            for a in range(config.num_actors)
        ]
        self._pending = {}
        self._lost_idle = {}
        self._book = EpisodeBook(self.num_envs, config.autoreset)
        self._restarts = [0] * config.num_actors
        self._closed = False
        try:
            self._wait_until_started()
        except BaseException:
            self.close()
            raise

    # --- shape -------------------------------------------------------------------------------------

    @property
    def actors(self) -> list[Any]:
        """The actor handles (for introspection and tests; step through the pool)."""
        return list(self._actors)

    @property
    def restarts(self) -> list[int]:
        """Crashes / hangs the pool has recovered from, per actor."""
        return list(self._restarts)

    # --- stepping ----------------------------------------------------------------------------------

    def _reset_all(self, roots: list[int | None]) -> tuple[list[Any], list[dict]]:
        refs = [actor.reset.remote(self._actor_slice(roots, a)) for a, actor in enumerate(self._actors)]
        obs: list[Any] = []
        infos: list[dict] = []
        for a, reply in enumerate(self._gather(refs, self.config.restart_timeout_s)):
            if isinstance(reply, _Failure):
                # Nothing was in flight, so nothing is lost: restart and reset with the requested seeds.
                if reply.hung:
                    self._kill_for_restart(a)
                reply = self._recover(a, self._actor_slice(roots, a), reply)
            for env_obs, info in reply:
                obs.append(env_obs)
                infos.append(info)
        self._lost_idle.clear()  # every episode starts afresh, lost or not
        return obs, infos

    def _reset_some(
        self, envs: list[int], seeds: list[int | None], options: list[dict | None] | None, with_expert: bool
    ) -> tuple[list[Any], list[dict]]:
        """One call per actor. An actor found dead or restarted here is recovered (its other envs reported
        lost as in ``collect``) and the reset is done on the new process."""
        positions: dict[int, list[int]] = {}  # actor -> positions in envs, one call each
        for i, g in enumerate(envs):
            positions.setdefault(self.actor_of(g), []).append(i)

        def call(a: int) -> ray.ObjectRef:
            chosen = positions[a]
            base = a * self.envs_per_actor
            local = [envs[i] - base for i in chosen]
            opts = None if options is None else [options[i] for i in chosen]
            # The actor's other envs with episodes: a restarted process lacks them and says so (recovered here).
            held = [g - base for g in self.env_range(a) if self._book.episode_ids[g] >= 0 and g - base not in local]
            return self._actors[a].reset.remote([seeds[i] for i in chosen], opts, local, with_expert, held)

        actors = list(positions)
        replies = self._gather([call(a) for a in actors], self.config.restart_timeout_s)
        results: list[tuple[Any, dict]] = [(None, {})] * len(envs)
        for a, reply in zip(actors, replies, strict=True):
            if isinstance(reply, _Failure):
                self._lose_actor(a, reply, settled={})
                (reply,) = self._gather([call(a)], self.config.restart_timeout_s)
                if isinstance(reply, _Failure):
                    raise SimulatorUnavailable(a, f"failed again right after its restart: {reply.reason}")
            for i, result in zip(positions[a], reply, strict=True):
                results[i] = result
        self._book.reset(envs, seeds)
        self._supersede_losses(envs, results)
        return [obs for obs, _ in results], [info for _, info in results]

    def step(self, actions: Sequence[Any], with_expert: bool = False) -> StepBatch:
        """Step every env once with ``actions`` (flat, actor-major; None skips an env) and wait for all.

        A synchronous step has nothing to overlap, so it sends one call per actor for all its groups
        (one Ray round trip instead of ``groups_per_actor``); rows, crash handling and lost-episode
        reporting are exactly those of submitting and collecting every group.
        """
        self._start_step(actions)
        m = self.envs_per_group
        for a in range(self.num_actors):
            groups = self.actor_groups(a)
            if any(q in self._lost_idle for q in groups):  # lost rows to report: per group (no step for those)
                for q in groups:
                    self.submit_step(q, actions[q * m : (q + 1) * m], with_expert=with_expert)
                continue
            ref = self._actors[a].step.remote(self._actor_slice(actions, a), with_expert)
            for q in groups:
                self._pending[q] = _Call(ref, with_expert, part=self._group_slots[q - groups.start])
        return self.collect(range(self.num_groups))

    def submit_step(self, group_index: int, actions: Sequence[Any], with_expert: bool = False) -> ray.ObjectRef:
        """Start one step of group ``group_index`` (one action per env of ``group_env_range``), no waiting.

        ``collect`` fetches it; ``wait`` tells which groups are ready. The returned ref is only for
        ``ray.wait`` (it is a ready placeholder when the group's envs were lost: see ``sim_recovery``).
        A ``None`` action skips its env (an inactive row).
        """
        actor_index, slots = self._start_group_step(group_index, actions)
        lost = self._lost_idle.get(group_index)
        if lost is not None:  # its episodes were reset by a recovery: report the loss instead of stepping
            if with_expert and not lost.with_expert:
                self._attach_experts(lost, actor_index, slots)
            self._pending[group_index] = _Call(None, with_expert, self._lost_idle.pop(group_index))
            return ray.put(None)
        ref = self._actors[actor_index].step.remote(actions, with_expert, slots)
        self._pending[group_index] = _Call(ref, with_expert)
        return ref

    def wait(self, group_indices: Sequence[int], num_returns: int = 1, timeout: float | None = None) -> list[int]:
        """Block until ``num_returns`` of the given in-flight groups can be collected; return those ready.

        Like ``ray.wait``: at most ``num_returns`` groups, in the given order; fewer after ``timeout``.
        """
        groups = self._check_wait(group_indices, num_returns)
        ready = {q for q in groups if self._pending[q].lost is not None}
        live: dict[ray.ObjectRef, list[int]] = {}  # one call may carry several groups (see step)
        for q in groups:
            if q not in ready:
                live.setdefault(self._pending[q].live_ref(), []).append(q)
        deadline = None if timeout is None else time.monotonic() + timeout
        while live and len(ready) < num_returns:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            # Up to all the groups still needed at once: one ray.wait returns every ref ready by the deadline.
            needed = min(num_returns - len(ready), len(live))
            done, _ = ray.wait(list(live), num_returns=needed, timeout=remaining)
            for ref in done:
                ready.update(live.pop(ref))
            if not done or remaining == 0.0:
                break
        return [q for q in groups if q in ready][:num_returns]

    def collect(self, group_indices: Sequence[int], timeout_s: float | None = None) -> StepBatch:
        """Wait for the in-flight steps of ``group_indices`` and return their rows in that order.

        Crashed or hung actors are restarted and their envs reported as lost episodes (see
        ``sim_recovery`` for several groups per actor); raises ``SimulatorUnavailable`` if one cannot come
        back (the other replies of this call are dropped). ``timeout_s`` (default ``step_timeout_s``) is
        the longest wait for the replies: the completion-driven stepper passes 0 for a group it has
        already waited on for ``step_timeout_s``, so a hang is declared without a second wait.
        """
        groups = self._check_in_flight(group_indices, self._pending)
        try:
            live = [q for q in groups if self._pending[q].lost is None]
            refs = list(dict.fromkeys(self._pending[q].live_ref() for q in live))  # one call may carry several groups
            timeout = self.config.step_timeout_s if timeout_s is None else timeout_s
            by_ref = dict(zip(refs, self._gather(refs, timeout), strict=True))  # one reply per ref
            replies = {}
            for q in live:
                reply, part = by_ref[self._pending[q].live_ref()], self._pending[q].part
                replies[q] = reply[part] if part is not None and not isinstance(reply, _Failure) else reply
            for q in live:
                if isinstance(replies[q], _Failure) and self._pending[q].lost is None:  # once per actor
                    self._lose_actor(self.group_actor(q), replies[q], settled=replies)
            rows = Rows()
            for q in groups:
                call = self._pending[q]
                if call.lost is not None:
                    self._add_lost_rows(rows, q, call.lost)
                else:
                    self._book.add_step_rows(rows, self.group_env_range(q), replies[q])
            return rows.to_batch()
        finally:
            for q in groups:
                self._pending.pop(q, None)

    # --- other batched calls -----------------------------------------------------------------------

    def expert_actions(self) -> list[Any]:
        """Expert action for every env's current observation (flat, actor-major).

        Raises ``MissingExpertError`` if the envs have no expert. Crash recovery happens in ``step``
        only; prefer ``step(..., with_expert=True)``, which also saves this round trip.
        """
        return self._call_all("expert_actions", flatten=True)

    def render(self) -> list[Any]:
        """One frame per env (flat, actor-major)."""
        return self._call_all("render", flatten=True)

    def placement(self) -> list[str]:
        """Ray node id of each actor."""
        return self._call_all("node_id")

    def pids(self) -> list[int]:
        """OS process id of each actor."""
        return self._call_all("pid")

    def timing(self) -> list[dict[str, float] | None]:
        """Per-actor cumulative env time (see ``SimulatorHost.timing``); None for an actor that is down.

        Monitoring must not turn a simulator crash into a failure: a dead or restarting actor gives None
        here, and the next step reports its episodes lost and recovers it.
        """
        self._require_open()
        refs = [actor.timing.remote() for actor in self._actors]
        replies: list[dict[str, float] | None] = []
        for ref in refs:
            try:
                replies.append(ray.get(ref, timeout=self.config.step_timeout_s))
            except (RayActorError, ActorUnavailableError, GetTimeoutError):
                replies.append(None)
        return replies

    def _release(self) -> None:
        """Kill all actors, no restart (``close``)."""
        self._lost_idle.clear()
        for actor in self._actors:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # noqa: BLE001 - already dead or Ray already shut down
                pass

    # --- internals ---------------------------------------------------------------------------------

    def _wait_until_started(self) -> None:
        """Block until every actor runs, so placement problems surface here and not on the first step."""
        refs = [actor.pid.remote() for actor in self._actors]
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=self.config.restart_timeout_s)
        ready_set = set(ready)
        for a, ref in enumerate(refs):
            if ref not in ready_set:
                raise SimulatorUnavailable(
                    a,
                    f"not started within {self.config.restart_timeout_s}s; it needs "
                    f"{{{self.simulator_resource!r}: {self.config.simulator_resource_per_actor}}} and "
                    f"{self.config.num_cpus_per_actor} CPU, the cluster has {ray.cluster_resources()} "
                    f"of which {ray.available_resources()} are free",
                )
            try:
                ray.get(ref)
            except RayActorError as error:
                raise SimulatorUnavailable(a, f"failed to start: {error}") from error

    def _call_all(self, method: str, flatten: bool = False) -> list[Any]:
        self._require_open()
        refs = [getattr(actor, method).remote() for actor in self._actors]
        try:
            replies = ray.get(refs, timeout=self.config.step_timeout_s)
        except GetTimeoutError as error:
            raise TimeoutError(
                f"{method}() got no reply from all actors within {self.config.step_timeout_s}s"
            ) from error
        return [item for reply in replies for item in reply] if flatten else replies
