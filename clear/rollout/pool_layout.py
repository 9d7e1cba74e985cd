"""The env / group / actor layout both simulator pools share, and its argument checks.

Env indexing is actor-major: actor ``a`` hosts the global envs ``a*K .. a*K+K-1``; flat action and
observation lists follow that order. With G groups per actor and M = K/G, global group ``q = a*G + g``
is the envs ``q*M .. q*M+M-1`` (local envs ``g*M ..`` of actor ``a``); a group is the unit of one step
call, and one step may be in flight per group.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import Any

import numpy as np


class PoolLayout:
    """Shape of a pool (``num_actors`` x ``envs_per_actor`` envs in ``groups_per_actor`` groups each)."""

    def __init__(self, num_actors: int, envs_per_actor: int, groups_per_actor: int):
        self._num_actors, self._envs_per_actor, self._groups_per_actor = num_actors, envs_per_actor, groups_per_actor
        m = self.envs_per_group
        self._group_slots = [slice(g * m, (g + 1) * m) for g in range(groups_per_actor)]  # local envs

    @property
    def num_actors(self) -> int:
        return self._num_actors

    @property
    def envs_per_actor(self) -> int:
        return self._envs_per_actor

    @property
    def groups_per_actor(self) -> int:
        return self._groups_per_actor

    @property
    def envs_per_group(self) -> int:
        return self._envs_per_actor // self._groups_per_actor

    @property
    def num_envs(self) -> int:
        return self._num_actors * self._envs_per_actor

    @property
    def num_groups(self) -> int:
        return self._num_actors * self._groups_per_actor

    def env_range(self, actor_index: int) -> range:
        """Global indices of the envs hosted by ``actor_index``."""
        k = self._envs_per_actor
        return range(actor_index * k, (actor_index + 1) * k)

    def actor_of(self, env_index: int) -> int:
        return env_index // self._envs_per_actor

    def group_of(self, env_index: int) -> int:
        """The group holding global env ``env_index``."""
        return env_index // self.envs_per_group

    def group_env_range(self, group_index: int) -> range:
        """Global indices of the envs of group ``group_index`` (contiguous, actor-major)."""
        self._check_group_index(group_index)
        m = self.envs_per_group
        return range(group_index * m, (group_index + 1) * m)

    def group_actor(self, group_index: int) -> int:
        """The actor hosting group ``group_index``."""
        self._check_group_index(group_index)
        return group_index // self._groups_per_actor

    def actor_groups(self, actor_index: int) -> range:
        """Global indices of the groups of ``actor_index``."""
        self._check_actor_index(actor_index)
        g = self._groups_per_actor
        return range(actor_index * g, (actor_index + 1) * g)

    # --- argument checks ---------------------------------------------------------------------------

    def _actor_slice(self, values: Sequence[Any], actor_index: int) -> Sequence[Any]:
        envs = self.env_range(actor_index)
        return values[envs.start : envs.stop]

    def _check_actor_index(self, actor_index: int) -> None:
        if not 0 <= actor_index < self._num_actors:
            raise IndexError(f"actor_index must be in [0, {self._num_actors}), got {actor_index}")

    def _check_group_index(self, group_index: int) -> None:
        if (
            isinstance(group_index, bool)
            or not isinstance(group_index, (int, np.integer))
            or not (0 <= group_index < self.num_groups)
        ):
            raise IndexError(
                f"group_index must be an int in [0, {self.num_groups}) ({self._num_actors} actors x "
                f"{self._groups_per_actor} groups), got {group_index!r}"
            )

    def _check_all_actions(self, actions: Sequence[Any]) -> None:
        if len(actions) != self.num_envs:
            raise ValueError(
                f"expected {self.num_envs} actions (one per env: {self._num_actors} actors x "
                f"{self._envs_per_actor} envs), got {len(actions)}"
            )

    def _check_group_actions(self, group_index: int, actions: Sequence[Any]) -> None:
        self._check_group_index(group_index)
        m = self.envs_per_group
        if len(actions) != m:
            envs = self.group_env_range(group_index)
            raise ValueError(
                f"expected {m} actions for group {group_index} (actor {self.group_actor(group_index)}, envs "
                f"{envs.start}..{envs.stop - 1}), got {len(actions)}"
            )

    def _check_env_indices(self, env_indices: Sequence[int], what: str) -> list[int]:
        envs = [int(g) for g in env_indices]
        bad = [g for g in envs if not 0 <= g < self.num_envs]
        if bad or len(set(envs)) != len(envs):
            raise IndexError(f"{what} must be distinct env indices in [0, {self.num_envs}), got {list(env_indices)}")
        return envs

    def _check_distinct_groups(self, group_indices: Sequence[int]) -> list[int]:
        groups = list(group_indices)
        for q in groups:
            self._check_group_index(q)
        groups = [int(q) for q in groups]
        if len(set(groups)) != len(groups):
            raise ValueError(f"group indices must be distinct, got {groups}")
        return groups

    def _check_in_flight(self, group_indices: Sequence[int], in_flight: Collection[int]) -> list[int]:
        groups = self._check_distinct_groups(group_indices)
        missing = [q for q in groups if q not in in_flight]
        if missing:
            raise RuntimeError(f"no step in flight on groups {missing}; submit_step() first")
        return groups

    def _check_reset_args(
        self,
        env_indices: Sequence[int],
        seeds: Sequence[int | None],
        options: Sequence[dict | None] | None,
        busy_groups: Collection[int],
    ) -> tuple[list[int], list[int | None], list[dict | None] | None]:
        """``reset_envs``' checks: distinct envs, one seed (and option) each, none in a group in flight."""
        envs = self._check_env_indices(env_indices, "env_indices")
        if len(seeds) != len(envs):
            raise ValueError(f"expected {len(envs)} seeds (one per env to reset), got {len(seeds)}")
        for seed in seeds:
            self._check_seed(seed)
        if options is not None:
            if len(options) != len(envs):
                raise ValueError(
                    f"expected {len(envs)} options (one dict or None per env to reset), got {len(options)}"
                )
            bad = [o for o in options if o is not None and not isinstance(o, dict)]
            if bad:
                raise TypeError(f"options must be dicts or None, got {bad[0]!r}")
        busy = sorted({self.group_of(g) for g in envs} & set(busy_groups))
        if busy:
            raise RuntimeError(f"reset_envs() on envs of groups {busy} with steps in flight; collect() them first")
        return envs, [None if s is None else int(s) for s in seeds], None if options is None else list(options)

    @staticmethod
    def _check_seed(seed: int | None) -> None:
        if seed is not None and seed < 0:
            raise ValueError(f"seed must be None or >= 0, got {seed}")
