"""What the main job (``make run``) says about itself: one line per suite under its table saying whether
CLEAR beat IL at this budget, and the record the README's quoted tables are regenerated from.

The main job is one training seed at a small budget, evaluated on the held-out suites. Its CLEAR - IL
interval is the evaluate stage's paired bootstrap over routes: it leaves out the spread between training
seeds, so even an interval above 0 is this seed's result, not the paper's finding (that is the
reproduction's: ``results/reproduction.md``). The line states the difference, its interval, the design
and the tri-state reading of it (``clear.eval.verdict``'s words).

``results/main_job.json`` (``scripts/record_main_job.py``) holds the run's table numbers, command and
commit; the README quotes ``readme_tables`` of it verbatim, and ``tests/test_main_job_record.py`` fails
when the two disagree.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from clear.eval.closed_loop import HELD_OUT_SUITES
from clear.eval.tables import fmt, markdown_table
from clear.eval.verdict import FAILS, HOLDS, INCONCLUSIVE, interval_state

REPRODUCTION_RECORD = "results/reproduction.md"
TABLE_KEYS = ("driving_score", "driving_score_ci", "success_rate", "route_completion", "routes", "episodes")


def _count(samples: Any) -> str:
    """A sample count as a reader writes it (MLflow hands metrics back as floats: 8192.0 is 8,192)."""
    if isinstance(samples, (int, float)) and float(samples).is_integer():
        return f"{int(samples):,}"
    return fmt(samples)


def verdict_lines(
    differences: Sequence[Mapping[str, Any]], samples: Any, arm: str = "CLEAR", baseline: str = "IL"
) -> list[str]:
    """One line per suite with an ``arm`` - ``baseline`` DS difference, then where the findings are."""
    lines = []
    for d in differences:
        if d["policy"] != arm or d["baseline"] != baseline or d["metric"] != "driving_score":
            continue
        state = interval_state(d["ci_low"], d["ci_high"])
        reading = {
            HOLDS: f"{arm} beat {baseline}",
            FAILS: f"{arm} fell below {baseline}",
            INCONCLUSIVE: f"inconclusive: no difference shown between {arm} and {baseline}",
        }[state]
        lines.append(
            f"{d['suite']}: {arm} - {baseline} DS {d['difference']:+.2f}, {d['confidence']:.0%} CI "
            f"[{d['ci_low']:.2f}, {d['ci_high']:.2f}] over {d['routes']} routes, one training seed at "
            f"{_count(samples)} samples: {reading} ({state})."
        )
    if lines:
        lines.append(
            "One training seed, intervals over routes only: a smoke run of the pipeline, not the paper's finding; "
            f"the verdicts under 5 training seeds and two-level intervals are {REPRODUCTION_RECORD} "
            "(python pipelines/ablate.py reproduce)."
        )
    return lines


def headline_metrics(evaluate: Mapping[str, Any]) -> dict[str, float]:
    """What a user compares across pipelines, under stable names for the parent run: per suite and policy
    DS / SR / RC, and each policy minus the baseline in DS with its interval (issue #26: the parent run
    carries the verdict)."""
    metrics: dict[str, float] = {}
    for label, per_suite in evaluate["closed_loop"].items():
        for suite, table in per_suite.items():
            for key in ("driving_score", "success_rate", "route_completion"):
                if table.get(key) is not None:
                    metrics[f"{suite}/{label}/{key}"] = float(table[key])
    for d in evaluate["differences"]:
        if d["metric"] == "driving_score":
            name = f"{d['suite']}/{d['policy']}_minus_{d['baseline']}/driving_score"
            metrics |= {name: d["difference"], f"{name}_ci_low": d["ci_low"], f"{name}_ci_high": d["ci_high"]}
    return {k: v for k, v in metrics.items() if v == v}  # NaN (an undefined number) left out


def main_job_record(
    pipeline: Mapping[str, Any], evaluate: Mapping[str, Any], command: str, commit: str
) -> dict[str, Any]:
    """The numbers a README quotes from one main-job run: per label and suite the table numbers, the
    differences, the verdict lines, and the command and commit that made them."""
    samples = pipeline["stages"]["finetune"]["metrics"].get("samples")
    if isinstance(samples, float) and samples.is_integer():
        samples = int(samples)  # MLflow hands metrics back as floats
    return {
        "command": command,
        "commit": commit,
        "finetune_samples": samples,
        "closed_loop": {
            label: {suite: {k: table[k] for k in TABLE_KEYS if k in table} for suite, table in per_suite.items()}
            for label, per_suite in evaluate["closed_loop"].items()
        },
        "differences": [d for d in evaluate["differences"] if d["metric"] == "driving_score"],
        "verdict": verdict_lines(evaluate["differences"], samples),
    }


def _label_order(label: str) -> tuple[int, str]:
    return ({"IL": 0, "expert": 2}.get(label, 1), label)  # the baseline first, the ceiling last


def readme_tables(record: Mapping[str, Any]) -> str:
    """The README's quote of ``record``: a table per suite (longest6 first; IL, the RL rows, the expert),
    then the verdict lines."""
    found = {s for per_suite in record["closed_loop"].values() for s in per_suite}
    suites = [s for s in HELD_OUT_SUITES if s in found] + sorted(found - set(HELD_OUT_SUITES))
    parts = []
    for suite in suites:
        body = []
        for label in sorted(record["closed_loop"], key=_label_order):
            per_suite = record["closed_loop"][label]
            if suite not in per_suite:
                continue
            row = per_suite[suite]
            low, high = row["driving_score_ci"]
            body.append(
                [
                    label,
                    fmt(row["driving_score"]),
                    f"[{fmt(low)}, {fmt(high)}]",
                    fmt(row["success_rate"]),
                    fmt(row["route_completion"]),
                ]
            )
        parts.append(markdown_table([suite, "DS", "DS 95% CI", "SR (%)", "RC (%)"], body))
    return "\n\n".join(parts) + "\n\n" + "\n".join(f"- {line}" for line in record["verdict"]) + "\n"
