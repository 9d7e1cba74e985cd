"""The ablation tables: the arms of one ablation over training seeds (the paper's "RL Action Space" and
"Effect of Scaling" tables), with the reference rows (IL, expert) beside them.

Each (arm, training seed) is one finetune run, evaluated like any policy (``pipelines/evaluate.py``): its
episodes give one ``summarize`` per suite. An arm's number is reported over its training seeds as a
spread (``seed_spread``: mean, sample std, min, max), never as a CI over seeds, as DESIGN.md asks. The
difference between two arms is a paired bootstrap over routes (``paired_difference``): each route's value
is its mean over every training seed's evaluation episodes, so route difficulty cancels and every seed
counts once per route.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from clear.eval.aggregate import paired_difference, seed_spread, summarize
from clear.eval.tables import fmt, markdown_table
from clear.rollout.episode_result import EpisodeResult

# The ablation tables' columns (the paper reports DS, SR and RC for both ablations).
ABLATION_METRICS = ("driving_score", "success_rate", "route_completion")
SHORT = {"driving_score": "DS", "success_rate": "SR", "route_completion": "RC"}
_SEED_STRIDE = 1_000_003  # keeps (training seed, evaluation seed) pairs distinct when episodes are pooled


@dataclass(frozen=True)
class ArmRun:
    """One finetune run of an ablation arm and its evaluation episodes (one policy, one or more suites)."""

    arm: str
    seed: int  # the training seed (finetune.seed)
    results: tuple[EpisodeResult, ...]
    extra: Mapping[str, Any] = field(default_factory=dict)  # what the arm sets (samples, batch, updates, ...)


def _suite_results(run: ArmRun, suite: str) -> list[EpisodeResult]:
    return [r for r in run.results if r.suite == suite]


def arm_rows(
    runs: Sequence[ArmRun], suites: Sequence[str], references: Mapping[str, Mapping[str, Mapping[str, Any]]]
) -> list[dict[str, Any]]:
    """One row per (arm, suite): each metric's mean, std, min and max over the arm's training seeds; then one
    row per reference policy (label -> suite -> ``summarize`` output), which has no training seeds."""
    arms = list(dict.fromkeys(run.arm for run in runs))
    rows: list[dict[str, Any]] = []
    for arm in arms:
        arm_runs = sorted((r for r in runs if r.arm == arm), key=lambda r: r.seed)
        seeds = [r.seed for r in arm_runs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"arm {arm!r} has several runs for training seed(s) {sorted(seeds)}")
        for suite in suites:
            summaries = [summarize(_suite_results(r, suite)) for r in arm_runs]
            row: dict[str, Any] = {"row": arm, "suite": suite, "training_seeds": len(arm_runs)}
            row.update(arm_runs[0].extra)
            for metric in ABLATION_METRICS:
                spread = seed_spread([s[metric] for s in summaries])
                row.update(
                    {
                        f"{metric}_mean": spread.mean,
                        f"{metric}_std": spread.std,
                        f"{metric}_min": spread.min,
                        f"{metric}_max": spread.max,
                    }
                )
            rows.append(row)
    for label, per_suite in references.items():
        for suite in suites:
            if suite not in per_suite:
                continue
            ref: dict[str, Any] = {"row": label, "suite": suite, "training_seeds": 0}
            for metric in ABLATION_METRICS:
                value = float(per_suite[suite][metric])
                ref.update({f"{metric}_mean": value, f"{metric}_std": math.nan})
                ref.update({f"{metric}_min": value, f"{metric}_max": value})
            rows.append(ref)
    return rows


def pooled(runs: Iterable[ArmRun], suite: str) -> list[EpisodeResult]:
    """Every training seed's episodes of one suite as one result set (seeds kept distinct per episode)."""
    return [
        replace(r, seed=run.seed * _SEED_STRIDE + int(r.seed or 0), policy=run.arm)
        for run in runs
        for r in _suite_results(run, suite)
    ]


def arm_differences(runs: Sequence[ArmRun], baseline: str, suites: Sequence[str]) -> list[dict[str, Any]]:
    """Every other arm minus ``baseline`` per suite and metric: paired bootstrap 95 % CI over routes."""
    arms = list(dict.fromkeys(run.arm for run in runs))
    if baseline not in arms:
        raise ValueError(f"baseline arm {baseline!r} is not one of the arms {arms}")
    rows = []
    for arm in arms:
        if arm == baseline:
            continue
        for suite in suites:
            a = pooled((r for r in runs if r.arm == baseline), suite)
            b = pooled((r for r in runs if r.arm == arm), suite)
            for metric in ABLATION_METRICS:
                d = paired_difference(a, b, metric)
                rows.append(
                    {
                        "arm": arm,
                        "baseline": baseline,
                        "suite": suite,
                        "metric": metric,
                        "difference": d.mean,
                        "ci_low": d.low,
                        "ci_high": d.high,
                        "confidence": d.confidence,
                        "routes": d.routes,
                    }
                )
    return rows


def ablation_markdown(
    title: str,
    rows: Sequence[Mapping[str, Any]],
    differences: Sequence[Mapping[str, Any]],
    extra_keys: Sequence[str] = (),
) -> str:
    """The comparison as Markdown: mean +- std over training seeds (n), then the paired differences.
    ``extra_keys``: columns of what each arm sets (e.g. samples, batch, updates)."""
    suites = list(dict.fromkeys(r["suite"] for r in rows))
    header = ["row", *extra_keys, "seeds"] + [f"{s} {SHORT[m]}" for s in suites for m in ABLATION_METRICS]
    body = []
    for label in dict.fromkeys(r["row"] for r in rows):
        mine = {r["suite"]: r for r in rows if r["row"] == label}
        first = next(iter(mine.values()))
        cells: list[Any] = [label, *(first.get(k, "") for k in extra_keys), first["training_seeds"] or "-"]
        for suite in suites:
            for metric in ABLATION_METRICS:
                row = mine.get(suite)
                if row is None:
                    cells.append("")
                    continue
                mean, std = row[f"{metric}_mean"], row[f"{metric}_std"]
                cells.append(fmt(mean, 1) if math.isnan(std) else f"{fmt(mean, 1)} ± {fmt(std, 1)}")
        body.append(cells)
    text = [f"## {title}", "", "Mean ± std over training seeds (sample std; one seed: no spread).", ""]
    text.append(markdown_table(header, body))
    if differences:
        text += ["", "Differences (arm − baseline), paired bootstrap over routes, 95 % CI:", ""]
        text.append(
            markdown_table(
                ["arm", "baseline", "suite", "metric", "difference", "95 % CI", "routes"],
                [
                    [
                        d["arm"],
                        d["baseline"],
                        d["suite"],
                        SHORT[d["metric"]],
                        fmt(d["difference"], 1),
                        f"[{fmt(d['ci_low'], 1)}, {fmt(d['ci_high'], 1)}]",
                        d["routes"],
                    ]
                    for d in differences
                ],
            )
        )
    return "\n".join(text) + "\n"


def plot_ablation(rows: Sequence[Mapping[str, Any]], runs: Sequence[ArmRun], path: str | Path, title: str) -> Path:
    """DS per suite: a bar per row (arm mean; whiskers: min..max over training seeds; dots: each seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clear.eval.plots import _save

    suites = list(dict.fromkeys(r["suite"] for r in rows))
    labels = list(dict.fromkeys(r["row"] for r in rows))
    figure, axes = plt.subplots(1, len(suites), figsize=(4.5 * len(suites), 3.6), squeeze=False)
    for ax, suite in zip(axes[0], suites, strict=True):
        for i, label in enumerate(labels):
            row = next((r for r in rows if r["row"] == label and r["suite"] == suite), None)
            if row is None:
                continue
            mean = row["driving_score_mean"]
            low, high = mean - row["driving_score_min"], row["driving_score_max"] - mean
            ax.bar(i, mean, color="tab:blue" if row["training_seeds"] else "tab:gray")
            if row["training_seeds"] > 1:
                ax.errorbar(i, mean, yerr=[[low], [high]], color="black", capsize=4)
            seeds = [summarize(_suite_results(r, suite))["driving_score"] for r in runs if r.arm == label]
            ax.scatter([i] * len(seeds), seeds, color="black", s=12, zorder=3)
        ax.set_xticks(range(len(labels)), labels, rotation=20)
        ax.set_title(suite)
        ax.set_ylabel("driving score")
    figure.suptitle(title)
    return _save(figure, path)
