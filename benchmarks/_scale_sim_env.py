"""scale_sim's simulated world: CARLA-like step latencies, the sleeping ``LatencyEnv`` and the policy on
image statistics that reads every byte of its observation.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

OBS_SHAPES = {"tiny": (64, 128, 3), "paper": (2, 448, 448, 3)}
FEATURES = 9  # 8 image-slice means + speed
STALL_PROB, STALL_S, LOG_SIGMA = 0.01, 2.0, 0.3


class Latency:
    """A step-latency profile: ``constant:MS`` or ``carla[:MEAN_MS]`` (heavy-tailed, see module docstring)."""

    def __init__(self, spec: str):
        kind, _, value = spec.partition(":")
        if kind not in ("constant", "carla"):
            raise ValueError(f"--latency must be constant:MS or carla[:MEAN_MS], got {spec!r}")
        self.spec, self.kind = spec, kind
        self.mean_s = float(value or 300.0) / 1000
        if kind == "carla":
            base_mean = (self.mean_s - STALL_PROB * STALL_S) / (1 - STALL_PROB)
            if base_mean <= 0:
                raise ValueError(f"--latency {spec}: the mean must exceed {STALL_PROB * STALL_S * 1000:.0f} ms")
            self.log_mu = np.log(base_mean) - LOG_SIGMA**2 / 2  # a log-normal with mean base_mean

    def sample(self, rng: np.random.Generator) -> float:
        if self.kind == "constant":
            return self.mean_s
        if rng.random() < STALL_PROB:
            return STALL_S
        return float(rng.lognormal(self.log_mu, LOG_SIGMA))

    def describe(self) -> dict:
        out: dict[str, Any] = {"spec": self.spec, "kind": self.kind, "mean_ms": 1000 * self.mean_s}
        if self.kind == "carla":
            out.update(stall_probability=STALL_PROB, stall_ms=1000 * STALL_S, lognormal_sigma=LOG_SIGMA)
        return out


class LatencyEnv(gym.Env):
    """A simulator stand-in: each step sleeps a sampled latency and renders a fresh uint8 camera image."""

    def __init__(self, index: int, shape: Sequence[int], latency: Latency):
        self.shape, self.latency = tuple(shape), latency
        self.rng = np.random.default_rng(index)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, self.shape, dtype=np.uint8),
                "speed": spaces.Box(0.0, 40.0, (1,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._t, self._length = 0, 0

    def _obs(self) -> dict:
        # A new array per step, as a renderer returns; the value changes so nothing can be cached.
        return {
            "image": np.full(self.shape, self._t % 256, dtype=np.uint8),
            "speed": np.array([self._t / 10.0], dtype=np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        time.sleep(self.latency.sample(self.rng))
        self._t, self._length = 0, int(self.rng.integers(20, 61))
        return self._obs(), {}

    def step(self, action):
        time.sleep(self.latency.sample(self.rng))
        self._t += 1
        ended = self._t >= self._length
        terminated = ended and self._length % 2 == 0  # half the episodes terminate, half are truncated
        return self._obs(), float(-np.square(action).sum()), terminated, ended and not terminated, {}


class LatencyEnvFactory:
    def __init__(self, shape: Sequence[int], latency_spec: str):
        self.shape, self.latency_spec = tuple(shape), latency_spec

    def __call__(self, index: int) -> gym.Env:
        return LatencyEnv(index, self.shape, Latency(self.latency_spec))


class ImageStatsPolicy:
    """The collector's acting policy (``clear.rollout.acting``, sampling only) on camera observations: reads
    every image byte (8 slice means) + speed."""

    def __init__(self, agent):
        self.agent = agent

    def encode(self, observations: Sequence[dict]):
        import torch

        rows = []
        for obs in observations:
            flat = np.asarray(obs["image"]).reshape(8, -1)
            rows.append(np.append(flat.sum(axis=1, dtype=np.uint64) / (255.0 * flat.shape[1]), obs["speed"][0]))
        return torch.as_tensor(np.stack(rows), dtype=torch.float32)

    def act(self, features):
        action, logprob, _, value = self.agent.get_action_and_value(features)
        return action, logprob, value

    def value(self, features):
        return self.agent.get_value(features)

    def env_actions(self, features, actions) -> list[np.ndarray]:
        return list(np.clip(actions.detach().cpu().numpy(), -1.0, 1.0).astype(np.float32))
