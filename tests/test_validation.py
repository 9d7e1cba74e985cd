"""Evaluation during finetuning: the validation mini-suite's schedule, jobs, numbers and bad config."""

import pytest

from clear.config import ConfigError
from clear.eval.validation import ValidationConfig, validation_metrics


def test_due_once_per_period_crossed():
    cfg = ValidationConfig(every_samples=100)
    assert not cfg.due(0, 64) and cfg.due(64, 128) and not cfg.due(128, 192) and cfg.due(192, 256)
    assert cfg.due(0, 300)  # one drive even when an update crosses several periods
    assert not ValidationConfig(every_samples=0).due(0, 10_000)  # 0: off


def test_jobs_are_the_same_fixed_validation_episodes():
    cfg = ValidationConfig(routes=3, first_route=2, seeds=2)
    jobs = cfg.jobs()
    assert [(j.suite, j.route_id) for j in jobs] == [("validation", r) for r in (2, 3, 4)] * 2
    assert len({j.seed for j in jobs}) == 6 and jobs == ValidationConfig(routes=3, first_route=2, seeds=2).jobs()


@pytest.mark.parametrize(
    ("field", "value", "key"),
    [
        ("every_samples", -1, "config key 'every_samples': must be >= 0, got -1"),
        ("routes", 0, "config key 'routes': must be >= 1, got 0"),
        ("first_route", -1, "config key 'first_route': must be >= 0, got -1"),
        ("first_route", 999, "config key 'first_route': .* got 999"),
    ],
)
def test_bad_validation_config_names_the_key(field, value, key):
    with pytest.raises(ConfigError, match=key):
        ValidationConfig(**{field: value}).validate()


def test_metrics_carry_the_table_numbers_and_why_episodes_ended():
    summary = {
        "driving_score": 40.0,
        "success_rate": 50.0,
        "route_completion": 80.0,
        "infractions_per_km": {"collision_vehicle": 1.5},
    }
    episodes = [{"termination": "route_completed"}, {"termination": "timeout"}]
    metrics = validation_metrics(summary, episodes)
    assert metrics["val/driving_score"] == 40.0 and metrics["val/infractions_per_km/collision_vehicle"] == 1.5
    assert metrics["val/ended/route_completed"] == 0.5 and metrics["val/ended/timeout"] == 0.5
    assert metrics["val/ended/route_deviation"] == 0.0


def test_a_family_mini_suite_holds_only_that_generators_routes():
    from clear.envs.routes import make_route, route_family

    long_routes = ValidationConfig(routes=5, family="longest6")
    ids = long_routes.route_ids()
    assert len(ids) == 5 and ids == sorted(ids)
    assert all(route_family("validation", i) == "longest6" and make_route("validation", i).ability is None for i in ids)
    skipped = [i for i in range(ids[-1]) if i not in ids]
    assert skipped and all(make_route("validation", i).ability is not None for i in skipped)  # the mixture's others
    assert [job.route_id for job in long_routes.jobs()] == ids
    assert ValidationConfig(routes=3).route_ids() == [0, 1, 2]  # no family: the first routes, as before
    with pytest.raises(ConfigError, match="'family'"):
        ValidationConfig(family="highway").validate()
