"""Evaluation figures (PNG, matplotlib's headless Agg backend), written atomically.

- ``plot_suite_scores``: per suite, one bar per policy with its driving score and the 95 % bootstrap CI
  over routes as whiskers (the numbers of ``closed_loop.md``).
- ``plot_learning_curve``: a finetune run's metric history (e.g. ``episode/driving_score`` of the
  training episodes) against the sample counter, read back from MLflow by the caller. Those are training
  episodes of the stochastic policy under the training protocol: the curve shows learning progress, the
  held-out tables judge it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display on simulator or CI nodes

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from clear.atomic import atomic_output  # noqa: E402


def _save(figure: Any, path: str | Path) -> Path:
    path = Path(path)
    with atomic_output(path, suffix=".png") as tmp:
        figure.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(figure)
    return path


def plot_suite_scores(
    summaries: Mapping[str, Mapping[str, Mapping[str, Any]]], path: str | Path, metric: str = "driving_score"
) -> Path:
    """Bars of ``metric`` per policy, one panel per suite; whiskers from ``{metric}_ci`` where present."""
    suites: list[str] = []
    for per_suite in summaries.values():
        suites += [s for s in per_suite if s not in suites]
    if not suites:
        raise ValueError("no suite results to plot")
    figure, axes = plt.subplots(1, len(suites), figsize=(4.0 * len(suites), 3.4), squeeze=False)
    for axis, suite in zip(axes[0], suites, strict=True):
        labels = [label for label, per_suite in summaries.items() if suite in per_suite]
        values = np.array([summaries[label][suite][metric] for label in labels], dtype=float)
        cis = [summaries[label][suite].get(f"{metric}_ci") for label in labels]
        low = np.array([v - ci[0] if ci else 0.0 for v, ci in zip(values, cis, strict=True)])
        high = np.array([ci[1] - v if ci else 0.0 for v, ci in zip(values, cis, strict=True)])
        positions = np.arange(len(labels))
        axis.bar(positions, values, color=plt.get_cmap("tab10")(positions % 10), yerr=[low, high], capsize=6)
        axis.set_xticks(positions, labels)
        axis.set_title(suite)
        axis.set_ylabel(f"{metric.replace('_', ' ')} (95% CI over routes)")
        axis.set_ylim(0, 100 if metric != "efficiency" else None)
    figure.tight_layout()
    return _save(figure, path)


def plot_learning_curve(
    history: Sequence[tuple[float, float]], path: str | Path, metric: str, title: str = "finetune"
) -> Path:
    """``metric`` against samples (the finetune run's x-axis) from ``(step, value)`` pairs."""
    if not history:
        raise ValueError(f"no history of {metric!r} to plot")
    steps, values = zip(*sorted(history), strict=True)
    figure, axis = plt.subplots(figsize=(5.5, 3.4))
    axis.plot(steps, values, marker="o", markersize=3)
    axis.set_xlabel("samples")
    axis.set_ylabel(metric)
    axis.set_title(title)
    axis.grid(alpha=0.3)
    figure.tight_layout()
    return _save(figure, path)
