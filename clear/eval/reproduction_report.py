"""The reproduction's record: the JSON payload (provenance, method, protocol checks, findings) and its markdown.

The findings themselves (their criteria and verdicts) are ``clear.eval.reproduction``'s; this module only
writes them down, in ``reproduction.json`` and ``reproduction.md`` (``pipelines/ablate.py reproduce``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from clear.eval import verdict
from clear.eval.ablation import SHORT
from clear.eval.reproduction import MIN_EVALUATION_SEEDS, MIN_TRAINING_SEEDS, PRIMARY, SECONDARY, Finding
from clear.eval.tables import fmt, markdown_table
from clear.eval.two_level import CONFIDENCE, REPLICATES

METHOD = (
    "The unit is the route. A row's DS / SR / RC: the mean over training seeds and routes of each route's "
    "mean over its evaluation seeds (± the sample std of the per-seed means; the per-seed DS beside). "
    "Every interval is a 95 % percentile bootstrap with two levels, crossed ({replicates} replicates, 2,000 for "
    "the IQM and the probability of improvement, seed 0; "
    "`clear.eval.two_level.crossed_interval`): each replicate draws the routes once, shared by the arms "
    "compared (a difference is paired by route), and each arm's training seeds once for all of its routes "
    "(a seed's effect is shared by its routes). IL and the expert are one model each: only their routes vary. "
    "IQM: rliable's interquartile mean of the (seed, route) cells; probability of improvement: P(a run of "
    "the arm beats a run of the baseline on the same route), ties half, averaged over routes (rliable's "
    "definition). Verdicts: a criterion holds when its interval is above 0, fails when below, is "
    "inconclusive when it covers 0, and is not informative when every run scored the same; a finding holds "
    "when all its counted criteria hold, fails when any fails, else inconclusive."
).format(replicates=f"{REPLICATES:,}")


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


def protocol_checks(
    training_seeds: int, suites: Sequence[str], evaluation_seeds: int, route_limit: int | None
) -> dict[str, dict[str, Any]]:
    """The reproduction's own design requirements (not a finding's): enough training and evaluation seeds,
    both suites, every route of them."""
    return {
        "training_seeds_per_arm": {
            "value": training_seeds,
            "rule": f">= {MIN_TRAINING_SEEDS}",
            "passed": training_seeds >= MIN_TRAINING_SEEDS,
        },
        "evaluation_seeds_per_route": {
            "value": evaluation_seeds,
            "rule": f">= {MIN_EVALUATION_SEEDS}",
            "passed": evaluation_seeds >= MIN_EVALUATION_SEEDS,
        },
        "suites": {
            "value": list(suites),
            "rule": f"{PRIMARY} and {SECONDARY}",
            "passed": PRIMARY in suites and SECONDARY in suites,
        },
        "full_suites": {
            "value": "every route" if route_limit is None else f"route_limit {route_limit}",
            "rule": "every route (route_limit null)",
            "passed": route_limit is None,
        },
    }


def _criterion(c: verdict.Criterion) -> dict[str, Any]:
    interval = c.interval
    return {
        "rule": c.rule,
        "state": c.state,
        "estimate": None if interval is None else interval.estimate,
        "ci": None if interval is None else [interval.low, interval.high],
        "reason": c.reason,
    }


def reproduction_record(findings: Sequence[Finding], provenance: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON payload: provenance (command, commit, times, settings) and each finding with its ``verdict``."""
    record: dict[str, Any] = dict(provenance)
    record["method"] = METHOD
    record["confidence"] = CONFIDENCE
    record["findings"] = {
        f.key: {
            "title": f.title,
            "claim": f.claim,
            "verdict": f.verdict,
            "reasons": f.reasons,
            "criteria": {c.name: _criterion(c) for c in f.criteria},
            "notes": f.notes,
            "rows": f.rows,
            "differences": f.differences,
        }
        for f in findings
    }
    record["verdicts"] = {f.key: f.verdict for f in findings}
    return plain(record)


def _ci(low: Any, high: Any) -> str:
    return f"[{fmt(low, 1)}, {fmt(high, 1)}]"


def _mean_std(mean: Any, std: Any) -> str:
    return fmt(mean, 1) if std is None else f"{fmt(mean, 1)} ± {fmt(std, 1)}"


def _value(value: Any) -> str:
    if isinstance(value, list):
        return ", ".join(fmt(v) for v in value)
    return fmt(value)


def _per_seed(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{seed}: {fmt(v, 1)}" for seed, v in values.items()) or "-"


def _finding_markdown(number: int, finding: Mapping[str, Any]) -> list[str]:
    text = [f"## {number}. {finding['title']}: **{finding['verdict']}**", "", finding["claim"], ""]
    header = ["row", "suite", "routes", "training seeds", "eval seeds", "samples", "batch", "DS", "DS 95 % CI"]
    header += ["DS IQM [95 % CI]", "DS per training seed", "SR", "RC", "DS extended (speeding 0.8)"]
    body = [
        [
            r["label"],
            r["suite"],
            r["routes"],
            len(r["training_seeds"]) or "-",
            r["evaluation_seeds"],
            r["samples"] if r["samples"] is not None else "-",
            r["batch"] if r["batch"] is not None else "-",
            _mean_std(r["ds_mean"], r["ds_std"]),
            _ci(r["ds_ci_low"], r["ds_ci_high"]),
            f"{fmt(r['ds_iqm'], 1)} {_ci(*r['ds_iqm_ci'])}",
            _per_seed(r["ds_per_seed"]),
            fmt(r["sr_mean"], 1),
            fmt(r["rc_mean"], 1),
            fmt(r["ds_extended_mean"], 1),
        ]
        for r in finding["rows"]
    ]
    text += [markdown_table(header, body), ""]
    if finding["differences"]:
        text += ["Differences (arm − baseline), paired by route, 95 % two-level interval:", ""]
        body = [
            [d["arm"], d["baseline"], d["suite"], SHORT.get(d["metric"], d["metric"]), fmt(d["difference"], 2)]
            + [_ci(d["ci_low"], d["ci_high"])]
            + [f"{fmt(d['probability_of_improvement'], 2)} {_ci(*d['poi_ci'])}" if "poi_ci" in d else "-"]
            + [d["routes"], f"{d['arm_training_seeds']} / {d['baseline_training_seeds']}", d["evaluation_seeds"]]
            for d in finding["differences"]
        ]
        header = ["arm", "baseline", "suite", "metric", "difference", "95 % CI", "P(improvement) [95 % CI]"]
        text += [markdown_table([*header, "routes", "training seeds", "eval seeds"], body), ""]
    body = [
        [name, c["rule"], fmt(c["estimate"], 2), _ci(*c["ci"]) if c["ci"] else "-", c["state"], c["reason"]]
        for name, c in finding["criteria"].items()
    ]
    header = ["criterion", "rule", "estimate", "95 % CI", "state", "why"]
    text += ["Criteria:", "", markdown_table(header, body), ""]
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
        [f"{i}. {f['title']}", f["verdict"], "; ".join(f["reasons"]) or "every criterion holds"]
        for i, f in enumerate(findings.values(), start=1)
    ]
    text += [markdown_table(["finding", "verdict", "why"], body), ""]
    for i, finding in enumerate(findings.values(), start=1):
        text += _finding_markdown(i, finding)
    text += ["## How the numbers are computed", "", record.get("method", METHOD), ""]
    settings = {k: record[k] for k in ("prep", "pretrain") if k in record}
    if settings:
        text += ["<details><summary>prep and pretrain settings</summary>", "", "```"]
        text += _flat(settings)
        text += ["```", "", "</details>", ""]
    return "\n".join(text)
