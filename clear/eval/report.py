"""An evaluation's report: its numbers per (policy, suite), the paired differences from the baseline row,
the tables, plots and summary.json written into the stage folder, and the same numbers on MLflow.

Aggregation is ``clear.eval.aggregate`` (routes are the unit: each route's seed mean): DS with its 95 %
percentile-bootstrap CI over routes, SR, RC, efficiency, comfort, infractions per km, Bench2Drive's
multi-ability success; and every policy minus the baseline row (IL) with the paired bootstrap CI over routes.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from clear.atomic import write_json_atomic, write_text_atomic
from clear.config import StageInputError
from clear.eval.aggregate import bootstrap_ci, paired_difference, route_means, summarize
from clear.eval.tables import (
    DIFFERENCE_METRICS,
    Difference,
    closed_loop_markdown,
    closed_loop_rows,
    difference_rows,
    differences_markdown,
    open_loop_markdown,
    open_loop_rows,
    write_csv_rows,
)
from clear.rollout.episode_result import EpisodeResult, write_csv
from clear.runs.tracking import Tracker

log = logging.getLogger("clear.evaluate")

LABEL_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+$")  # a policy's label names MLflow metrics and files
Summaries = dict[str, dict[str, dict[str, Any]]]  # label -> suite -> ``summarize`` (plus the DS CI)
OpenLoop = Mapping[str, Mapping[str, float]]  # label -> open-loop metric -> value
Reused = Mapping[str, Mapping[str, Mapping[str, Any]]]  # label -> suite -> who drove the row (clear.eval.row_cache)


def closed_loop_summaries(results: Sequence[EpisodeResult], labels: Sequence[str], suites: Sequence[str]) -> Summaries:
    """label -> suite -> ``summarize`` of its episodes, plus the DS CI over routes."""
    out: Summaries = {}
    for label in labels:
        out[label] = {}
        for suite in suites:
            rows = [r for r in results if r.policy == label and r.suite == suite]
            summary = summarize(rows)
            routes = [m.metrics["driving_score"] for m in route_means(rows)]
            summary["driving_score_ci"] = list(bootstrap_ci(routes))
            out[label][suite] = summary
    return out


def baseline_differences(
    results: Sequence[EpisodeResult], labels: Sequence[str], suites: Sequence[str], baseline: str | None
) -> list[Difference]:
    """Every other policy minus ``baseline`` per suite and metric, paired over routes ([] for no baseline)."""
    if baseline is None:
        return []
    found = []
    for suite in suites:
        base = [r for r in results if r.policy == baseline and r.suite == suite]
        for label in labels:
            if label == baseline:
                continue
            other = [r for r in results if r.policy == label and r.suite == suite]
            for metric in DIFFERENCE_METRICS:
                found.append(Difference(suite, label, baseline, paired_difference(base, other, metric)))
    return found


def write_tables(
    folder: Path,
    results: Sequence[EpisodeResult],
    modes: Mapping[str, str],
    summaries: Summaries,
    differences: Sequence[Difference],
    open_loop: OpenLoop,
    horizons: Sequence[float],
    reused: Reused | None = None,
) -> dict[str, Path]:
    """episodes.csv and the tables (closed loop, with a line naming the reused rows; differences and open
    loop when there are any)."""
    closed_loop = closed_loop_markdown(summaries, modes) + reused_rows_markdown(reused or {})
    files: dict[str, Path] = {
        "results": write_csv(folder / "results" / "episodes.csv", list(results)),
        "closed_loop_md": write_text_atomic(folder / "tables" / "closed_loop.md", closed_loop),
        "closed_loop_csv": write_csv_rows(folder / "tables" / "closed_loop.csv", closed_loop_rows(summaries, modes)),
    }
    if differences:
        files["differences_md"] = write_text_atomic(
            folder / "tables" / "differences.md", differences_markdown(differences)
        )
        files["differences_csv"] = write_csv_rows(folder / "tables" / "differences.csv", difference_rows(differences))
    if open_loop:
        files["open_loop_md"] = write_text_atomic(
            folder / "tables" / "open_loop.md", open_loop_markdown(open_loop, horizons)
        )
        files["open_loop_csv"] = write_csv_rows(
            folder / "tables" / "open_loop.csv", open_loop_rows(open_loop, horizons)
        )
    return files


def reused_rows_markdown(reused: Reused) -> str:
    """One line naming each reused row and the evaluate run that drove it ("" when none was reused)."""
    if not reused:
        return ""
    parts = [
        f"{label} on {suite} (evaluate run {str(driven.get('evaluate_run_id'))[:8]})"
        for label, suites in reused.items()
        for suite, driven in suites.items()
    ]
    return (
        "\nReused rows (driven before with the same checkpoint, env, routes and seeds, not driven again): "
        + "; ".join(parts)
        + ".\n"
    )


def write_plots(
    folder: Path,
    summaries: Summaries,
    curve: Sequence[tuple[float, float]],
    curve_metric: str,
    finetune_run_id: str | None,
) -> dict[str, Path]:
    """The DS bars per suite, and the finetune run's learning curve when there is one."""
    from clear.eval.plots import plot_learning_curve, plot_suite_scores

    files = {"suite_scores_png": plot_suite_scores(summaries, folder / "plots" / "suite_scores.png")}
    if finetune_run_id is not None and curve:
        files["learning_curve_png"] = plot_learning_curve(
            list(curve),
            folder / "plots" / "learning_curve.png",
            curve_metric,
            title=f"finetune run {finetune_run_id[:8]} ("
            + ("validation routes, deterministic)" if curve_metric.startswith("val/") else "training episodes)"),
        )
    return files


def write_summary(
    folder: Path,
    files: dict[str, Path],
    run_id: str | None,
    modes: Mapping[str, str],
    summaries: Summaries,
    differences: Sequence[Difference],
    open_loop: OpenLoop,
    reused: Reused | None = None,
) -> dict[str, Any]:
    """summary.json (what full.py and ablate.py read back), added to ``files`` as ``summary_json``."""
    artifacts = {name: str(path) for name, path in files.items()}
    artifacts["summary_json"] = str(folder / "summary.json")
    summary: dict[str, Any] = {
        "run_id": run_id,
        "modes": dict(modes),
        "closed_loop": summaries,
        "differences": difference_rows(differences),
        "open_loop": dict(open_loop),
        "reused_rows": {label: dict(suites) for label, suites in (reused or {}).items()},
        "artifacts": artifacts,
    }
    files["summary_json"] = write_json_atomic(folder / "summary.json", summary)
    return summary


def log_report(
    tracker: Tracker,
    folder: Path,
    summaries: Summaries,
    differences: Sequence[Difference],
    open_loop: OpenLoop,
    files: Mapping[str, Path],
    simulator_nodes: set[str],
) -> None:
    """The report's numbers as MLflow metrics (undefined ones left out), its files as artifacts."""
    metrics: dict[str, float] = {}
    for label, per_suite in summaries.items():
        for suite, summary in per_suite.items():
            metrics.update(compared_metrics(f"{label}/{suite}", summary))
    for d in differences:
        name = f"{d.policy}/{d.suite}/vs_{d.baseline}/{d.result.metric}"
        metrics.update({name: d.result.mean, f"{name}_ci_low": d.result.low, f"{name}_ci_high": d.result.high})
    for label, values in open_loop.items():
        metrics.update({f"{label}/open_loop/{key}": value for key, value in values.items()})
    tracker.set_tag("simulator_node_ids", ",".join(sorted(simulator_nodes)))
    # MLflow stores a metric as a number; an undefined one (no km driven) is left out, not logged as 0.
    tracker.log_metrics({k: v for k, v in metrics.items() if math.isfinite(v)}, step=0)
    for path in files.values():
        relative = path.parent.relative_to(folder)
        tracker.log_artifact(path, artifact_path=None if str(relative) == "." else str(relative))


# What a user compares across runs: the table's columns, per policy and suite, and Bench2Drive's per-ability
# numbers. The rest (every infraction count and rate per km, km driven, episode and route counts) stays in
# the run's files: tables/*.md, results/episodes.csv and summary.json (issue #26 item 7: 568 metrics before).
COMPARED = (
    "driving_score",
    "driving_score_extended",
    "success_rate",
    "route_completion",
    "efficiency",
    "comfort",
    "ability_success_rate",
)
COMPARED_PER_ABILITY = ("driving_score", "ability_success_rate")


def compared_metrics(prefix: str, summary: Mapping[str, Any]) -> dict[str, float]:
    """A suite summary's compared numbers as MLflow metric names: ``CLEAR/longest6/driving_score``, the DS
    interval as ``.../driving_score_ci_low`` / ``_ci_high``, ``.../abilities/<ability>/<metric>``."""
    out = {f"{prefix}/{key}": float(summary[key]) for key in COMPARED if key in summary}
    if "driving_score_ci" in summary:
        out[f"{prefix}/driving_score_ci_low"], out[f"{prefix}/driving_score_ci_high"] = map(
            float, summary["driving_score_ci"]
        )
    for ability, values in summary.get("abilities", {}).items():
        out.update({f"{prefix}/abilities/{ability}/{k}": float(values[k]) for k in COMPARED_PER_ABILITY if k in values})
    return out


def check_finetune_run(tracker: Tracker, run_id: str, metric: str) -> None:
    """A ``StageInputError`` unless ``run_id`` is a run of this tracking store; a warning if it lacks ``metric``."""
    from mlflow.exceptions import MlflowException

    try:
        tracker.client.get_run(run_id)
    except MlflowException:
        raise StageInputError(
            f"finetune_run_id: no MLflow run {run_id!r} at {tracker.uri}; give the finetune "
            "stage's run id (its summary line prints it) or null"
        ) from None
    if not learning_curve(tracker, run_id, metric):  # e.g. a run so short that no training episode ended
        log.warning(
            "evaluate: finetune run %s has no metric %r: no learning curve (learning_curve_metric names it)",
            run_id,
            metric,
        )


def learning_curve(tracker: Tracker, run_id: str, metric: str) -> list[tuple[float, float]]:
    """(step, value) of ``metric`` on the finetune run ``run_id``, by step."""
    history = tracker.client.get_metric_history(run_id, metric)
    return sorted((float(m.step), float(m.value)) for m in history)
