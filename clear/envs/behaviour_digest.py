"""A digest of what an env does over one episode: every observation, reward, termination and ``info``.

Why: a faster simulator must drive exactly as the plain one did. Two envs that give the same digest for
the same (suite, route, seed, policy) produced bit-identical observations (the camera image included),
rewards, end flags and infos at every step. ``tests/test_env_digests.py`` holds digests recorded on the
plain highway-env path; the env-speed benchmark compares the two paths with it.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

# A policy for a digest: (env, observation, step index) -> action. The env is passed so the privileged
# expert can act on its ground truth; a fixed random policy draws from its own generator.
DigestPolicy = Callable[[Any, Any, int], np.ndarray]


def feed(h: Any, value: Any) -> None:
    """Hash ``value`` with its type and structure, so that e.g. 1, 1.0, True and "1" differ."""
    if isinstance(value, Mapping):
        h.update(b"{%d" % len(value))
        for key in sorted(value, key=str):
            feed(h, str(key))
            feed(h, value[key])
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[%d" % len(value))
        for item in value:
            feed(h, item)
        h.update(b"]")
    elif isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value)
        h.update(f"a{array.dtype.str}{array.shape}".encode())
        h.update(array.tobytes())
    elif isinstance(value, (bool, np.bool_)):
        h.update(b"T" if value else b"F")
    elif isinstance(value, (int, np.integer)):
        h.update(b"i%d" % int(value))
    elif isinstance(value, (float, np.floating)):
        h.update(b"f" + struct.pack("<d", float(value)))  # the exact bits: no rounding hides a drift
    elif isinstance(value, str):
        h.update(b"s" + value.encode() + b"\0")
    elif value is None:
        h.update(b"N")
    else:
        raise TypeError(f"behaviour digest: cannot hash a {type(value).__name__} ({value!r})")


def episode_digest(
    env: Any, policy: DigestPolicy, *, route_id: int, seed: int, max_steps: int, images: bool = True
) -> tuple[str, int]:
    """(sha256 of the episode, steps driven): reset with ``seed`` on ``route_id``, then ``policy`` for at
    most ``max_steps`` steps or until the episode ends. ``images=False`` leaves the camera image out of the
    digest (everything else of each observation stays in)."""
    h = hashlib.sha256()

    def seen(obs: Any) -> Any:
        return obs if images else {key: value for key, value in obs.items() if key != "image"}

    obs, info = env.reset(seed=seed, options={"route_id": route_id})
    feed(h, (seen(obs), info))
    steps = 0
    while steps < max_steps:
        obs, reward, terminated, truncated, info = env.step(policy(env, obs, steps))
        steps += 1
        feed(h, (seen(obs), reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return h.hexdigest(), steps


def expert_policy(env: Any, obs: Any, step: int) -> np.ndarray:
    """The privileged expert's action (``DriveEnv.expert_action``)."""
    return env.expert_action()


def random_policy(seed: int) -> DigestPolicy:
    """A fixed random policy: uniform in the action space, from its own generator seeded with ``seed``."""
    rng = np.random.default_rng(seed)

    def act(env: Any, obs: Any, step: int) -> np.ndarray:
        space = env.action_space
        return rng.uniform(space.low, space.high).astype(space.dtype)

    return act
