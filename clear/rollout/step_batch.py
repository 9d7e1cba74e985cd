"""What one pool step returns (``StepBatch``) and the per-env bookkeeping both pools build it with.

Episode ids: a pool numbers episodes per env (0 after the first reset, +1 on every reset: explicit,
autoreset or loss). ``StepBatch.prev_episode_ids`` is the episode a transition belongs to and
``StepBatch.episode_ids`` the episode of the returned observation; they differ exactly where
``new_episode`` is True, so a consumer can assert that no trajectory mixes two episodes. With autoreset
off, the step that ends an episode returns its final observation, so both ids are that episode's.

``EpisodeBook`` keeps those ids, the seed of each env's last explicit reset (the root of its autoreset and
recovery seeds) and, with autoreset off, which envs finished; the Ray pool and the local pool share it, so
they number episodes and build rows identically.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clear.rollout.sim_host import StepReply


@dataclass
class LostEpisode:
    """An episode that was in flight on an actor that crashed or hung; its trajectory must be dropped."""

    env_index: int
    actor_index: int
    reason: str


@dataclass
class StepBatch:
    """One step over a set of envs (all envs for ``step``), rows in ``env_indices`` order."""

    # Global env index of each row.
    env_indices: np.ndarray
    # Observation to act on next (first observation of a new episode where ``new_episode``; None where
    # the row is inactive).
    obs: list
    # Reward of the transition just taken (0 for lost and inactive rows).
    rewards: np.ndarray
    # The transition ended its episode by termination / truncation (False for lost and inactive rows).
    terminated: np.ndarray
    truncated: np.ndarray
    # Per-row info: reset info plus ``final_obs`` / ``final_info`` after an autoreset ({} if inactive).
    infos: list[dict]
    # The episode in flight was lost to a simulator crash; obs is a fresh reset observation.
    lost: np.ndarray
    # ``obs`` starts a new episode (autoreset or loss).
    new_episode: np.ndarray
    # Episode id of ``obs``.
    episode_ids: np.ndarray
    # Episode id the transition (reward / terminated / truncated) belongs to.
    prev_episode_ids: np.ndarray
    # One event per lost row.
    lost_episodes: list[LostEpisode] = field(default_factory=list)
    # The env was stepped (False: its action was None, or it was not run; nothing happened to it).
    # Lost rows are active.
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return len(self.obs)


class Rows:
    """Accumulates per-env rows of a ``StepBatch``."""

    _COLUMNS = (
        "env_indices",
        "obs",
        "rewards",
        "terminated",
        "truncated",
        "infos",
        "lost",
        "episode_ids",
        "prev_episode_ids",
        "active",
    )

    def __init__(self) -> None:
        self.columns: dict[str, list] = {name: [] for name in self._COLUMNS}
        self.lost_episodes: list[LostEpisode] = []

    def add(
        self, env_index, obs, reward, terminated, truncated, info, lost, episode_id, prev_episode_id, active=True
    ) -> None:
        values = (env_index, obs, reward, terminated, truncated, info, lost, episode_id, prev_episode_id, active)
        for column, value in zip(self.columns.values(), values, strict=True):
            column.append(value)

    def to_batch(self) -> StepBatch:
        c = self.columns
        episode_ids = np.asarray(c["episode_ids"], dtype=np.int64)
        prev_episode_ids = np.asarray(c["prev_episode_ids"], dtype=np.int64)
        return StepBatch(
            env_indices=np.asarray(c["env_indices"], dtype=np.int64),
            obs=c["obs"],
            rewards=np.asarray(c["rewards"], dtype=np.float64),
            terminated=np.asarray(c["terminated"], dtype=bool),
            truncated=np.asarray(c["truncated"], dtype=bool),
            infos=c["infos"],
            lost=np.asarray(c["lost"], dtype=bool),
            new_episode=episode_ids != prev_episode_ids,
            episode_ids=episode_ids,
            prev_episode_ids=prev_episode_ids,
            lost_episodes=self.lost_episodes,
            active=np.asarray(c["active"], dtype=bool),
        )


class EpisodeBook:
    """Per-env episode ids, seed roots and finished flags of a pool (see module docstring)."""

    def __init__(self, num_envs: int, autoreset: bool):
        self.autoreset = autoreset
        self.episode_ids = np.full(num_envs, -1, dtype=np.int64)  # -1: never reset
        self.roots: list[int | None] = [None] * num_envs  # seed of each env's last explicit reset
        self.finished = np.zeros(num_envs, dtype=bool)  # autoreset off: episode ended, awaiting a reset

    def reset(self, envs: Iterable[int], seeds: Sequence[int | None]) -> None:
        """Envs ``envs`` were reset with ``seeds``: a new episode each."""
        for g, seed in zip(envs, seeds, strict=True):
            self.roots[g] = seed
            self.episode_ids[g] += 1
            self.finished[g] = False

    def check_actions(self, envs: Sequence[int], actions: Sequence[Any]) -> None:
        """Refuse, before anything is sent, an action for an env that was never reset or has finished."""
        stepped = [g for g, a in zip(envs, actions, strict=True) if a is not None]
        never = [g for g in stepped if self.episode_ids[g] < 0]
        if never:
            raise RuntimeError(f"envs {never} were never reset: call reset() or reset_envs() before stepping them")
        finished = [g for g in stepped if self.finished[g]]
        if finished:
            raise RuntimeError(
                f"envs {finished} finished their episodes and autoreset is off: reset them (reset_envs) or pass "
                "None as their actions"
            )

    def add_step_rows(self, rows: Rows, envs: Sequence[int], reply: Sequence[StepReply | None]) -> None:
        """The rows of one host step reply (``None``: the env was skipped, an inactive row)."""
        for g, item in zip(envs, reply, strict=True):
            current = int(self.episode_ids[g])
            if item is None:
                rows.add(g, None, 0.0, False, False, {}, False, current, current, active=False)
                continue
            obs, reward, terminated, truncated, info = item
            if terminated or truncated:
                if self.autoreset:
                    self.episode_ids[g] += 1  # obs is the next episode's first observation
                else:
                    self.finished[g] = True
            rows.add(g, obs, reward, terminated, truncated, info, False, int(self.episode_ids[g]), current)
