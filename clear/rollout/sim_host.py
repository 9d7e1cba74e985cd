"""The simulator host: K gymnasium envs in one process, stepped as a batch; and its Ray actor form.

Why: one remote call should step several envs, amortising Ray's per-call cost. ``SimulatorHost`` is that
batch of envs; ``SimulatorActor`` is the same class as a Ray actor (the Ray pool's unit), and the
in-process pool (``clear.rollout.local_pool``) hosts it directly, so both pools run identical env code.

Conventions (shared with the pools, see ``clear.rollout.sim_pool``):

* Autoreset on (default) is gymnasium's "same-step" mode: when a step ends an episode, the host resets
  that env at once; ``obs`` is the first observation of the next episode and ``info`` the reset info plus
  ``info["final_obs"]`` / ``info["final_info"]``. The n-th autoreset after an explicit reset is seeded
  ``derive_seed(seed of that reset, n)``.
* Autoreset off: a step that ends an episode returns the final observation and info as they are (the env's
  ``episode_metrics`` included) and the env is *finished*: stepping it again before a reset raises
  ``EpisodeFinished``. The episode runner drives evaluation routes this way, one job per reset.
* A ``None`` action skips that env for the call (its reply is ``None``): how a caller steps a group
  in which some envs are finished or idle.
* Every reset info carries the seed it used under ``info["episode_seed"]``.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, cast, overload

import gymnasium as gym
import numpy as np
import ray

EnvFactory = Callable[[int], gym.Env]
"""Picklable callable building one env from its global index (use the index for seeding / ports)."""

EnvSlots = slice | Sequence[int] | None
"""Local envs of one ``SimulatorHost`` (a slice or local indices); None means all of them."""

StepReply = tuple[Any, float, bool, bool, dict]
"""(obs, reward, terminated, truncated, info) of one env step."""


@overload
def derive_seed(root: int, *path: int) -> int: ...
@overload
def derive_seed(root: None, *path: int) -> None: ...
def derive_seed(root: int | None, *path: int) -> int | None:
    """A deterministic, well-mixed child seed of ``root`` along ``path``; unseeded (None) stays None."""
    if root is None:
        return None
    return int(np.random.SeedSequence(root, spawn_key=tuple(int(p) for p in path)).generate_state(1)[0])


class MissingExpertError(AttributeError):
    """The env has no ``expert_action()`` method, so it cannot provide expert labels."""


class EnvsNotReset(RuntimeError):
    """The host was asked to step envs it never reset: it is a fresh (restarted) process."""


class EpisodeFinished(RuntimeError):
    """With autoreset off, an env whose episode ended was stepped again before a reset."""


class SimulatorHost:
    """K gymnasium envs in one process, stepped as a batch (autoreset on or off; see module docstring).

    ``SimulatorActor`` is this class as a Ray actor; the local pool and the benchmarks run it in-process.
    """

    def __init__(
        self, env_factory: EnvFactory, env_indices: Sequence[int], autoreset: bool = True, parallel_envs: bool = False
    ):
        self._env_indices = [int(i) for i in env_indices]
        # Step a call's envs concurrently in threads: for envs that wait on a simulator server (two CARLA
        # servers per actor, as in the paper), a call then takes the slowest env's latency, not the sum.
        # With parallel_envs the pool also runs this host's group calls concurrently (a threaded actor):
        # the calls touch disjoint envs, and the shared counters take this lock.
        self._threads = ThreadPoolExecutor(len(env_indices)) if parallel_envs and len(env_indices) > 1 else None
        self._counters = threading.Lock()
        self._envs = [env_factory(i) for i in self._env_indices]
        self.autoreset = bool(autoreset)
        k = len(self._envs)
        self._roots: list[int | None] = [None] * k  # seed of each env's last explicit reset
        self._episodes = [0] * k  # autoresets since that reset, per env
        self._was_reset = [False] * k  # a fresh process has reset nothing
        self._finished = [False] * k  # autoreset off: the episode ended, the env awaits a reset
        self._started = time.monotonic()
        self._env_seconds = 0.0
        self._step_call_seconds = 0.0  # inside step() calls: env time plus expert and autoreset bookkeeping
        self._step_calls = 0
        self._steps = 0
        self._resets = 0

    # --- batched env API ---------------------------------------------------------------------------

    def reset(
        self,
        seeds: Sequence[int | None],
        options: Sequence[dict | None] | None = None,
        envs: EnvSlots = None,
        with_expert: bool = False,
        expect_reset: Sequence[int] = (),
    ) -> list[tuple[Any, dict]]:
        """Reset the envs in ``envs`` (None: all); ``seeds[i]`` seeds the i-th and roots its autoreset seeds.

        ``options[i]`` (None or a dict, e.g. ``{"route_id": 7}``) goes to that env's ``reset``; autoresets
        pass no options. With ``with_expert`` each info carries ``expert_action`` for the reset observation.
        ``expect_reset``: local envs the caller holds episodes of; if this process never reset one of them
        it is a restarted one, and the call raises ``EnvsNotReset`` before resetting anything.
        """
        slots = self._slots(envs)
        self._check_count(seeds, "seeds", len(slots))
        if options is not None:
            self._check_count(options, "options", len(slots))
        self._require_reset("reset", self._slots(list(expect_reset)))
        results = []
        for i, k in enumerate(slots):
            seed = seeds[i]
            self._roots[k] = None if seed is None else int(seed)
            self._episodes[k] = 0
            obs, info = self._reset_env(k, self._roots[k], None if options is None else options[i])
            self._was_reset[k], self._finished[k] = True, False
            if with_expert:
                info["expert_action"] = self._expert_action(k)
            results.append((obs, info))
        return results

    def step(self, actions: Sequence[Any], with_expert: bool = False, envs: EnvSlots = None) -> list[StepReply | None]:
        """Step the envs in ``envs`` once (a slice or local indices; None: all), one action each in order.

        A ``None`` action skips its env (reply ``None``); the envs not selected stay untouched. With
        ``with_expert`` each info also carries ``expert_action`` for the returned observation (not for an
        env that just finished with autoreset off: it acts no more), saving a second round trip.
        """
        call_started = time.perf_counter()
        slots = self._slots(envs)
        self._check_count(actions, "actions", len(slots))
        self._require_reset("step", [k for k, a in zip(slots, actions, strict=True) if a is not None])
        finished = [
            self._env_indices[k] for k, a in zip(slots, actions, strict=True) if a is not None and self._finished[k]
        ]
        if finished:
            raise EpisodeFinished(
                f"envs {finished} finished their episodes and autoreset is off: reset them or pass None as "
                "their actions"
            )
        stepping = [(k, action) for k, action in zip(slots, actions, strict=True) if action is not None]
        if self._threads is not None and len(stepping) > 1:
            transitions = list(self._threads.map(lambda item: self._timed_step(*item), stepping))
        else:
            transitions = [self._timed_step(k, action) for k, action in stepping]
        by_slot = dict(zip((k for k, _ in stepping), transitions, strict=True))
        results: list[StepReply | None] = []
        for k, action in zip(slots, actions, strict=True):  # lengths checked above
            if action is None:
                results.append(None)
                continue
            (obs, reward, terminated, truncated, info), seconds = by_slot[k]
            with self._counters:
                self._env_seconds += seconds
                self._steps += 1
            ended = bool(terminated or truncated)
            if ended and self.autoreset:
                self._episodes[k] += 1
                final_obs, final_info = obs, info
                obs, info = self._reset_env(k, derive_seed(self._roots[k], self._episodes[k]), None)
                info["final_obs"] = final_obs
                info["final_info"] = final_info
            elif ended:
                self._finished[k] = True
            if with_expert and not self._finished[k]:
                info = dict(info)
                info["expert_action"] = self._expert_action(k)
            results.append((obs, float(reward), bool(terminated), bool(truncated), info))
        with self._counters:
            self._step_calls += 1
            self._step_call_seconds += time.perf_counter() - call_started
        return results

    def expert_actions(self, envs: EnvSlots = None) -> list[Any]:
        """The expert's action for the current observation of each env in ``envs`` (None: all)."""
        slots = self._slots(envs)
        self._require_reset("expert_actions", slots)
        return [self._expert_action(k) for k in slots]

    def render(self) -> list[np.ndarray]:
        """One rendered frame per env (the envs must be built with an rgb_array render mode)."""
        self._require_reset("render", range(len(self._envs)))
        # gymnasium types render() over every render mode; in rgb_array mode it returns one ndarray frame.
        return [cast(np.ndarray, env.render()) for env in self._envs]

    def close(self) -> None:
        """Close every env (the in-process pool's close; a Ray actor's envs die with its process)."""
        for env in self._envs:
            env.close()

    # --- introspection -----------------------------------------------------------------------------

    def node_id(self) -> str:
        """Ray node id of the node this actor runs on."""
        return ray.get_runtime_context().get_node_id()

    def pid(self) -> int:
        """OS process id of this actor (it changes when Ray restarts the actor)."""
        return os.getpid()

    def incarnation(self) -> int:
        """How many times Ray has restarted this actor (0 for the first process)."""
        context = ray.get_runtime_context()
        actor_id = context.get_actor_id()  # None only outside an actor process
        restarts = None if actor_id is None else gcs_actor_field(actor_id, "NumRestarts")
        if restarts is not None:
            return int(restarts)
        return int(context.was_current_actor_reconstructed)  # fallback: only knows "restarted or not"

    def timing(self) -> dict[str, float]:
        """Cumulative env time, so callers can compute simulator utilisation (env_seconds / uptime_s).

        ``step_call_seconds`` is the time inside ``step()`` calls (``step_calls`` of them); the rest of
        ``uptime_s`` is spent outside them (Ray's per-call work, or idle waiting for the next call).
        """
        return {
            "env_seconds": self._env_seconds,
            "step_call_seconds": self._step_call_seconds,
            "step_calls": self._step_calls,
            "steps": self._steps,
            "resets": self._resets,
            "uptime_s": time.monotonic() - self._started,
        }

    # --- helpers -----------------------------------------------------------------------------------

    def _timed_step(self, k: int, action: Any) -> tuple[tuple, float]:
        """One env step and its seconds (touches only env ``k``: safe to run in a thread)."""
        started = time.perf_counter()
        transition = self._envs[k].step(action)
        return transition, time.perf_counter() - started

    def _reset_env(self, k: int, seed: int | None, options: dict | None) -> tuple[Any, dict]:
        started = time.perf_counter()
        obs, info = self._envs[k].reset(seed=seed, options=options)
        with self._counters:
            self._env_seconds += time.perf_counter() - started
            self._resets += 1
        info = dict(info)  # never mutate a dict the env may keep
        info["episode_seed"] = seed
        return obs, info

    def _expert_action(self, k: int) -> Any:
        expert = getattr(self._envs[k].unwrapped, "expert_action", None)
        if not callable(expert):
            raise MissingExpertError(
                f"env {self._env_indices[k]} ({type(self._envs[k].unwrapped).__name__}) has no expert_action() "
                "method; expert labels need an env that exposes one"
            )
        return expert()

    def _slots(self, envs: EnvSlots) -> Sequence[int]:
        k = len(self._envs)
        if envs is None:
            return range(k)
        if isinstance(envs, slice):
            return range(*envs.indices(k))
        slots = [int(e) for e in envs]
        if any(not 0 <= e < k for e in slots) or len(set(slots)) != len(slots):
            raise IndexError(f"envs must be distinct local env indices in [0, {k}), got {list(envs)}")
        return slots

    def _check_count(self, values: Sequence[Any], what: str, expected: int) -> None:
        which = "hosted" if expected == len(self._envs) else "selected"
        if len(values) != expected:
            raise ValueError(f"expected {expected} {what} (one per {which} env), got {len(values)}")

    def _require_reset(self, method: str, slots: Sequence[int]) -> None:
        never = [self._env_indices[k] for k in slots if not self._was_reset[k]]
        if never:
            raise EnvsNotReset(
                f"{method}() called on envs {never} before reset(): this actor process is new (first start "
                "or restart after a crash) or those envs were never reset"
            )


SimulatorActor = ray.remote(SimulatorHost)
"""``SimulatorHost`` as a Ray actor class; ``SimulatorPool`` sets its resources and restart policy."""


def gcs_actor_field(actor_id_hex: str, key: str) -> Any:
    """One field of an actor's GCS record (e.g. "State", "NumRestarts"), or None if unavailable.

    Uses Ray's private state API (pinned Ray 2.60); callers must work when it returns None.
    """
    try:
        from ray._private import state

        return state.actors(actor_id=actor_id_hex).get(key)
    except Exception:  # noqa: BLE001 - a best-effort hint, never a failure
        return None
