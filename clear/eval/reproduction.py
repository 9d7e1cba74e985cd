"""The paper's three findings as tables with tri-state verdicts (issue #25's decisive reproduction).

1. ``clear_vs_il``: CLEAR (residual waypoint RL at the ladder's top budget) vs IL only: CLEAR - IL DS > 0 on
   both held-out suites, CLEAR's longest6 DS at least 1.5x IL's (the paper: 2.16x) as the difference
   ``CLEAR - 1.5 IL > 0`` with its interval, and SR not lower on either suite.
2. ``action_space``: waypoint - control DS > 0 on longest6 at the same budget and batch (bench2drive beside).
3. ``scaling``: the ladder's three budgets in the paper's 1 : 4 : 10 ratio, every consecutive step's DS
   difference > 0 on longest6 (bench2drive beside).

Every criterion is a difference with the crossed two-level bootstrap interval of ``clear.eval.two_level``
(routes drawn once for both arms, each arm's training seeds drawn once for all its routes), judged by
``clear.eval.verdict``: holds (lower bound > 0), fails (upper bound < 0), inconclusive (covers 0), or not
informative (every run scored the same, as SR 0 against SR 0). "SR not lower" fails only when SR is lower
with its interval below 0. A finding holds when all its counted criteria hold and fails when any fails.

Each table row keeps its design: the routes, the training seeds (their per-seed DS beside the mean) and the
evaluation seeds per route. Beside the mean: rliable's interquartile mean, and for every DS difference the
probability of improvement (a run of the arm beating a run of the baseline on the same route), both with
their crossed intervals. Everything is a pure function of ``ArmRun`` rows (the references IL and expert are
one ``ArmRun`` each: one model, so only their routes vary), testable on synthetic episodes; the JSON record
and its markdown are ``reproduction_report``'s.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clear.eval import two_level as tl
from clear.eval import verdict
from clear.eval.ablation import ABLATION_METRICS, ArmRun
from clear.eval.aggregate import TABLE_METRICS

PRIMARY = "longest6"  # the suite each finding is judged on first (the paper's headline numbers)
SECONDARY = "bench2drive"
MIN_DS_RATIO = 1.5  # CLEAR's longest6 DS at least 1.5x IL's (the paper reports 2.16x)
LADDER_RATIO = (1.0, 4.0, 10.0)  # the paper's 10M : 40M : 100M
RATIO_TOLERANCE = 0.02  # relative: rounding a scaled budget to whole samples may move it a little
MIN_TRAINING_SEEDS = 5  # issue #25: >= 5 training seeds per RL arm
MIN_EVALUATION_SEEDS = 2  # issue #25: >= 2 evaluation seeds per route for every row
FINDING_KEYS = ("clear_vs_il", "action_space", "scaling")
ROW_MEANS = {"success_rate": "sr_mean", "route_completion": "rc_mean", "driving_score_extended": "ds_extended_mean"}


@dataclass(frozen=True)
class Finding:
    """One finding: its table rows, differences, counted criteria and informational notes."""

    key: str
    title: str
    claim: str
    rows: list[dict[str, Any]]
    differences: list[dict[str, Any]]
    criteria: list[verdict.Criterion]
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def verdict(self) -> str:
        return verdict.finding_verdict(self.criteria)

    @property
    def reasons(self) -> list[str]:
        """Why the finding is not ``holds``: each criterion that did not hold, and those not counted."""
        if not self.criteria:
            return ["no criterion could be computed"]
        return [f"{c.name}: {c.state}, {c.reason}" for c in self.criteria if c.state != verdict.HOLDS]


# -- score matrices ---------------------------------------------------------------------------------------------
def _has_suite(runs: Sequence[ArmRun], suite: str) -> bool:
    return bool(runs) and all(any(r.suite == suite for r in run.results) for run in runs)


def matrix(runs: Sequence[ArmRun], suite: str, metric: str) -> tl.ScoreMatrix:
    """The runs' training seeds x routes of one table metric on ``suite`` (success as a percentage)."""
    key, scale = TABLE_METRICS[metric]
    cells: dict[tuple[int, int], list[float]] = {}
    seeds = [run.seed for run in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"arm {runs[0].arm!r} has several runs for training seed(s) {sorted(seeds)}")
    for run in runs:
        for result in run.results:
            if result.suite == suite:
                cells.setdefault((run.seed, result.route_id), []).append(float(result.metrics[key]) * scale)
    return tl.score_matrix(cells)


def _matrix_or_none(runs: Sequence[ArmRun], suite: str, metric: str) -> tl.ScoreMatrix | None:
    if not _has_suite(runs, suite):
        return None
    try:
        return matrix(runs, suite, metric)
    except tl.NonFiniteScores:  # a broken metric: reported as "cannot be judged", never as a number
        return None


# -- table rows -------------------------------------------------------------------------------------------------
def table_rows(
    groups: Sequence[tuple[str, Sequence[ArmRun]]], suites: Sequence[str], references: Sequence[str] = ()
) -> list[dict[str, Any]]:
    """One row per (label, suite) in the groups' order; suites a group did not drive are left out.
    ``references``: labels with no training seed (IL, expert: one model)."""
    rows = []
    for label, runs in groups:
        reference = label in references
        for suite in suites:
            ds = _matrix_or_none(runs, suite, "driving_score")
            if ds is None:
                continue
            per_seed = ds.values.mean(axis=1)
            mean = tl.crossed_interval(tl.mean_score, [ds])
            iqm = tl.crossed_interval(tl.interquartile_mean, [ds], replicates=2_000)
            extra = runs[0].extra
            row: dict[str, Any] = {
                "label": label,
                "suite": suite,
                "training_seeds": [] if reference else list(ds.seeds),
                "routes": len(ds.routes),
                "evaluation_seeds": ds.evaluation_seeds,
                "samples": None if reference else extra.get("samples"),
                "batch": None if reference else extra.get("batch"),
                "updates": None if reference else extra.get("updates"),
                "ds_mean": mean.estimate,
                "ds_std": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else None,
                "ds_per_seed": {} if reference else {str(s): float(v) for s, v in zip(ds.seeds, per_seed, strict=True)},
                "ds_ci_low": mean.low,
                "ds_ci_high": mean.high,
                "ds_iqm": iqm.estimate,
                "ds_iqm_ci": [iqm.low, iqm.high],
            }
            for metric, key in ROW_MEANS.items():
                values = _matrix_or_none(runs, suite, metric)
                row[key] = None if values is None else float(values.values.mean())
            rows.append(row)
    return rows


def _row(rows: Sequence[Mapping[str, Any]], label: str, suite: str) -> Mapping[str, Any] | None:
    return next((r for r in rows if r["label"] == label and r["suite"] == suite), None)


# -- differences and criteria -------------------------------------------------------------------------------------
def difference(
    arm: tuple[str, Sequence[ArmRun]], baseline: tuple[str, Sequence[ArmRun]], suite: str, metric: str
) -> dict[str, Any] | None:
    """``arm - baseline`` of one metric on one suite with its crossed interval (and, for DS, the probability
    of improvement); None when either side did not drive the suite or the routes differ."""
    a, b = _matrix_or_none(arm[1], suite, metric), _matrix_or_none(baseline[1], suite, metric)
    if a is None or b is None or a.routes != b.routes:
        return None
    interval = tl.crossed_interval(tl.scaled_difference(1.0), [a, b])
    out: dict[str, Any] = {
        "arm": arm[0],
        "baseline": baseline[0],
        "suite": suite,
        "metric": metric,
        "difference": interval.estimate,
        "ci_low": interval.low,
        "ci_high": interval.high,
        "routes": len(a.routes),
        "arm_training_seeds": len(a.seeds),
        "baseline_training_seeds": len(b.seeds),
        "evaluation_seeds": min(a.evaluation_seeds, b.evaluation_seeds),
    }
    if metric == "driving_score":
        poi = tl.crossed_interval(tl.probability_of_improvement, [a, b], replicates=2_000)
        out.update(probability_of_improvement=poi.estimate, poi_ci=[poi.low, poi.high])
    return out


def differences(
    arm: tuple[str, Sequence[ArmRun]], baseline: tuple[str, Sequence[ArmRun]], suites: Sequence[str]
) -> list[dict[str, Any]]:
    found = (difference(arm, baseline, suite, metric) for suite in suites for metric in ABLATION_METRICS)
    return [d for d in found if d is not None]


def _greater(
    name: str, arm: tuple[str, Sequence[ArmRun]], baseline: tuple[str, Sequence[ArmRun]], suite: str, scale: float = 1.0
) -> verdict.Criterion:
    """``mean(arm) - scale * mean(baseline) > 0`` on DS of ``suite``."""
    rule = f"{arm[0]} - {'' if scale == 1.0 else f'{scale:g} x '}{baseline[0]} DS on {suite} > 0"
    a, b = _matrix_or_none(arm[1], suite, "driving_score"), _matrix_or_none(baseline[1], suite, "driving_score")
    if a is None or b is None:
        return verdict.missing(name, rule, f"{suite} was not evaluated (or not finite) for {arm[0]} and {baseline[0]}")
    if a.routes != b.routes:
        return verdict.missing(name, rule, f"{arm[0]} and {baseline[0]} drove different {suite} routes")
    return verdict.judge(name, rule, tl.crossed_interval(tl.scaled_difference(scale), [a, b]), a.values, b.values)


def _not_lower(
    name: str, arm: tuple[str, Sequence[ArmRun]], baseline: tuple[str, Sequence[ArmRun]], suite: str
) -> verdict.Criterion:
    """SR not lower: fails only when ``arm - baseline`` SR is below 0 with its interval."""
    rule = f"{arm[0]} SR on {suite} not lower than {baseline[0]}'s"
    a, b = _matrix_or_none(arm[1], suite, "success_rate"), _matrix_or_none(baseline[1], suite, "success_rate")
    if a is None or b is None or a.routes != b.routes:
        return verdict.missing(name, rule, f"{suite} was not evaluated for {arm[0]} and {baseline[0]}")
    judged = verdict.judge(name, rule, tl.crossed_interval(tl.scaled_difference(1.0), [a, b]), a.values, b.values)
    if judged.state in (verdict.FAILS, verdict.NOT_INFORMATIVE):
        return judged
    return verdict.Criterion(name, rule, judged.interval, verdict.HOLDS)  # not shown lower


def _expert_ceiling(rows: Sequence[Mapping[str, Any]], expert: str, suites: Sequence[str]) -> dict[str, bool | None]:
    """Per suite: whether the expert's DS is at least every other row's (None: no expert row there)."""
    out: dict[str, bool | None] = {}
    for suite in suites:
        ceiling = _row(rows, expert, suite)
        others = [r["ds_mean"] for r in rows if r["suite"] == suite and r["label"] != expert]
        out[suite] = None if ceiling is None else all(ceiling["ds_mean"] >= v for v in others)
    return out


def _reported(criterion: verdict.Criterion) -> dict[str, Any]:
    """A criterion shown beside a finding but not counted in its verdict."""
    interval = criterion.interval
    return {
        "rule": criterion.rule,
        "state": criterion.state,
        "interval": None if interval is None else [interval.estimate, interval.low, interval.high],
        "reason": criterion.reason,
    }


# -- the three findings -------------------------------------------------------------------------------------------
def clear_vs_il(
    clear: tuple[str, Sequence[ArmRun]], il: ArmRun, expert: ArmRun | None, suites: Sequence[str]
) -> Finding:
    """Finding 1: ``clear`` = (label, the top ladder point's waypoint runs) against the IL row."""
    label = clear[0]
    il_group = ("IL", [il])
    groups = [il_group, clear] + ([("expert", [expert])] if expert else [])
    rows = table_rows(groups, suites, references=("IL", "expert"))
    criteria = [
        _greater(f"ds_diff_{PRIMARY}", clear, il_group, PRIMARY),
        _greater(f"ds_diff_{SECONDARY}", clear, il_group, SECONDARY),
        _greater(f"ds_ratio_{PRIMARY}", clear, il_group, PRIMARY, scale=MIN_DS_RATIO),
        _not_lower(f"sr_not_lower_{PRIMARY}", clear, il_group, PRIMARY),
        _not_lower(f"sr_not_lower_{SECONDARY}", clear, il_group, SECONDARY),
    ]
    return Finding(
        "clear_vs_il",
        f"{label} vs IL only",
        f"CLEAR - IL DS > 0 on {PRIMARY} and {SECONDARY}, CLEAR's {PRIMARY} DS >= {MIN_DS_RATIO}x IL's "
        f"(paper: 2.16x; tested as CLEAR - {MIN_DS_RATIO} x IL > 0), SR not lower on either suite; every "
        "difference with its 95 % two-level interval.",
        rows,
        differences(clear, il_group, suites),
        criteria,
        {
            "expert_is_ceiling": _expert_ceiling(rows, "expert", suites),
            "il_training_seed": "IL is one pretrained model: its own training seed is not a level of the interval",
        },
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
    notes: dict[str, Any] = {"expert_is_ceiling": _expert_ceiling(rows, "expert", suites)}
    if SECONDARY in suites:
        notes[f"ds_diff_{SECONDARY}"] = _reported(_greater(f"ds_diff_{SECONDARY}", waypoint, control, SECONDARY))
    return Finding(
        "action_space",
        f"RL action space: {waypoint[0]} vs {control[0]}",
        f"Residual waypoints ahead of direct control on {PRIMARY} at the same budget (paper: 39.89 vs 33.91 DS): "
        f"waypoint - control DS > 0 with its 95 % two-level interval ({SECONDARY} reported beside).",
        rows,
        differences(waypoint, control, suites),
        [_greater(f"ds_diff_{PRIMARY}", waypoint, control, PRIMARY)],
        notes,
    )


def _ratios(samples: Sequence[Any]) -> list[float] | None:
    if not samples or any(not isinstance(s, (int, float)) or s <= 0 for s in samples):
        return None
    return [s / samples[0] for s in samples]


def _matches_ladder_ratio(ratios: Sequence[float]) -> bool:
    return len(ratios) == len(LADDER_RATIO) and all(
        abs(r - want) <= RATIO_TOLERANCE * want for r, want in zip(ratios, LADDER_RATIO, strict=True)
    )


def scaling(
    ladder: Sequence[tuple[str, Sequence[ArmRun]]], il: ArmRun | None, expert: ArmRun | None, suites: Sequence[str]
) -> Finding:
    """Finding 3: the ladder (in budget order), every consecutive step's DS difference > 0 on the primary
    suite. A ladder off the 1 : 4 : 10 ratio is not the paper's: its steps are reported, not judged."""
    groups = ([("IL", [il])] if il else []) + list(ladder) + ([("expert", [expert])] if expert else [])
    rows = table_rows(groups, suites, references=("IL", "expert"))
    steps = list(zip(ladder, ladder[1:], strict=False))
    samples = [runs[0].extra.get("samples") if runs else None for _, runs in ladder]
    ratios = _ratios(samples)
    notes: dict[str, Any] = {
        "points": [
            {k: (runs[0].extra.get(k) if runs else None) for k in ("samples", "batch", "updates")} | {"label": name}
            for name, runs in ladder
        ],
        "budget_ratios": ratios,
        "expert_is_ceiling": _expert_ceiling(rows, "expert", suites),
    }
    criteria = []
    for low, high in steps:
        name, rule = f"ds_step_{low[0]}_to_{high[0]}_{PRIMARY}", f"{high[0]} - {low[0]} DS on {PRIMARY} > 0"
        if ratios is None or not _matches_ladder_ratio(ratios):
            criteria.append(verdict.missing(name, rule, f"ladder budgets {samples} are not in the ratio 1 : 4 : 10"))
        else:
            criteria.append(_greater(name, high, low, PRIMARY))
        if SECONDARY in suites:
            notes[f"ds_step_{low[0]}_to_{high[0]}_{SECONDARY}"] = _reported(_greater(name, high, low, SECONDARY))
    if len(ladder) != len(LADDER_RATIO):
        criteria.append(verdict.missing("ladder", "three budgets", f"the ladder has {len(ladder)} points"))
    return Finding(
        "scaling",
        "Effect of scaling: " + " / ".join(name for name, _ in ladder),
        f"Three budgets in the paper's 1 : 4 : 10 ratio; every consecutive step's DS difference > 0 on {PRIMARY} "
        f"with its 95 % two-level interval ({SECONDARY} reported beside).",
        rows,
        [d for low, high in steps for d in differences(high, low, suites)],
        criteria,
        notes,
    )
