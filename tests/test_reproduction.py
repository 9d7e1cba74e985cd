"""The reproduction's findings, verdicts and record (clear/eval/reproduction*.py) on synthetic episodes: no stage runs.

Each case is built so one criterion decides it, and the test says which: a finding that holds, one that
fails, one whose interval covers zero (inconclusive), one that cannot be judged (a suite missing), SR 0
against SR 0 (not informative), a ladder out of order or out of ratio."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from clear.eval import verdict as vd
from clear.eval.ablation import ArmRun
from clear.eval.reproduction import action_space, clear_vs_il, scaling
from clear.eval.reproduction_report import protocol_checks, reproduction_markdown, reproduction_record
from clear.rollout.episode_result import EpisodeResult

SUITES = ("longest6", "bench2drive")


def _episodes(policy: str, ds_by_suite: dict[str, list[float]], eval_seeds=(0, 1)) -> tuple[EpisodeResult, ...]:
    """Route i of each suite with DS ds[i] on average over the evaluation seeds (+-1 around it)."""
    out = []
    for suite, values in ds_by_suite.items():
        for route, ds in enumerate(values):
            for k, seed in enumerate(eval_seeds):
                score = ds + (1.0 if k % 2 else -1.0) * min(1.0, ds) if len(eval_seeds) > 1 else ds
                metrics = {
                    "driving_score": score,
                    "success": ds > 50,
                    "route_completion": min(100.0, ds + 20.0),
                    "driving_score_extended": ds,
                    "efficiency": 50.0,
                    "comfort": 50.0,
                    "distance": 300.0,
                    "infractions": {},
                }
                ability = "merging" if suite == "bench2drive" else None
                out.append(EpisodeResult(suite, route, ability, seed, policy, metrics))
    return tuple(out)


def _arm(name: str, per_seed: list[dict[str, list[float]]], samples: int = 100, batch: str = "64/16") -> list[ArmRun]:
    extra = {"samples": samples, "batch": batch, "updates": 2}
    return [ArmRun(name, seed, _episodes(name, ds), extra) for seed, ds in enumerate(per_seed)]


def _ref(name: str, ds: dict[str, list[float]]) -> ArmRun:
    return ArmRun(name, 0, _episodes(name, ds))


IL = {"longest6": [20.0, 30.0, 25.0, 15.0], "bench2drive": [40.0, 30.0, 35.0, 45.0]}
EXPERT = {"longest6": [95.0] * 4, "bench2drive": [95.0] * 4}


def _clear(shift: float, seeds: int = 3) -> list[dict[str, list[float]]]:
    """CLEAR at about 2.2x IL on longest6 and IL + 20 on bench2drive, each training seed a bit apart."""
    return [
        {
            "longest6": [v * 2.2 + shift + s for v in IL["longest6"]],
            "bench2drive": [v + 20.0 + s for v in IL["bench2drive"]],
        }
        for s in range(seeds)
    ]


def _states(finding) -> dict[str, str]:
    return {c.name: c.state for c in finding.criteria}


def test_clear_vs_il_holds_when_every_criterion_holds_and_keeps_the_design_in_its_rows():
    finding = clear_vs_il(("CLEAR", _arm("100M", _clear(0.0))), _ref("IL", IL), _ref("expert", EXPERT), SUITES)
    criteria = {c.name: c for c in finding.criteria}
    assert finding.verdict == vd.HOLDS and finding.reasons == []
    assert set(criteria) == {
        "ds_diff_longest6",
        "ds_diff_bench2drive",
        "ds_ratio_longest6",
        "sr_not_lower_longest6",
        "sr_not_lower_bench2drive",
    }
    # CLEAR - 1.5 x IL on longest6: 0.7 x 22.5 + the seeds' mean offset 1
    assert criteria["ds_ratio_longest6"].interval.estimate == pytest.approx(0.7 * 22.5 + 1.0)
    assert criteria["ds_diff_bench2drive"].interval.estimate == pytest.approx(21.0)
    assert all(c.interval.low > 0 for c in criteria.values() if c.name.startswith("ds_"))
    labels = [r["label"] for r in finding.rows if r["suite"] == "longest6"]
    assert labels == ["IL", "CLEAR", "expert"]  # IL first, the expert ceiling last
    row = next(r for r in finding.rows if r["label"] == "CLEAR" and r["suite"] == "longest6")
    assert row["training_seeds"] == [0, 1, 2] and row["routes"] == 4 and row["evaluation_seeds"] == 2
    assert row["samples"] == 100 and row["ds_ci_low"] < row["ds_mean"] < row["ds_ci_high"]
    assert row["ds_per_seed"] == pytest.approx({"0": 49.5, "1": 50.5, "2": 51.5})
    assert row["ds_iqm_ci"][0] <= row["ds_iqm"] <= row["ds_iqm_ci"][1]
    il_row = next(r for r in finding.rows if r["label"] == "IL" and r["suite"] == "longest6")
    assert il_row["training_seeds"] == [] and il_row["ds_per_seed"] == {} and il_row["ds_std"] is None
    ds = next(d for d in finding.differences if d["suite"] == "longest6" and d["metric"] == "driving_score")
    assert (
        ds["probability_of_improvement"] == 1.0 and ds["arm_training_seeds"] == 3 and ds["baseline_training_seeds"] == 1
    )
    assert finding.notes["expert_is_ceiling"] == {"longest6": True, "bench2drive": True}


def test_clear_below_il_fails_the_first_finding():
    worse = [{s: [v - 5.0 - k for v in IL[s]] for s in SUITES} for k in range(3)]
    finding = clear_vs_il(("CLEAR", _arm("100M", worse)), _ref("IL", IL), None, SUITES)
    assert finding.verdict == vd.FAILS
    assert _states(finding)["ds_diff_longest6"] == vd.FAILS and _states(finding)["ds_diff_bench2drive"] == vd.FAILS


def test_ahead_on_one_route_only_is_inconclusive_not_a_pass():
    # Ahead by 1.75x on average, but from one route only: resampled routes often miss it, so the interval
    # of the difference covers zero.
    clear = [{"longest6": [70.0, 0.0, 0.0, 0.0], "bench2drive": [v + 20.0 for v in IL["bench2drive"]]}] * 3
    runs = [ArmRun("100M", s, _episodes("100M", ds), {"samples": 100}) for s, ds in enumerate(clear)]
    il = _ref("IL", {"longest6": [10.0] * 4, "bench2drive": IL["bench2drive"]})
    finding = clear_vs_il(("CLEAR", runs), il, None, SUITES)
    states = _states(finding)
    assert finding.verdict == vd.INCONCLUSIVE
    assert states["ds_diff_longest6"] == vd.INCONCLUSIVE and states["ds_diff_bench2drive"] == vd.HOLDS
    assert any(r.startswith("ds_diff_longest6: inconclusive, interval [") and "covers 0" in r for r in finding.reasons)


def test_sr_zero_against_zero_is_not_informative_and_not_counted():
    ahead = [{"longest6": [v + 20.0 for v in IL["longest6"]], "bench2drive": [v + 20.0 for v in IL["bench2drive"]]}]
    finding = clear_vs_il(("CLEAR", _arm("100M", ahead * 3)), _ref("IL", IL), None, SUITES)
    sr = next(c for c in finding.criteria if c.name == "sr_not_lower_longest6")
    # Every longest6 DS is below 50, so no episode succeeds for either row: no SR difference could show.
    assert sr.state == vd.NOT_INFORMATIVE and "every run scored 0" in sr.reason
    assert _states(finding)["ds_ratio_longest6"] == vd.HOLDS and finding.verdict == vd.HOLDS


def test_a_finding_that_cannot_be_judged_is_inconclusive_and_says_why():
    il_longest6_only = _ref("IL", {"longest6": IL["longest6"]})  # bench2drive never evaluated for IL
    finding = clear_vs_il(("CLEAR", _arm("100M", _clear(0.0))), il_longest6_only, None, SUITES)
    missing = {c.name: c for c in finding.criteria if c.interval is None}
    assert finding.verdict == vd.INCONCLUSIVE
    assert set(missing) == {"ds_diff_bench2drive", "sr_not_lower_bench2drive"}
    assert all(c.reason.startswith("cannot be judged") for c in missing.values())
    nan_il = ArmRun("IL", 0, tuple(_with_ds(r, math.nan) for r in _ref("IL", IL).results))
    judged = clear_vs_il(("CLEAR", _arm("100M", _clear(0.0))), nan_il, None, SUITES)
    assert judged.verdict == vd.INCONCLUSIVE and _states(judged)["ds_ratio_longest6"] == vd.INCONCLUSIVE
    assert next(c for c in judged.criteria if c.name == "ds_ratio_longest6").interval is None


def _with_ds(result: EpisodeResult, value: float) -> EpisodeResult:
    return EpisodeResult(
        result.suite,
        result.route_id,
        result.ability,
        result.seed,
        result.policy,
        {**result.metrics, "driving_score": value},
    )


@pytest.mark.parametrize(
    "waypoint_ds, control_ds, state",
    [
        ([40.0, 50.0, 45.0, 35.0], [30.0, 45.0, 40.0, 32.0], vd.HOLDS),  # ahead on every route
        ([30.0, 45.0, 40.0, 32.0], [40.0, 50.0, 45.0, 35.0], vd.FAILS),
        ([40.0, 45.0, 44.0, 36.0], [35.0, 50.0, 40.0, 40.0], vd.INCONCLUSIVE),  # +5 -5 +4 -4: a tie
    ],
)
def test_action_space_is_judged_on_the_interval_of_waypoint_minus_control(waypoint_ds, control_ds, state):
    waypoint = _arm("100M", [{"longest6": waypoint_ds, "bench2drive": [50.0] * 4}] * 3)
    control = _arm("control", [{"longest6": control_ds, "bench2drive": [55.0] * 4}] * 3)
    finding = action_space(("waypoint", waypoint), ("control", control), _ref("expert", EXPERT), SUITES)
    assert finding.verdict == state and [c.name for c in finding.criteria] == ["ds_diff_longest6"]
    expected = np.mean(waypoint_ds) - np.mean(control_ds)
    assert finding.criteria[0].interval.estimate == pytest.approx(expected)
    beside = finding.notes["ds_diff_bench2drive"]  # reported, not judged
    assert beside["state"] == vd.FAILS and beside["interval"][0] == pytest.approx(-5.0)


def _ladder(means: list[float], samples: list[int]) -> list[tuple[str, list[ArmRun]]]:
    names = ["10M", "40M", "100M"]
    return [
        (name, _arm(name, [{"longest6": [m, m + 10.0], "bench2drive": [m + 5.0, m]}] * 3, samples=n))
        for name, m, n in zip(names, means, samples, strict=True)
    ]


def test_scaling_needs_every_step_of_the_one_four_ten_ladder_above_zero():
    il, expert = _ref("IL", IL), _ref("expert", EXPERT)
    good = scaling(_ladder([20.0, 30.0, 40.0], [1024, 4096, 10240]), il, expert, SUITES)
    assert good.verdict == vd.HOLDS
    assert [c.name for c in good.criteria] == ["ds_step_10M_to_40M_longest6", "ds_step_40M_to_100M_longest6"]
    assert good.notes["ds_step_40M_to_100M_bench2drive"]["state"] == vd.HOLDS  # beside, not counted
    assert [p["samples"] for p in good.notes["points"]] == [1024, 4096, 10240]
    assert [r["label"] for r in good.rows if r["suite"] == "longest6"] == ["IL", "10M", "40M", "100M", "expert"]
    flat = scaling(_ladder([20.0, 30.0, 30.0], [1024, 4096, 10240]), il, expert, SUITES)  # a tie is no increase
    assert flat.verdict == vd.INCONCLUSIVE and _states(flat)["ds_step_40M_to_100M_longest6"] == vd.INCONCLUSIVE
    down = scaling(_ladder([20.0, 30.0, 25.0], [1024, 4096, 10240]), il, expert, SUITES)
    assert down.verdict == vd.FAILS
    # A tiny ablation.scale rounds every budget up to one batch: the 1 : 4 : 10 ladder is lost, and said so.
    rounded = scaling(_ladder([20.0, 30.0, 40.0], [256, 512, 1024]), il, expert, SUITES)
    assert rounded.verdict == vd.INCONCLUSIVE and rounded.notes["budget_ratios"] == [1.0, 2.0, 4.0]
    assert all("not in the ratio 1 : 4 : 10" in c.reason for c in rounded.criteria)


def test_record_is_strict_json_with_a_verdict_per_finding_and_the_markdown_renders_it():
    findings = [
        clear_vs_il(("CLEAR", _arm("100M", _clear(0.0))), _ref("IL", IL), _ref("expert", EXPERT), SUITES),
        scaling(_ladder([20.0, 30.0, 30.0], [1024, 4096, 10240]), _ref("IL", IL), None, SUITES),
    ]
    provenance = {
        "command": "python pipelines/ablate.py reproduce ablation.seeds=1",
        "commit": "abc123-dirty",
        "wall_time_s": 12.5,
        "training_seeds": [0],
        "evaluate": {"suites": list(SUITES), "route_limit": 4, "seeds": 2, "seed": 0, "protocol": "leaderboard"},
        "protocol_checks": protocol_checks(1, SUITES, 2, 4),
        "pretrain": {"epochs": 8},
    }
    record = reproduction_record(findings, provenance)
    text = json.dumps(record, allow_nan=False)  # NaN would have been written as null
    assert json.loads(text)["verdicts"] == {"clear_vs_il": "holds", "scaling": "inconclusive"}
    criterion = record["findings"]["clear_vs_il"]["criteria"]["ds_ratio_longest6"]
    assert criterion["state"] == "holds" and criterion["ci"][0] > 0
    checks = record["protocol_checks"]
    assert not checks["training_seeds_per_arm"]["passed"] and checks["evaluation_seeds_per_route"]["passed"]
    assert not checks["full_suites"]["passed"]
    markdown = reproduction_markdown(record)
    assert "Regenerate: `python pipelines/ablate.py reproduce ablation.seeds=1`" in markdown
    assert "## 1. CLEAR vs IL only: **holds**" in markdown
    assert "## 2. Effect of scaling: 10M / 40M / 100M: **inconclusive**" in markdown
    assert "**protocol not met**: training_seeds_per_arm = 1, needs >= 5" in markdown
    assert "**protocol not met**: full_suites = route_limit 4, needs every route (route_limit null)" in markdown
    assert (
        "| ds_step_40M_to_100M_longest6 | 100M - 40M DS on longest6 > 0 | 0.00 | [0.0, 0.0] | inconclusive |"
        in markdown
    )
    assert "pretrain.epochs=8" in markdown
