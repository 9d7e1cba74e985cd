"""The reproduction's findings, verdicts and record (clear/eval/reproduction*.py) on synthetic episodes: no stage runs.

Each case is built so one criterion decides it, and the test says which: a finding that holds, one whose
CI crosses zero, one that cannot be judged (a suite missing), a ladder out of order or out of ratio."""

from __future__ import annotations

import json
import math

import pytest

from clear.eval.ablation import ArmRun
from clear.eval.reproduction import action_space, clear_vs_il, criterion, scaling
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
                    "driving_score_lb20": ds,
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


def test_clear_vs_il_holds_when_every_criterion_passes():
    finding = clear_vs_il(("CLEAR", _arm("100M", _clear(0.0))), _ref("IL", IL), _ref("expert", EXPERT), SUITES)
    criteria = {c.name: c for c in finding.criteria}
    assert finding.holds and finding.reasons == []
    assert criteria["ds_ratio_longest6"].value == pytest.approx((22.5 * 2.2 + 1.0) / 22.5)  # seeds add 0, 1, 2
    assert criteria["ds_diff_bench2drive"].value == pytest.approx(21.0)
    assert criteria["ds_diff_ci_low_longest6"].value > 0 and criteria["ds_diff_ci_low_bench2drive"].value > 0
    assert set(criteria) == {
        "ds_ratio_longest6",
        "ds_diff_bench2drive",
        "sr_diff_longest6",
        "sr_diff_bench2drive",
        "ds_diff_ci_low_longest6",
        "ds_diff_ci_low_bench2drive",
    }
    labels = [r["label"] for r in finding.rows if r["suite"] == "longest6"]
    assert labels == ["IL", "CLEAR", "expert"]  # IL first, the expert ceiling last
    clear_row = next(r for r in finding.rows if r["label"] == "CLEAR" and r["suite"] == "longest6")
    assert clear_row["training_seeds"] == [0, 1, 2] and clear_row["samples"] == 100
    assert clear_row["ds_ci_low"] < clear_row["ds_mean"] < clear_row["ds_ci_high"]
    assert finding.notes["expert_is_ceiling"] == {"longest6": True, "bench2drive": True}


def test_clear_vs_il_does_not_hold_when_the_ci_of_the_difference_crosses_zero():
    # Ahead by 1.75x on average, but from one route only: resampled routes often miss it, so the CI's low end
    # is below zero and only that criterion fails.
    clear = [{"longest6": [70.0, 0.0, 0.0, 0.0], "bench2drive": [v + 20.0 for v in IL["bench2drive"]]}] * 3
    runs = [ArmRun("100M", s, _episodes("100M", ds), {"samples": 100}) for s, ds in enumerate(clear)]
    il = _ref("IL", {"longest6": [10.0] * 4, "bench2drive": IL["bench2drive"]})
    finding = clear_vs_il(("CLEAR", runs), il, None, SUITES)
    failed = [c.name for c in finding.criteria if not c.passed]
    assert not finding.holds and failed == ["ds_diff_ci_low_longest6"]
    ratio = next(c for c in finding.criteria if c.name == "ds_ratio_longest6")
    assert ratio.passed and ratio.value == pytest.approx(1.75)
    assert "needs > 0" in finding.reasons[0]


def test_a_ratio_below_one_and_a_half_fails_the_first_finding():
    slower = [{"longest6": [v * 1.2 for v in IL["longest6"]], "bench2drive": [v + 5 for v in IL["bench2drive"]]}] * 3
    finding = clear_vs_il(("CLEAR", _arm("100M", slower)), _ref("IL", IL), None, SUITES)
    assert not finding.holds and [c.name for c in finding.criteria if not c.passed] == ["ds_ratio_longest6"]


def test_a_failed_value_is_shown_with_the_digits_that_show_why():
    # The first real reproduction's ratio, 1.4998: at two decimals its reason read "1.50, needs >= 1.5".
    failed = criterion("ds_ratio_longest6", 1.4998039772581402, ">= 1.5", lambda v: v >= 1.5)
    assert not failed.passed and failed.reason == "1.4998, needs >= 1.5"


def test_a_finding_that_cannot_be_judged_does_not_hold_and_says_why():
    il_longest6_only = _ref("IL", {"longest6": IL["longest6"]})  # bench2drive never evaluated for IL
    finding = clear_vs_il(("CLEAR", _arm("100M", _clear(0.0))), il_longest6_only, None, SUITES)
    missing = {c.name: c for c in finding.criteria if not c.passed}
    assert not finding.holds
    assert set(missing) == {"ds_diff_bench2drive", "sr_diff_bench2drive", "ds_diff_ci_low_bench2drive"}
    assert all(c.value is None and c.reason.startswith("cannot be judged") for c in missing.values())
    nan_il = ArmRun("IL", 0, tuple(_with_ds(r, math.nan) for r in _ref("IL", IL).results))
    ratio = next(c for c in clear_vs_il(("CLEAR", _arm("100M", _clear(0.0))), nan_il, None, SUITES).criteria)
    assert ratio.name == "ds_ratio_longest6" and not ratio.passed and "not a finite number" in ratio.reason


def _with_ds(result: EpisodeResult, value: float) -> EpisodeResult:
    return EpisodeResult(
        result.suite,
        result.route_id,
        result.ability,
        result.seed,
        result.policy,
        {**result.metrics, "driving_score": value},
    )


def test_action_space_holds_on_a_positive_mean_and_states_whether_its_ci_excludes_zero():
    waypoint = _arm("100M", [{"longest6": [40.0, 50.0, 45.0, 35.0], "bench2drive": [50.0] * 4}] * 3)
    control = _arm("control", [{"longest6": [30.0, 45.0, 40.0, 36.0], "bench2drive": [55.0] * 4}] * 3)
    finding = action_space(("waypoint", waypoint), ("control", control), _ref("expert", EXPERT), SUITES)
    assert finding.holds and [c.name for c in finding.criteria] == ["ds_diff_longest6"]
    assert finding.criteria[0].value == pytest.approx(4.75)  # route differences 10, 5, 5, -1
    note = finding.notes["ds_diff_longest6"]
    assert note["ci"][0] <= 4.75 <= note["ci"][1] and note["ci_excludes_zero"] == (note["ci"][0] > 0)
    assert finding.notes["ds_diff_bench2drive"]["difference"] == pytest.approx(-5.0)  # reported, not judged
    reverse = action_space(("waypoint", control), ("control", waypoint), None, SUITES)
    assert not reverse.holds and reverse.criteria[0].value == pytest.approx(-4.75)


def _ladder(means: list[float], samples: list[int]) -> list[tuple[str, list[ArmRun]]]:
    names = ["10M", "40M", "100M"]
    return [
        (name, _arm(name, [{"longest6": [m, m + 10.0], "bench2drive": [m + 5.0, m]}] * 3, samples=n))
        for name, m, n in zip(names, means, samples, strict=True)
    ]


def test_scaling_holds_only_for_strictly_increasing_ds_at_one_four_ten():
    il, expert = _ref("IL", IL), _ref("expert", EXPERT)
    good = scaling(_ladder([20.0, 30.0, 40.0], [1024, 4096, 10240]), il, expert, SUITES)
    assert good.holds and good.notes["ds_increasing_bench2drive"]["passed"]
    assert [p["samples"] for p in good.notes["points"]] == [1024, 4096, 10240]
    assert [r["label"] for r in good.rows if r["suite"] == "longest6"] == ["IL", "10M", "40M", "100M", "expert"]
    flat = scaling(_ladder([20.0, 30.0, 30.0], [1024, 4096, 10240]), il, expert, SUITES)  # a tie is not an increase
    assert not flat.holds and [c.name for c in flat.criteria if not c.passed] == ["ds_increasing_longest6"]
    # A tiny ablation.scale rounds every budget up to one batch: the 1 : 4 : 10 ladder is lost, and said so.
    rounded = scaling(_ladder([20.0, 30.0, 40.0], [256, 512, 1024]), il, expert, SUITES)
    assert not rounded.holds and [c.name for c in rounded.criteria if not c.passed] == ["budget_ratio"]
    assert rounded.criteria[0].value == [1.0, 2.0, 4.0]


def test_record_is_strict_json_with_holds_per_finding_and_the_markdown_renders_it():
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
        "protocol_checks": protocol_checks(1, SUITES),
        "pretrain": {"epochs": 8},
    }
    record = reproduction_record(findings, provenance)
    text = json.dumps(record, allow_nan=False)  # NaN (the references' seed std) was written as null
    assert json.loads(text)["findings"]["clear_vs_il"]["holds"] is True
    assert record["findings"]["scaling"]["holds"] is False and record["all_hold"] is False
    assert record["findings"]["clear_vs_il"]["criteria"]["ds_ratio_longest6"]["passed"] is True
    assert record["protocol_checks"]["training_seeds_per_arm"]["passed"] is False
    markdown = reproduction_markdown(record)
    assert "Regenerate: `python pipelines/ablate.py reproduce ablation.seeds=1`" in markdown
    assert "## 1. CLEAR vs IL only: **holds**" in markdown
    assert "## 2. Effect of scaling: 10M / 40M / 100M: **does not hold**" in markdown
    assert "**protocol not met**: training_seeds_per_arm = 1, needs >= 3" in markdown
    assert "| ds_increasing_longest6 | 25.00, 35.00, 35.00 | strictly increasing with budget | FAIL |" in markdown
    assert "pretrain.epochs=8" in markdown
