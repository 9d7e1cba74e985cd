"""The paper's evaluation tables as Markdown and CSV rows, from ``summarize`` outputs (no numbers made here).

Inputs are keyed by the policy's table label (``IL``, ``CLEAR``, ``expert``, ... in row order):
- closed loop: ``{label: {suite: summary}}`` where a summary is ``clear.eval.aggregate.summarize`` of
  that policy's episodes on that suite, plus ``driving_score_ci`` (the percentile bootstrap over routes);
- differences: ``PairedDifference`` rows (B - A on the same routes, paired bootstrap over routes);
- open loop: ``{label: open_loop_metrics(...)}``.

Layouts follow the paper: longest6 (Table 1: DS, SR, RC), Bench2Drive (Table 2: DS, SR, efficiency,
comfort and the multi-ability success per ability with their mean), nuScenes-style open loop (Table 3:
L2 and collision rate at 1/2/3 s and their average). Infractions are reported per km driven (CARLA's
leaderboard unit; ``aggregate``: expected count of one pass over the routes / kilometres driven) in
Markdown; the CSV also carries the counts. Percentages: SR, RC, ability success and collision rate.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from clear.atomic import write_text_atomic
from clear.envs.routes import ABILITIES
from clear.eval.aggregate import PairedDifference

ABILITY_NAMES = {
    "merging": "Merging",
    "overtaking": "Overtaking",
    "emergency_brake": "E-Brake",
    "give_way": "Give Way",
    "traffic_sign": "T.Sign",
}
# Infraction columns in this order, then any other kind the episodes report.
INFRACTION_ORDER = (
    "collision_vehicle",
    "collision_layout",
    "route_deviation",
    "blocked",
    "timeout",
    "speeding",
    "min_speed",
)
DIFFERENCE_METRICS = ("driving_score", "success_rate", "route_completion")
METRIC_NAMES = {"driving_score": "DS", "success_rate": "SR (%)", "route_completion": "RC (%)"}
Summaries = Mapping[str, Mapping[str, Mapping[str, Any]]]  # label -> suite -> summary


@dataclass(frozen=True)
class Difference:
    """One paired comparison of a policy against the baseline row on one suite."""

    suite: str
    policy: str
    baseline: str
    result: PairedDifference


def fmt(value: Any, digits: int = 2) -> str:
    """A table cell: numbers rounded, missing or undefined ones as ``n/a``."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"{value:.{digits}f}" if isinstance(value, float) else str(value)
    return str(value)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def infraction_kinds(summaries: Iterable[Mapping[str, Any]]) -> list[str]:
    kinds = {kind for summary in summaries for kind in summary.get("infractions", {})}
    return [k for k in INFRACTION_ORDER if k in kinds] + sorted(kinds - set(INFRACTION_ORDER))


def suite_abilities(summaries: Iterable[Mapping[str, Any]]) -> list[str]:
    """The abilities any summary of a suite has, in Bench2Drive's order (empty for longest6-style suites)."""
    found = {ability for summary in summaries for ability in summary.get("abilities", {})}
    return [a for a in ABILITIES if a in found] + sorted(found - set(ABILITIES))


def multi_ability(summary: Mapping[str, Any], abilities: Sequence[str]) -> tuple[list[float | None], float | None]:
    """(ability success rate per ability, their mean): Bench2Drive's multi-ability test in percent."""
    values = [summary.get("abilities", {}).get(a, {}).get("ability_success_rate") for a in abilities]
    present = [v for v in values if v is not None]
    return values, (sum(present) / len(present) if present and len(present) == len(values) else None)


def _suites(summaries: Summaries) -> list[str]:
    suites: list[str] = []
    for per_suite in summaries.values():
        suites += [s for s in per_suite if s not in suites]
    return suites


def closed_loop_markdown(summaries: Summaries, modes: Mapping[str, str]) -> str:
    """One section per suite: the paper's table, then infractions per km."""
    sections = []
    for suite in _suites(summaries):
        rows = [(label, per_suite[suite]) for label, per_suite in summaries.items() if suite in per_suite]
        abilities = suite_abilities(s for _, s in rows)
        if abilities:  # Bench2Drive's layout
            header = ["Method", "Mode", "DS", "DS 95% CI", "SR (%)", "Efficiency", "Comfort"]
            header += [ABILITY_NAMES.get(a, a) for a in abilities] + ["Mean"]
        else:  # longest6's layout
            header = ["Method", "Mode", "DS", "DS 95% CI", "SR (%)", "RC (%)"]
        body = []
        for label, summary in rows:
            row = [label, modes.get(label, ""), summary.get("driving_score"), _ci(summary), summary.get("success_rate")]
            if abilities:
                values, mean = multi_ability(summary, abilities)
                row += [summary.get("efficiency"), summary.get("comfort"), *values, mean]
            else:
                row += [summary.get("route_completion")]
            body.append(row)
        kinds = infraction_kinds(s for _, s in rows)
        infractions = [
            [label, *(summary["infractions_per_km"].get(k, 0.0) for k in kinds), summary.get("distance_km")]
            for label, summary in rows
        ]
        counts = ", ".join(f"{label}: {s['routes']} routes / {s['episodes']} episodes" for label, s in rows)
        sections.append(
            f"## {suite}\n\n{markdown_table(header, body)}\n\n"
            f"Infractions per km driven ({counts}):\n\n"
            f"{markdown_table(['Method', *kinds, 'km driven'], infractions)}\n"
        )
    return "\n".join(sections)


def _ci(summary: Mapping[str, Any]) -> str:
    ci = summary.get("driving_score_ci")
    return "n/a" if ci is None else f"[{fmt(ci[0])}, {fmt(ci[1])}]"


def closed_loop_rows(summaries: Summaries, modes: Mapping[str, str]) -> list[dict[str, Any]]:
    """The closed-loop tables as tidy CSV rows: one per (policy, suite), every number of its summary."""
    rows = []
    for label, per_suite in summaries.items():
        for suite, summary in per_suite.items():
            row: dict[str, Any] = {"method": label, "mode": modes.get(label, ""), "suite": suite}
            for key, value in summary.items():
                if key in ("infractions", "infractions_per_km"):
                    row.update({f"{key}.{kind}": count for kind, count in value.items()})
                elif key == "abilities":
                    for ability, table in value.items():
                        row[f"{ability}.ability_success_rate"] = table.get("ability_success_rate")
                        row[f"{ability}.driving_score"] = table.get("driving_score")
                elif key == "driving_score_ci":
                    row["driving_score_ci_low"], row["driving_score_ci_high"] = value
                else:
                    row[key] = value
            abilities = suite_abilities([summary])
            if abilities:
                row["multi_ability_mean"] = multi_ability(summary, abilities)[1]
            rows.append(row)
    return rows


def difference_rows(differences: Sequence[Difference]) -> list[dict[str, Any]]:
    return [
        {
            "suite": d.suite,
            "policy": d.policy,
            "baseline": d.baseline,
            "metric": d.result.metric,
            "difference": d.result.mean,
            "ci_low": d.result.low,
            "ci_high": d.result.high,
            "confidence": d.result.confidence,
            "routes": d.result.routes,
        }
        for d in differences
    ]


def differences_markdown(differences: Sequence[Difference]) -> str:
    """Policy - baseline per metric on the same routes, with the paired bootstrap CI over routes."""
    if not differences:
        return ""
    confidence = differences[0].result.confidence
    header = ["Suite", "Policy", "vs", "Metric", "Difference", f"{confidence:.0%} CI", "Routes", "CI excludes 0"]
    body = [
        [
            d.suite,
            d.policy,
            d.baseline,
            METRIC_NAMES.get(d.result.metric, d.result.metric),
            d.result.mean,
            f"[{fmt(d.result.low)}, {fmt(d.result.high)}]",
            d.result.routes,
            "yes" if d.result.low > 0 or d.result.high < 0 else "no",
        ]
        for d in differences
    ]
    return (
        "Paired differences (policy - baseline) over the same routes, each route's value the mean over its "
        f"evaluation seeds; {confidence:.0%} CI: paired bootstrap over routes.\n\n{markdown_table(header, body)}\n"
    )


def open_loop_rows(results: Mapping[str, Mapping[str, float]], horizons: Sequence[float]) -> list[dict[str, Any]]:
    rows = []
    for label, metrics in results.items():
        row: dict[str, Any] = {"method": label, **metrics}
        row["l2_avg"] = _mean(metrics[f"l2_{h:g}s"] for h in horizons)
        row["collision_rate_avg"] = _mean(metrics[f"collision_rate_{h:g}s"] for h in horizons)
        rows.append(row)
    return rows


def open_loop_markdown(results: Mapping[str, Mapping[str, float]], horizons: Sequence[float]) -> str:
    """Table 3's layout: L2 [m] and collision rate [%] at each horizon and their average."""
    header = ["Method", *(f"L2 {h:g}s (m)" for h in horizons), "L2 Avg."]
    header += [*(f"Col. {h:g}s (%)" for h in horizons), "Col. Avg.", "Samples"]
    body = []
    for row in open_loop_rows(results, horizons):
        collisions = [100.0 * row[f"collision_rate_{h:g}s"] for h in horizons]
        body.append(
            [
                row["method"],
                *(row[f"l2_{h:g}s"] for h in horizons),
                row["l2_avg"],
                *collisions,
                100.0 * row["collision_rate_avg"],
                int(row.get("samples", 0)),
            ]
        )
    return markdown_table(header, body) + "\n"


def _mean(values: Iterable[float]) -> float:
    items = list(values)
    return sum(items) / len(items)


def csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    """Rows as CSV with the union of their columns (first-seen order); missing cells empty."""
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def write_csv_rows(path: Any, rows: Sequence[Mapping[str, Any]]) -> Any:
    return write_text_atomic(path, csv_text(rows))
