"""One env driven by the privileged expert in chunks, ``env.step`` timed alone (env_settings, env_speed).

Chunks let a benchmark interleave its variants: this machine's speed drifts by tens of percent over
seconds, so variants measured one after another would compare drift. Episode k is reset with
``reset_kwargs(k)``; ``observe`` (optional) sees every reset and transition (e.g. a behaviour digest).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any


class ChunkedRunner:
    def __init__(
        self, env: Any, reset_kwargs: Callable[[int], dict], observe: Callable[[Any], None] | None = None
    ) -> None:
        self.env, self.reset_kwargs, self.observe = env, reset_kwargs, observe or (lambda _: None)
        self.episodes, self.steps, self.vehicles = 0, 0, 0
        self.rates: list[float] = []
        self._reset()

    def _reset(self) -> None:
        self.observe(self.env.reset(**self.reset_kwargs(self.episodes)))

    def chunk(self, steps: int) -> None:
        stepping = 0.0
        for _ in range(steps):
            action = self.env.expert_action()
            started = time.perf_counter()
            transition = self.env.step(action)
            stepping += time.perf_counter() - started
            self.observe(transition)
            self.vehicles += len(self.env.road.vehicles)
            self.steps += 1
            if transition[2] or transition[3]:  # terminated or truncated
                self.episodes += 1
                self._reset()
        self.rates.append(steps / stepping)

    def result(self) -> dict:
        return {
            "steps_per_s_median": statistics.median(self.rates),
            "steps_per_s_min": min(self.rates),
            "steps_per_s_max": max(self.rates),
            "mean_vehicles": self.vehicles / self.steps,
            "steps": self.steps,
            "episodes": self.episodes,
        }
