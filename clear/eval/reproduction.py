"""The paper's three findings as tables with verdicts (issue #10's local reproduction).

1. ``clear_vs_il``: CLEAR (residual waypoint RL at the ladder's top budget) vs IL only, on both held-out
   suites: CLEAR's longest6 DS >= 1.5x IL's (the paper: 2.16x), CLEAR - IL DS > 0 on bench2drive, SR not
   lower on either suite, and the 95 % CI of CLEAR - IL DS above zero on both.
2. ``action_space``: waypoint vs direct control at the same budget and batch: waypoint - control DS > 0 on
   longest6 (its CI and whether it excludes 0 are stated, not required).
3. ``scaling``: the ladder's three budgets in the paper's 1 : 4 : 10 ratio, DS means strictly increasing
   with budget on longest6 (bench2drive reported beside).

Everything here is a pure function of ``ArmRun`` rows (one per arm and training seed; the reference rows
IL and expert are one ``ArmRun`` each, from the reference evaluation's episodes), so the verdicts are
testable on synthetic episodes. Numbers reuse ``clear.eval.ablation``: a row's DS / SR / RC is the mean
over training seeds of each seed's table number (``arm_rows``), its DS CI the percentile bootstrap over
routes of each route's DS pooled over every training and evaluation seed, and a difference is
``arm_differences``' paired bootstrap over routes with training seeds pooled per route. A criterion whose
value is missing or NaN fails with the reason, so a finding that cannot be judged never holds. The JSON
record and its markdown are ``reproduction_report``'s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from clear.eval.ablation import ArmRun, arm_differences, arm_rows, pooled
from clear.eval.aggregate import bootstrap_ci, route_means
from clear.eval.tables import fmt

PRIMARY = "longest6"  # the suite each finding is judged on first (the paper's headline numbers)
SECONDARY = "bench2drive"
MIN_DS_RATIO = 1.5  # issue #10: CLEAR's longest6 DS at least 1.5x IL's (the paper reports 2.16x)
LADDER_RATIO = (1.0, 4.0, 10.0)  # the paper's 10M : 40M : 100M
RATIO_TOLERANCE = 0.02  # relative: rounding a scaled budget to whole samples may move it a little
MIN_TRAINING_SEEDS = 3  # issue #10: "at least 3 seeds per arm"
FINDING_KEYS = ("clear_vs_il", "action_space", "scaling")


@dataclass(frozen=True)
class Criterion:
    """One test of a finding: its value, the rule it must meet, and whether it does."""

    name: str
    value: Any  # a number, a list of numbers, or None where it could not be computed
    rule: str  # what the value must satisfy, in words ("> 0", ">= 1.5", "strictly increasing")
    passed: bool
    reason: str = ""  # why it failed or could not be judged ("" when it passed)


@dataclass(frozen=True)
class Finding:
    """One finding: its table rows, paired differences, criteria and informational notes."""

    key: str
    title: str
    claim: str
    rows: list[dict[str, Any]]
    differences: list[dict[str, Any]]
    criteria: list[Criterion]
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def holds(self) -> bool:
        return bool(self.criteria) and all(c.passed for c in self.criteria)

    @property
    def reasons(self) -> list[str]:
        if not self.criteria:
            return ["no criterion could be computed"]
        return [f"{c.name}: {c.reason}" for c in self.criteria if not c.passed]


# -- table rows -----------------------------------------------------------------------------------------
def _relabel(runs: Sequence[ArmRun], label: str) -> list[ArmRun]:
    return [replace(run, arm=label) for run in runs]


def _has_suite(runs: Sequence[ArmRun], suite: str) -> bool:
    return bool(runs) and all(any(r.suite == suite for r in run.results) for run in runs)


def table_rows(
    groups: Sequence[tuple[str, Sequence[ArmRun]]], suites: Sequence[str], references: Sequence[str] = ()
) -> list[dict[str, Any]]:
    """One row per (label, suite) in the groups' order. ``references``: labels with no training seed (IL,
    expert: one ``ArmRun`` of the reference evaluation). Suites a group did not drive are left out."""
    rows = []
    for label, runs in groups:
        runs = _relabel(runs, label)
        present = [s for s in suites if _has_suite(runs, s)]
        for base in arm_rows(runs, present, {}):
            suite = base["suite"]
            route_ds = [m.metrics["driving_score"] for m in route_means(pooled(runs, suite))]
            low, high = bootstrap_ci(route_ds)
            reference = label in references
            rows.append(
                {
                    "label": label,
                    "suite": suite,
                    "training_seeds": [] if reference else sorted(r.seed for r in runs),
                    "samples": None if reference else base.get("samples"),
                    "batch": None if reference else base.get("batch"),
                    "updates": None if reference else base.get("updates"),
                    "ds_mean": base["driving_score_mean"],
                    "ds_std": base["driving_score_std"],
                    "ds_ci_low": low,
                    "ds_ci_high": high,
                    "sr_mean": base["success_rate_mean"],
                    "rc_mean": base["route_completion_mean"],
                    "routes": len(route_ds),
                }
            )
    return rows


def differences(
    arm: tuple[str, Sequence[ArmRun]], baseline: tuple[str, Sequence[ArmRun]], suites: Sequence[str]
) -> list[dict[str, Any]]:
    """``arm`` minus ``baseline`` per suite both drove and metric: ``arm_differences``' paired bootstrap."""
    runs = _relabel(arm[1], arm[0]) + _relabel(baseline[1], baseline[0])
    shared = [s for s in suites if _has_suite(arm[1], s) and _has_suite(baseline[1], s)]
    return arm_differences(runs, baseline[0], shared) if shared else []


def _row(rows: Sequence[Mapping[str, Any]], label: str, suite: str) -> Mapping[str, Any] | None:
    return next((r for r in rows if r["label"] == label and r["suite"] == suite), None)


def _difference(diffs: Sequence[Mapping[str, Any]], suite: str, metric: str) -> Mapping[str, Any] | None:
    return next((d for d in diffs if d["suite"] == suite and d["metric"] == metric), None)


# -- criteria -------------------------------------------------------------------------------------------
def _finite(value: Any) -> bool:
    values = value if isinstance(value, (list, tuple)) else [value]
    return bool(values) and all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def criterion(name: str, value: Any, rule: str, test: Callable[[Any], bool], missing: str = "") -> Criterion:
    """``test(value)`` as a criterion; a value that is None or not finite fails as "cannot be judged"."""
    if value is None:
        return Criterion(name, None, rule, False, f"cannot be judged: {missing or 'no value'}")
    if not _finite(value):
        return Criterion(name, value, rule, False, f"cannot be judged: {name} is {value} (not a finite number)")
    if test(value):
        return Criterion(name, value, rule, True)
    # A failed scalar with 4 decimals: 1.4998 against ">= 1.5" must not read "1.50" (fmt leaves ints whole).
    shown = ", ".join(fmt(v) for v in value) if isinstance(value, (list, tuple)) else fmt(value, digits=4)
    return Criterion(name, value, rule, False, f"{shown}, needs {rule}")


def _field(found: Mapping[str, Any] | None, key: str) -> Any:
    return None if found is None else found[key]


def _expert_ceiling(rows: Sequence[Mapping[str, Any]], expert: str, suites: Sequence[str]) -> dict[str, bool | None]:
    """Per suite: whether the expert's DS is at least every other row's (None: no expert row there)."""
    out: dict[str, bool | None] = {}
    for suite in suites:
        ceiling = _row(rows, expert, suite)
        others = [r["ds_mean"] for r in rows if r["suite"] == suite and r["label"] != expert]
        out[suite] = None if ceiling is None else all(ceiling["ds_mean"] >= v for v in others)
    return out


def _strictly_increasing(values: Sequence[float]) -> bool:
    return all(b > a for a, b in zip(values, values[1:], strict=False))


def _ratios(samples: Sequence[Any]) -> list[float] | None:
    if not samples or any(not isinstance(s, (int, float)) or s <= 0 for s in samples):
        return None
    return [s / samples[0] for s in samples]


def _matches_ladder_ratio(ratios: Sequence[float]) -> bool:
    return len(ratios) == len(LADDER_RATIO) and all(
        abs(r - want) <= RATIO_TOLERANCE * want for r, want in zip(ratios, LADDER_RATIO, strict=True)
    )


# -- the three findings ---------------------------------------------------------------------------------
def clear_vs_il(
    clear: tuple[str, Sequence[ArmRun]], il: ArmRun, expert: ArmRun | None, suites: Sequence[str]
) -> Finding:
    """Finding 1: ``clear`` = (label, the top ladder point's waypoint runs) against the IL row."""
    label = clear[0]
    groups = [("IL", [il]), clear] + ([("expert", [expert])] if expert else [])
    rows = table_rows(groups, suites, references=("IL", "expert"))
    diffs = differences(clear, ("IL", [il]), suites)

    clear_ds, il_ds = _field(_row(rows, label, PRIMARY), "ds_mean"), _field(_row(rows, "IL", PRIMARY), "ds_mean")
    ratio_rule = f">= {MIN_DS_RATIO}"
    if _finite([clear_ds, il_ds]) and il_ds <= 0:  # a ratio to zero is undefined; say which side is ahead
        ahead = clear_ds > 0
        why = "" if ahead else f"IL's {PRIMARY} DS is 0 and {label}'s is not above it"
        criteria = [Criterion(f"ds_ratio_{PRIMARY}", None, f"{ratio_rule} (IL DS is 0: CLEAR DS > 0)", ahead, why)]
    else:
        ratio = None if clear_ds is None or il_ds is None else clear_ds / il_ds
        missing = f"{PRIMARY} was not evaluated for {label} and IL"
        criteria = [criterion(f"ds_ratio_{PRIMARY}", ratio, ratio_rule, lambda v: v >= MIN_DS_RATIO, missing)]
    ds_secondary = _field(_difference(diffs, SECONDARY, "driving_score"), "difference")
    criteria.append(
        criterion(f"ds_diff_{SECONDARY}", ds_secondary, "> 0", lambda v: v > 0, f"{SECONDARY} was not evaluated")
    )
    for suite in (PRIMARY, SECONDARY):
        sr = _field(_difference(diffs, suite, "success_rate"), "difference")
        criteria.append(criterion(f"sr_diff_{suite}", sr, ">= 0 (SR not lower)", lambda v: v >= 0, f"{suite} missing"))
    for suite in (PRIMARY, SECONDARY):
        low = _field(_difference(diffs, suite, "driving_score"), "ci_low")
        criteria.append(criterion(f"ds_diff_ci_low_{suite}", low, "> 0", lambda v: v > 0, f"{suite} missing"))
    return Finding(
        "clear_vs_il",
        f"{label} vs IL only",
        f"CLEAR's {PRIMARY} DS >= {MIN_DS_RATIO}x IL's (paper: 2.16x) and higher on {SECONDARY}, SR not lower, "
        "the 95 % CI of the DS difference above zero on both suites.",
        rows,
        diffs,
        criteria,
        {"expert_is_ceiling": _expert_ceiling(rows, "expert", suites)},
    )


def action_space(
    waypoint: tuple[str, Sequence[ArmRun]],
    control: tuple[str, Sequence[ArmRun]],
    expert: ArmRun | None,
    suites: Sequence[str],
) -> Finding:
    """Finding 2: residual waypoints vs direct control, both at the same budget and batch."""
    groups = [waypoint, control] + ([("expert", [expert])] if expert else [])
    rows = table_rows(groups, suites, references=("expert",))
    diffs = differences(waypoint, control, suites)
    notes: dict[str, Any] = {}
    for suite in suites:
        d = _difference(diffs, suite, "driving_score")
        if d is not None:
            notes[f"ds_diff_{suite}"] = {
                "difference": d["difference"],
                "ci": [d["ci_low"], d["ci_high"]],
                "ci_excludes_zero": bool(d["ci_low"] > 0 or d["ci_high"] < 0),
            }
    notes["expert_is_ceiling"] = _expert_ceiling(rows, "expert", suites)
    ds = _field(_difference(diffs, PRIMARY, "driving_score"), "difference")
    criteria = [criterion(f"ds_diff_{PRIMARY}", ds, "> 0", lambda v: v > 0, f"{PRIMARY} was not evaluated")]
    return Finding(
        "action_space",
        f"RL action space: {waypoint[0]} vs {control[0]}",
        f"Residual waypoints ahead of direct control on {PRIMARY} at the same budget (paper: 39.89 vs 33.91 DS); "
        "the CI of the difference is stated.",
        rows,
        diffs,
        criteria,
        notes,
    )


def scaling(
    ladder: Sequence[tuple[str, Sequence[ArmRun]]], il: ArmRun | None, expert: ArmRun | None, suites: Sequence[str]
) -> Finding:
    """Finding 3: the ladder (in budget order) with DS strictly increasing on the primary suite."""
    groups = ([("IL", [il])] if il else []) + list(ladder) + ([("expert", [expert])] if expert else [])
    rows = table_rows(groups, suites, references=("IL", "expert"))
    diffs = [d for point in ladder[1:] for d in differences(point, ladder[0], suites)] if ladder else []
    samples = [runs[0].extra.get("samples") if runs else None for _, runs in ladder]
    ratios = _ratios(samples)
    criteria = [
        criterion(
            "budget_ratio",
            ratios,
            "1 : 4 : 10 (three points)",
            _matches_ladder_ratio,
            f"ladder budgets {samples} are not all positive",
        )
    ]
    notes: dict[str, Any] = {
        "points": [
            {k: (runs[0].extra.get(k) if runs else None) for k in ("samples", "batch", "updates")} | {"label": name}
            for name, runs in ladder
        ]
    }
    for suite in (PRIMARY, SECONDARY):
        means = [_field(_row(rows, name, suite), "ds_mean") for name, _ in ladder]
        values = None if any(m is None for m in means) else means
        check = criterion(
            f"ds_increasing_{suite}",
            values,
            "strictly increasing with budget",
            _strictly_increasing,
            f"{suite} was not evaluated for every ladder point",
        )
        if suite == PRIMARY:
            criteria.append(check)
        else:  # reported beside, not required
            notes[check.name] = {"value": check.value, "passed": check.passed, "reason": check.reason}
    notes["expert_is_ceiling"] = _expert_ceiling(rows, "expert", suites)
    return Finding(
        "scaling",
        "Effect of scaling: " + " / ".join(name for name, _ in ladder),
        f"Three budgets in the paper's 1 : 4 : 10 ratio; DS strictly increasing with budget on {PRIMARY} "
        f"({SECONDARY} reported).",
        rows,
        diffs,
        criteria,
        notes,
    )
