"""The in-process simulator pool: ``SimulatorPool``'s interface with its ``SimulatorHost``s in this process.

Why: unit tests and a laptop evaluation should drive envs through the same engine as a stage, without
starting a Ray cluster. ``LocalSimulatorPool`` hosts one ``SimulatorHost`` per "actor" in this process and
keeps the Ray pool's layout (``clear.rollout.pool_layout``), seeding (``derive_seed``), episode-id
bookkeeping and ``StepBatch`` rows (``clear.rollout.step_batch``), so a consumer sees the same rows from
either pool for the same seeds. ``submit_step`` runs the step at once (there is no other process to
overlap with); ``wait`` then has every submitted group ready. There is no crash recovery: an env's
exception propagates to the caller.

``build_pool`` picks the pool from ``SimPoolConfig.backend`` ("ray", the default for stages, or "local").
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from clear.rollout.pool_base import SimulatorPoolBase
from clear.rollout.sim_host import EnvFactory, SimulatorHost, StepReply
from clear.rollout.sim_pool import SimPoolConfig, SimulatorPool
from clear.rollout.step_batch import EpisodeBook, Rows, StepBatch

LOCAL_NODE = "local"  # placement() of an in-process "actor"


class LocalSimulatorPool(SimulatorPoolBase):
    """``num_actors`` x ``envs_per_actor`` envs in this process, with ``SimulatorPool``'s interface.

    The Ray-only settings of ``SimPoolConfig`` (resources, restarts, timeouts) do not apply.
    """

    def __init__(self, config: SimPoolConfig, env_factory: EnvFactory, simulator_resource: str = "sim"):
        config.validate()
        super().__init__(config.num_actors, config.envs_per_actor, config.groups_per_actor)
        self.config = config
        self.simulator_resource = simulator_resource  # kept for the shared interface; nothing is placed
        self._hosts = [
            SimulatorHost(env_factory, self.env_range(a), config.autoreset, config.parallel_envs)
            for a in range(self.num_actors)
        ]
        self._pending: dict[int, list[StepReply | None]] = {}  # group -> its (already computed) reply
        self._book = EpisodeBook(self.num_envs, config.autoreset)
        self._closed = False

    # --- shape -------------------------------------------------------------------------------------

    @property
    def actors(self) -> list[SimulatorHost]:
        """The hosts (for introspection and tests; step through the pool)."""
        return list(self._hosts)

    @property
    def restarts(self) -> list[int]:
        """Always zeros: an in-process pool has no crash recovery."""
        return [0] * self.num_actors

    # --- stepping ----------------------------------------------------------------------------------

    def _reset_all(self, roots: list[int | None]) -> tuple[list[Any], list[dict]]:
        replies = [item for a, host in enumerate(self._hosts) for item in host.reset(self._actor_slice(roots, a))]
        return [o for o, _ in replies], [info for _, info in replies]

    def _reset_some(
        self, envs: list[int], seeds: list[int | None], options: list[dict | None] | None, with_expert: bool
    ) -> tuple[list[Any], list[dict]]:
        results: list[tuple[Any, dict]] = []
        for i, g in enumerate(envs):  # one env per call keeps the rows in the caller's order
            a = self.actor_of(g)
            opts = None if options is None else [options[i]]
            results += self._hosts[a].reset([seeds[i]], opts, [g - a * self.envs_per_actor], with_expert)
        self._book.reset(envs, seeds)
        return [obs for obs, _ in results], [info for _, info in results]

    def step(self, actions: Sequence[Any], with_expert: bool = False) -> StepBatch:
        """Step every env once with ``actions`` (flat, actor-major; None skips an env)."""
        self._start_step(actions)
        rows = Rows()
        for a, host in enumerate(self._hosts):
            self._book.add_step_rows(rows, self.env_range(a), host.step(self._actor_slice(actions, a), with_expert))
        return rows.to_batch()

    def submit_step(self, group_index: int, actions: Sequence[Any], with_expert: bool = False) -> None:
        """Step group ``group_index`` now (one action per env; None skips one); ``collect`` returns its rows."""
        actor_index, slots = self._start_group_step(group_index, actions)
        self._pending[group_index] = self._hosts[actor_index].step(actions, with_expert, slots)

    def wait(self, group_indices: Sequence[int], num_returns: int = 1, timeout: float | None = None) -> list[int]:
        """Every submitted group is ready: the first ``num_returns`` of ``group_indices``."""
        return self._check_wait(group_indices, num_returns)[:num_returns]

    def collect(self, group_indices: Sequence[int], timeout_s: float | None = None) -> StepBatch:
        """The rows of the submitted steps of ``group_indices``, in that order (already computed: no timeout)."""
        groups = self._check_in_flight(group_indices, self._pending)
        rows = Rows()
        for q in groups:
            self._book.add_step_rows(rows, self.group_env_range(q), self._pending.pop(q))
        return rows.to_batch()

    # --- other batched calls -----------------------------------------------------------------------

    def expert_actions(self) -> list[Any]:
        """Expert action for every env's current observation (flat, actor-major)."""
        self._require_open()
        return [e for host in self._hosts for e in host.expert_actions()]

    def render(self) -> list[Any]:
        """One frame per env (flat, actor-major)."""
        self._require_open()
        return [frame for host in self._hosts for frame in host.render()]

    def placement(self) -> list[str]:
        """``"local"`` per actor: every host runs in this process."""
        self._require_open()
        return [LOCAL_NODE] * self.num_actors

    def pids(self) -> list[int]:
        """This process's id, per actor."""
        self._require_open()
        return [os.getpid()] * self.num_actors

    def timing(self) -> list[dict[str, float] | None]:
        """Per-host cumulative env time (see ``SimulatorHost.timing``)."""
        self._require_open()
        return [host.timing() for host in self._hosts]

    def _release(self) -> None:
        """Close every env (``close``)."""
        for host in self._hosts:
            host.close()


Pool = SimulatorPool | LocalSimulatorPool
"""Either simulator pool: what the stepper and its consumers drive."""


def build_pool(config: SimPoolConfig, env_factory: EnvFactory, simulator_resource: str = "sim") -> Pool:
    """The pool ``config.backend`` names: the Ray pool ("ray"; needs a connected cluster) or the local one."""
    config.validate()
    if config.backend == "local":
        return LocalSimulatorPool(config, env_factory, simulator_resource)
    return SimulatorPool(config, env_factory, simulator_resource)
