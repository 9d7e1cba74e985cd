"""What the main job says about itself (clear/eval/main_job.py): the verdict line under its table, and the
README's quoted tables, which must be the committed record of the run they quote (results/main_job.json)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clear.eval.main_job import headline_metrics, main_job_record, readme_tables, verdict_lines

ROOT = Path(__file__).resolve().parents[1]


def _difference(suite: str, mean: float, low: float, high: float, policy: str = "CLEAR") -> dict:
    return {
        "suite": suite,
        "policy": policy,
        "baseline": "IL",
        "metric": "driving_score",
        "difference": mean,
        "ci_low": low,
        "ci_high": high,
        "confidence": 0.95,
        "routes": 10,
    }


@pytest.mark.parametrize(
    "low, high, reading",
    [
        (1.0, 9.0, "CLEAR beat IL (holds)"),
        (-9.0, -1.0, "CLEAR fell below IL (fails)"),
        (-9.95, 1.39, "inconclusive: no difference shown between CLEAR and IL (inconclusive)"),
    ],
)
def test_the_line_under_the_table_reads_the_interval_in_three_states(low, high, reading):
    lines = verdict_lines([_difference("longest6", (low + high) / 2, low, high)], 8192.0)  # MLflow's float
    assert lines[0].startswith("longest6: CLEAR - IL DS ") and lines[0].endswith(f": {reading}.")
    assert f"[{low:.2f}, {high:.2f}] over 10 routes, one training seed at 8,192 samples" in lines[0]
    assert "results/reproduction.md" in lines[-1] and len(lines) == 2


def test_only_clear_minus_il_in_ds_is_read():
    others = [
        _difference("longest6", 1.0, 0.5, 2.0, policy="expert"),
        {**_difference("x", 1, 0.5, 2), "metric": "success_rate"},
    ]
    assert verdict_lines(others, 8192) == []


def test_the_readme_quotes_the_committed_main_job_record():
    record_file = ROOT / "results" / "main_job.json"
    record = json.loads(record_file.read_text())
    assert record["command"] and record["commit"] and record["finetune_samples"] > 0
    readme = (ROOT / "README.md").read_text()
    assert readme_tables(record) in readme, (
        "README.md's main-job tables differ from results/main_job.json: regenerate them with "
        "`python scripts/record_main_job.py` after `make run` and paste what it prints"
    )
    assert f"`{record['commit'][:7]}" in readme  # the README names the commit it quotes


def test_a_record_is_made_of_the_pipeline_and_evaluate_summaries():
    table = {"driving_score": 5.0, "driving_score_ci": [1.0, 9.0], "success_rate": 0.0, "route_completion": 80.0}
    table |= {"routes": 10, "episodes": 20, "infractions": {"x": 1.0}}
    evaluate = {"closed_loop": {"IL": {"longest6": table}, "CLEAR": {"longest6": table}}}
    evaluate["differences"] = [_difference("longest6", 0.0, -2.0, 2.0)]
    pipeline = {"stages": {"finetune": {"metrics": {"samples": 8192}}}}
    record = main_job_record(pipeline, evaluate, "make run", "abc1234")
    assert record["closed_loop"]["IL"]["longest6"] == {k: v for k, v in table.items() if k != "infractions"}
    text = readme_tables(record)
    assert text.startswith("| longest6 | DS | DS 95% CI | SR (%) | RC (%) |\n|---|---|---|---|---|\n| IL | 5.00 |")
    assert "- longest6: CLEAR - IL DS +0.00" in text


def test_the_parent_runs_headline_metrics_have_stable_names_and_leave_undefined_numbers_out():
    table = {"driving_score": 5.0, "success_rate": float("nan"), "route_completion": 80.0}
    evaluate = {"closed_loop": {"IL": {"longest6": table}}, "differences": [_difference("longest6", 1.5, -2.0, 4.0)]}
    assert headline_metrics(evaluate) == {
        "longest6/IL/driving_score": 5.0,
        "longest6/IL/route_completion": 80.0,
        "longest6/CLEAR_minus_IL/driving_score": 1.5,
        "longest6/CLEAR_minus_IL/driving_score_ci_low": -2.0,
        "longest6/CLEAR_minus_IL/driving_score_ci_high": 4.0,
    }
