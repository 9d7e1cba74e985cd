"""The privileged expert is the IL data source, so it must drive well: measured over whole suites."""

from clear.envs.suite_eval import evaluate_suite


def test_expert_meets_the_bench2drive_bar_on_every_route():
    summary, results = evaluate_suite("bench2drive", seed=0)
    assert summary["routes"] == 50 and len(results) == 50
    assert summary["driving_score"] >= 85.0, summary
    assert summary["success_rate"] >= 70.0, summary
    # Every ability is exercised and driven competently, not just the easy ones.
    assert set(summary["abilities"]) == {"merging", "overtaking", "emergency_brake", "give_way", "traffic_sign"}
    for ability, scores in summary["abilities"].items():
        assert scores["driving_score"] >= 70.0, (ability, scores)


def test_expert_drives_longest6_routes():
    summary, _ = evaluate_suite("longest6", route_ids=[0, 1, 2, 3], seed=0)
    assert summary["route_completion"] >= 80.0, summary
