"""What both simulator pools share beyond their layout: open/closed state, steps in flight, the guards.

``SimulatorPool`` (Ray) and ``LocalSimulatorPool`` (in-process) differ in how a step reaches its envs,
not in what a call may do: every call first checks that the pool is open and that its arguments fit the
layout and the steps in flight, in the same order, so both pools refuse the same misuse with the same
message. Those checks, and the bookkeeping they read, live here once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Self

from clear.rollout.pool_layout import PoolLayout
from clear.rollout.sim_host import derive_seed
from clear.rollout.step_batch import EpisodeBook


class SimulatorPoolBase(PoolLayout):
    """The state and call guards of a simulator pool; a subclass sets the attributes in its ``__init__``."""

    _pending: dict[int, Any]  # group -> its step in flight (the subclass's own record of it)
    _book: EpisodeBook
    _closed: bool

    @property
    def in_flight(self) -> list[int]:
        """Groups with a step submitted and not yet collected."""
        return sorted(self._pending)

    def reset(self, seed: int | None = None, return_info: bool = False) -> list[Any] | tuple[list[Any], list[dict]]:
        """Reset all envs (env g gets ``derive_seed(seed, g)``); every env starts a new episode."""
        roots = self._start_reset(seed)
        obs, infos = self._reset_all(roots)
        self._book.reset(range(self.num_envs), roots)
        return (obs, infos) if return_info else obs

    def reset_envs(
        self,
        env_indices: Sequence[int],
        seeds: Sequence[int | None],
        options: Sequence[dict | None] | None = None,
        with_expert: bool = False,
    ) -> tuple[list[Any], list[dict]]:
        """Reset just the envs ``env_indices`` (global) with ``seeds`` and ``options`` (one each, or None).

        Synchronous; each env starts a new episode (new episode id, ``seeds[i]`` roots its later autoreset
        seeds). ``options[i]`` (e.g. ``{"route_id": 7}``) goes to the env's reset. With ``with_expert``
        each info carries ``expert_action`` for the reset observation. An env whose group has a step in
        flight cannot be reset (collect it first).
        """
        envs, checked_seeds, checked_options = self._start_reset_envs(env_indices, seeds, options)
        return self._reset_some(envs, checked_seeds, checked_options, with_expert)

    def _reset_all(self, roots: list[int | None]) -> tuple[list[Any], list[dict]]:
        """Reset every env with its seed in ``roots``; (observations, infos) in env order."""
        raise NotImplementedError

    def _reset_some(
        self, envs: list[int], seeds: list[int | None], options: list[dict | None] | None, with_expert: bool
    ) -> tuple[list[Any], list[dict]]:
        """Reset the checked ``envs`` and start their episodes in the book; (observations, infos) in order."""
        raise NotImplementedError

    def close(self) -> None:
        """Release every env (see ``_release``). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._pending.clear()
        self._release()

    def _release(self) -> None:
        """Free the envs or actors; called once, by the first ``close``."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- guards: what a call checks before it touches an env ---------------------------------------

    def _require_open(self) -> None:
        if self._closed:
            raise RuntimeError("the simulator pool is closed")

    def _start_reset(self, seed: int | None) -> list[int | None]:
        """Check a ``reset(seed)`` and return each env's seed (``derive_seed(seed, g)`` for env g)."""
        self._require_open()
        if self._pending:
            raise RuntimeError(f"reset() with steps in flight on groups {self.in_flight}; collect() them first")
        self._check_seed(seed)
        return [derive_seed(seed, g) for g in range(self.num_envs)]

    def _start_reset_envs(
        self, env_indices: Sequence[int], seeds: Sequence[int | None], options: Sequence[dict | None] | None
    ) -> tuple[list[int], list[int | None], list[dict | None] | None]:
        """Check a ``reset_envs`` call; returns its envs, seeds and options as ``_check_reset_args`` does."""
        self._require_open()
        return self._check_reset_args(env_indices, seeds, options, busy_groups=self._pending)

    def _start_step(self, actions: Sequence[Any]) -> None:
        """Check a ``step(actions)`` of every env: one action per env and no group in flight."""
        self._require_open()
        self._check_all_actions(actions)
        self._book.check_actions(range(self.num_envs), actions)
        if self._pending:
            raise RuntimeError(f"step() with steps in flight on groups {self.in_flight}; collect() them first")

    def _start_group_step(self, group_index: int, actions: Sequence[Any]) -> tuple[int, slice]:
        """Check a ``submit_step`` of one group; returns its actor and the group's local env slots."""
        self._require_open()
        self._check_group_actions(group_index, actions)
        if group_index in self._pending:
            raise RuntimeError(f"group {group_index} already has a step in flight; collect() it first")
        self._book.check_actions(self.group_env_range(group_index), actions)
        actor_index, g = divmod(group_index, self.groups_per_actor)
        return actor_index, self._group_slots[g]

    def _check_wait(self, group_indices: Sequence[int], num_returns: int) -> list[int]:
        """Check a ``wait`` call; returns its groups (distinct, all in flight)."""
        groups = self._check_in_flight(group_indices, self._pending)
        if not 1 <= num_returns <= len(groups):
            raise ValueError(f"num_returns must be in [1, {len(groups)}], got {num_returns}")
        return groups
