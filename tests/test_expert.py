"""The privileged expert is the IL data source, so it must drive well: measured over whole suites.

Routes are driven as evaluation drives them: through the episode runner (in-process envs, leaderboard
protocol), aggregated by the one aggregation.
"""

from clear.envs import DriveEnvFactory, make_env_config
from clear.envs.routes import suite_route_ids
from clear.eval.aggregate import summarize
from clear.eval.policies import ExpertPolicy
from clear.rollout.episode_runner import EpisodeJob, run_in_process


def drive_expert(suite, route_ids=None, seed=0):
    """(summary, results) of the expert on ``route_ids`` of ``suite`` (all: None), route r reset with seed + r."""
    ids = suite_route_ids(suite) if route_ids is None else route_ids
    jobs = [EpisodeJob(suite, route_id, seed + route_id) for route_id in ids]
    env = DriveEnvFactory(make_env_config(suite=suite, protocol="leaderboard"))
    results = run_in_process(env, ExpertPolicy(), jobs, policy_name="expert")
    return summarize(results), results


def test_expert_meets_the_bench2drive_bar_on_every_route():
    summary, results = drive_expert("bench2drive", seed=0)
    assert summary["routes"] == 50 and len(results) == 50
    assert summary["driving_score"] >= 85.0, summary
    assert summary["success_rate"] >= 70.0, summary
    # Every ability is exercised and driven competently, not just the easy ones.
    assert set(summary["abilities"]) == {"merging", "overtaking", "emergency_brake", "give_way", "traffic_sign"}
    for ability, scores in summary["abilities"].items():
        assert scores["driving_score"] >= 70.0, (ability, scores)


def test_expert_drives_longest6_routes():
    summary, _ = drive_expert("longest6", route_ids=[0, 1, 2, 3], seed=0)
    assert summary["route_completion"] >= 80.0, summary
