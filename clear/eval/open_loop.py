"""Open-loop evaluation of a VLA on held-out expert logs (the paper's nuScenes table, on our val split).

The VLA runs its RL-time path (``DrivingVLA.plan``: frozen, language off), the path closed-loop acting
uses, batched over the samples; ``clear.envs.open_loop.open_loop_metrics`` scores its temporal (speed)
waypoints against the expert's: L2 at each horizon, and the collision rate of the predicted ego box
with the logged vehicles at that horizon. A finetuned policy is scored by the VLA inside it: the
residual acts on the closed-loop waypoint command, not on the VLA's predicted trajectory.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from itertools import islice
from typing import Any

import numpy as np

from clear.envs.open_loop import open_loop_metrics

# One held-out sample: (observation in the env's format, expert speed waypoints (N_w, 2),
# logged vehicles at the horizons (V, H, 2), NaN where absent).
OpenLoopSample = tuple[Mapping[str, Any], np.ndarray, np.ndarray]


def vla_open_loop(
    vla: Any,
    tokenizer: Any,
    samples: Iterable[OpenLoopSample],
    horizons_s: Sequence[float],
    batch_size: int = 32,
) -> dict[str, float]:
    """L2 / collision metrics of ``vla`` over all ``samples`` (one metric over every sample, not a mean
    of batch means), plus ``samples``. The samples are streamed: only the waypoints are kept, never the
    images, so a large split fits in memory."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    predicted, targets, vehicles = [], [], []
    iterator = iter(samples)
    while batch := list(islice(iterator, batch_size)):
        output = vla.plan([observation for observation, _, _ in batch], tokenizer)
        predicted.append(output.speed.float().cpu().numpy())
        targets.append(np.stack([np.asarray(target, dtype=np.float32) for _, target, _ in batch]))
        vehicles.append(np.stack([np.asarray(others, dtype=np.float32) for _, _, others in batch]))
    if not predicted:
        raise ValueError("open-loop evaluation needs at least one sample")
    metrics = open_loop_metrics(
        np.concatenate(predicted),
        np.concatenate(targets),
        np.concatenate(vehicles),
        list(horizons_s),
        float(vla.config.speed_waypoint_dt),
    )
    metrics["samples"] = float(sum(len(p) for p in predicted))
    return metrics
