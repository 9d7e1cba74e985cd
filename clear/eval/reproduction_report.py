"""The reproduction's record: the JSON payload (provenance, method, protocol checks, findings) and its markdown.

The findings themselves (their criteria and verdicts) are ``clear.eval.reproduction``'s; this module only
writes them down, in ``reproduction.json`` and ``reproduction.md`` (``pipelines/ablate.py reproduce``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from clear.eval.ablation import SHORT
from clear.eval.aggregate import CONFIDENCE, RESAMPLES
from clear.eval.reproduction import MIN_TRAINING_SEEDS, PRIMARY, SECONDARY, Finding
from clear.eval.tables import fmt, markdown_table

METHOD = (
    "DS / SR / RC: the mean over training seeds of each seed's number (routes are the unit: a route's "
    "number is its mean over evaluation seeds, the suite's the mean over routes); ± the sample std over "
    "training seeds. DS 95 % CI: percentile bootstrap over routes ({resamples} resamples, seed 0) of each "
    "route's DS pooled over every training seed's evaluation episodes. Differences: paired bootstrap over "
    "routes (`clear.eval.ablation.arm_differences`): per route, the arm's DS pooled over its training "
    "seeds' episodes (training seeds pooled, each seed weighing the same when each drove the same seeds) "
    "minus the baseline's, routes resampled with their pair kept together; 95 % percentile CI."
).format(resamples=f"{RESAMPLES:,}")


# -- the record -----------------------------------------------------------------------------------------
def plain(value: Any) -> Any:
    """JSON-safe data: tuples as lists, non-finite floats as None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def protocol_checks(training_seeds: int, suites: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The reproduction's own requirements (not a finding's): enough training seeds, both suites."""
    return {
        "training_seeds_per_arm": {
            "value": training_seeds,
            "rule": f">= {MIN_TRAINING_SEEDS}",
            "passed": training_seeds >= MIN_TRAINING_SEEDS,
        },
        "suites": {
            "value": list(suites),
            "rule": f"{PRIMARY} and {SECONDARY}",
            "passed": PRIMARY in suites and SECONDARY in suites,
        },
    }


def reproduction_record(findings: Sequence[Finding], provenance: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON payload: provenance (command, commit, times, settings) and each finding with ``holds``."""
    record: dict[str, Any] = dict(provenance)
    record["method"] = METHOD
    record["confidence"] = CONFIDENCE
    record["findings"] = {
        f.key: {
            "title": f.title,
            "claim": f.claim,
            "holds": f.holds,
            "reasons": f.reasons,
            "criteria": {
                c.name: {"value": c.value, "rule": c.rule, "passed": c.passed, "reason": c.reason} for c in f.criteria
            },
            "notes": f.notes,
            "rows": f.rows,
            "differences": f.differences,
        }
        for f in findings
    }
    record["all_hold"] = bool(findings) and all(f.holds for f in findings)
    return plain(record)


def _ci(low: Any, high: Any) -> str:
    return f"[{fmt(low, 1)}, {fmt(high, 1)}]"


def _mean_std(mean: Any, std: Any) -> str:
    return fmt(mean, 1) if std is None else f"{fmt(mean, 1)} ± {fmt(std, 1)}"


def _value(value: Any) -> str:
    if isinstance(value, list):
        return ", ".join(fmt(v) for v in value)
    return fmt(value)


def _finding_markdown(number: int, finding: Mapping[str, Any]) -> list[str]:
    verdict = "**holds**" if finding["holds"] else "**does not hold**"
    text = [f"## {number}. {finding['title']}: {verdict}", "", finding["claim"], ""]
    header = ["row", "suite", "training seeds", "samples", "batch", "updates", "DS", "DS 95 % CI", "SR", "RC"]
    body = [
        [
            r["label"],
            r["suite"],
            ", ".join(map(str, r["training_seeds"])) or "-",
            r["samples"] if r["samples"] is not None else "-",
            r["batch"] if r["batch"] is not None else "-",
            r["updates"] if r["updates"] is not None else "-",
            _mean_std(r["ds_mean"], r["ds_std"]),
            _ci(r["ds_ci_low"], r["ds_ci_high"]),
            fmt(r["sr_mean"], 1),
            fmt(r["rc_mean"], 1),
        ]
        for r in finding["rows"]
    ]
    text += [markdown_table(header, body), ""]
    if finding["differences"]:
        text += ["Paired differences (arm − baseline), 95 % CI over routes:", ""]
        body = [
            [d["arm"], d["baseline"], d["suite"], SHORT.get(d["metric"], d["metric"]), fmt(d["difference"], 2)]
            + [_ci(d["ci_low"], d["ci_high"]), d["routes"]]
            for d in finding["differences"]
        ]
        text += [markdown_table(["arm", "baseline", "suite", "metric", "difference", "95 % CI", "routes"], body), ""]
    body = [
        [name, _value(c["value"]), c["rule"], "pass" if c["passed"] else "FAIL", c["reason"]]
        for name, c in finding["criteria"].items()
    ]
    text += ["Criteria:", "", markdown_table(["criterion", "value", "rule", "result", "why"], body), ""]
    for key, note in finding["notes"].items():
        text.append(f"- {key}: {_note(note)}")
    return [*text, ""]


def _note(note: Any) -> str:
    if isinstance(note, Mapping):
        return "; ".join(f"{k} {_note(v)}" for k, v in note.items())
    if isinstance(note, list):
        return "[" + ", ".join(_note(v) for v in note) + "]"
    return fmt(note)


def _flat(values: Mapping[str, Any], prefix: str = "") -> list[str]:
    lines = []
    for key, value in values.items():
        if isinstance(value, Mapping):
            lines += _flat(value, f"{prefix}{key}.")
        else:
            lines.append(f"{prefix}{key}={value}")
    return lines


def reproduction_markdown(record: Mapping[str, Any]) -> str:
    """``results/reproduction.md``: a rendering of the JSON record, so the two never disagree."""
    evaluate = record.get("evaluate", {})
    text = [
        "# CLEAR local reproduction: the paper's three findings",
        "",
        f"Regenerate: `{record.get('command', '?')}`",
        "",
        f"- commit: `{record.get('commit', '?')}`",
        f"- started {record.get('started', '?')}, finished {record.get('finished', '?')}, "
        f"wall time {fmt(record.get('wall_time_s'), 0)} s",
        f"- training seeds per arm: {', '.join(map(str, record.get('training_seeds', []))) or '?'}",
        f"- evaluation: suites {', '.join(evaluate.get('suites', []))}; route_limit {evaluate.get('route_limit')}; "
        f"{evaluate.get('seeds')} evaluation seeds per route (root seed {evaluate.get('seed')}); "
        f"protocol {evaluate.get('protocol')}",
        f"- pretrain validation: {_note(record.get('pretrain_val') or 'not reachable')}",
        f"- MLflow: parent run `{record.get('parent_run_id', '?')}` at {record.get('mlflow_uri', '?')}",
    ]
    for name, check in record.get("protocol_checks", {}).items():
        if not check["passed"]:
            text.append(f"- **protocol not met**: {name} = {_value(check['value'])}, needs {check['rule']}")
    text += ["", "## Verdicts", ""]
    findings = record["findings"]
    body = [
        [f"{i}. {f['title']}", "yes" if f["holds"] else "no", "; ".join(f["reasons"]) or "all criteria pass"]
        for i, f in enumerate(findings.values(), start=1)
    ]
    text += [markdown_table(["finding", "holds", "why"], body), ""]
    for i, finding in enumerate(findings.values(), start=1):
        text += _finding_markdown(i, finding)
    text += ["## How the numbers are computed", "", record.get("method", METHOD), ""]
    settings = {k: record[k] for k in ("prep", "pretrain") if k in record}
    if settings:
        text += ["<details><summary>prep and pretrain settings</summary>", "", "```"]
        text += _flat(settings)
        text += ["```", "", "</details>", ""]
    return "\n".join(text)
