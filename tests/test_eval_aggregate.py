"""The one aggregation of episode results (clear.eval), on hand-built results with numbers worked by hand."""

import math

import numpy as np
import pytest

from clear.eval import (
    EpisodeResult,
    bootstrap_ci,
    paired_difference,
    read_csv,
    route_means,
    seed_spread,
    summarize,
    write_csv,
)


def episode(
    route_id: int,
    seed: int | None = 0,
    ds: float = 100.0,
    success: bool = True,
    collisions: int = 0,
    distance: float = 1000.0,
    ability: str | None = None,
    policy: str = "il",
    **metrics,
) -> EpisodeResult:
    values = {
        "driving_score": ds,
        "driving_score_extended": ds,
        "success": success,
        "route_completion": 100.0,
        "efficiency": 90.0,
        "comfort": 80.0,
        "distance": distance,
        "infractions": {"collision_vehicle": collisions, "collision_layout": 0},
    }
    values.update(metrics)
    return EpisodeResult("longest6", route_id, ability, seed, policy, values)


def test_a_routes_seeds_are_averaged_before_routes_are():
    results = [
        episode(0, seed=0, ds=80.0, success=True),
        episode(0, seed=1, ds=60.0, success=False),
        episode(1, seed=0, ds=40.0, success=True),
    ]
    summary = summarize(results)
    assert summary["routes"] == 2 and summary["episodes"] == 3
    assert summary["driving_score"] == pytest.approx((70.0 + 40.0) / 2)  # 55, not the episode mean 60
    assert summary["success_rate"] == pytest.approx(100.0 * (0.5 + 1.0) / 2)  # 75, not 66.7
    assert summary["comfort"] == pytest.approx(80.0)
    route0 = route_means(results)[0]
    assert route0.key == ("longest6", 0) and route0.episodes == 2 and route0.metrics["driving_score"] == 70.0


def test_infractions_total_and_per_km():
    results = [
        episode(0, seed=0, collisions=1, distance=1000.0),
        episode(0, seed=1, collisions=3, distance=3000.0),  # route 0: 2 collisions over 2 km per pass
        episode(1, seed=0, collisions=0, distance=500.0),
    ]
    summary = summarize(results)
    assert summary["infractions"] == {"collision_layout": 0.0, "collision_vehicle": 2.0}
    assert summary["distance_km"] == pytest.approx(2.5)
    assert summary["infractions_per_km"]["collision_vehicle"] == pytest.approx(2.0 / 2.5)
    assert summary["infractions_per_km"]["collision_layout"] == 0.0
    # One seed per route: the plain totals, and the rate is all collisions / all kilometres.
    once = summarize([episode(0, collisions=1, distance=1500.0), episode(1, collisions=2, distance=500.0)])
    assert once["infractions"]["collision_vehicle"] == 3.0
    assert once["infractions_per_km"]["collision_vehicle"] == pytest.approx(3.0 / 2.0)
    # A suite driven nowhere has no rate rather than a rate of zero.
    assert math.isnan(summarize([episode(0, collisions=1, distance=0.0)])["infractions_per_km"]["collision_vehicle"])


def test_per_ability_tables_and_the_ability_pass():
    results = [
        episode(0, ds=100.0, ability="merging", ability_success=True),
        episode(1, ds=50.0, success=False, ability="merging", ability_success=False),
        episode(2, ds=20.0, success=False, ability="traffic_sign", ability_success=True),
    ]
    summary = summarize(results)
    assert summary["ability_success_rate"] == pytest.approx(100.0 * 2 / 3)
    assert set(summary["abilities"]) == {"merging", "traffic_sign"}
    merging = summary["abilities"]["merging"]
    assert merging["routes"] == 2 and merging["driving_score"] == pytest.approx(75.0)
    assert merging["success_rate"] == 50.0 and merging["ability_success_rate"] == 50.0
    assert summary["abilities"]["traffic_sign"]["ability_success_rate"] == 100.0
    # An episode without Bench2Drive's ability pass (a pool episode): the number is left out, not guessed.
    partial = summarize([*results, episode(3, ability="merging")])
    assert "ability_success_rate" not in partial and "ability_success_rate" not in partial["abilities"]["merging"]
    assert "abilities" not in summarize([episode(0)])


def test_flat_metric_rows_aggregate_into_the_table_keys():
    rows = [
        {**episode(0, ability="merging", ability_success=True).metrics, "route_id": 0, "ability": "merging"},
        {**episode(1, ds=40.0, ability="give_way").metrics, "route_id": 1, "ability": "give_way", "seed": 3},
    ]
    rows[1]["ability_success"] = False
    table = summarize(EpisodeResult.from_metrics(row, suite="bench2drive") for row in rows)
    for key in (
        "routes",
        "driving_score",
        "success_rate",
        "driving_score_extended",
        "route_completion",
        "efficiency",
        "comfort",
        "infractions",
        "ability_success_rate",
        "abilities",
    ):
        assert key in table, key
    assert table["routes"] == 2 and table["driving_score"] == pytest.approx(70.0)
    # The same table as of the results built directly: the row's identity keys become the result's.
    direct = [
        episode(0, ability="merging", ability_success=True),
        episode(1, seed=3, ds=40.0, ability="give_way", ability_success=False),
    ]
    assert table == summarize(direct)
    assert EpisodeResult.from_metrics(rows[1], suite="bench2drive").seed == 3
    assert "route_id" not in EpisodeResult.from_metrics(rows[0]).metrics


def test_results_that_are_not_one_table_are_refused():
    with pytest.raises(ValueError, match="no episode results"):
        summarize([])
    with pytest.raises(ValueError, match=r"route longest6/0 has several results for seed\(s\) \[1\]"):
        summarize([episode(0, seed=1), episode(0, seed=1)])
    with pytest.raises(ValueError, match=r"several policies.*\['clear', 'il'\]"):
        summarize([episode(0), episode(1, policy="clear")])
    no_distance = {k: v for k, v in episode(2).metrics.items() if k != "distance"}
    with pytest.raises(KeyError, match="longest6/2 seed 0: no episode metric 'distance'"):
        summarize([EpisodeResult("longest6", 2, None, 0, "il", no_distance)])
    summarize([episode(0, seed=None), episode(0, seed=None)])  # autoreset episodes carry no seed to compare


def test_bootstrap_ci_of_a_constant_is_a_point():
    low, high = bootstrap_ci([42.5] * 7)
    assert low == high and low == pytest.approx(42.5)


def test_bootstrap_ci_of_two_values_by_hand():
    # Resampled means of [0, 1] are 0, 0.5, 1 with probability 1/4, 1/2, 1/4: the 2.5 % and 97.5 %
    # quantiles sit inside the outer masses, so the 95 % interval is exactly [0, 1].
    assert bootstrap_ci([0.0, 1.0]) == (0.0, 1.0)
    # At 40 % confidence (quantiles 0.3 and 0.7) both fall in the middle mass.
    assert bootstrap_ci([0.0, 1.0], confidence=0.4) == (0.5, 0.5)
    # [0, 0, 1]: the mean is k / 3 with k ~ Binomial(3, 1/3); P(k <= 2) = 26/27 = 0.963 lies between the
    # 90 % interval's upper quantile 0.95 and the 95 % one's 0.975, so only 95 % reaches k = 3.
    assert bootstrap_ci([0.0, 0.0, 1.0]) == (0.0, 1.0)
    low, high = bootstrap_ci([0.0, 0.0, 1.0], confidence=0.9)
    assert low == 0.0 and high == pytest.approx(2.0 / 3.0)


def test_bootstrap_ci_contains_the_mean_and_shrinks_with_more_routes():
    few, many = [0.0, 100.0] * 5, [0.0, 100.0] * 50
    low_few, high_few = bootstrap_ci(few)
    low_many, high_many = bootstrap_ci(many)
    assert low_few < 50.0 < high_few and low_many < 50.0 < high_many
    # The normal approximation: width = 2 x 1.96 x sigma / sqrt(n), sigma = 50 -> 62.0 and 19.6.
    assert high_few - low_few == pytest.approx(2 * 1.96 * 50 / math.sqrt(10), rel=0.2)
    assert high_many - low_many == pytest.approx(2 * 1.96 * 50 / math.sqrt(100), rel=0.2)
    assert high_many - low_many < 0.5 * (high_few - low_few)


def test_bootstrap_is_deterministic_under_a_fixed_seed():
    values = np.random.default_rng(3).normal(60.0, 20.0, size=25)
    assert bootstrap_ci(values, rng=7) == bootstrap_ci(values, rng=7)
    assert bootstrap_ci(values, rng=7) == bootstrap_ci(values, rng=np.random.default_rng(7))
    assert bootstrap_ci(values, rng=7) != bootstrap_ci(values, rng=8)
    a = [episode(r, ds=float(v)) for r, v in enumerate(values)]
    b = [episode(r, ds=float(v) + 5.0 * (r % 3)) for r, v in enumerate(values)]
    assert paired_difference(a, b, rng=11) == paired_difference(a, b, rng=11)
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci(values, confidence=95)
    with pytest.raises(ValueError, match="at least one value"):
        bootstrap_ci([])


def test_paired_difference_of_identical_sets_is_zero():
    results = [episode(r, seed=s, ds=10.0 * r + s) for r in range(6) for s in range(2)]
    diff = paired_difference(results, list(results))
    assert diff.mean == 0.0 and (diff.low, diff.high) == (0.0, 0.0)
    assert diff.routes == 6 and diff.metric == "driving_score" and diff.confidence == 0.95


def test_paired_difference_of_a_shifted_set_is_the_shift():
    a = [episode(r, seed=s, ds=10.0 * r + s) for r in range(6) for s in range(2)]
    b = [episode(r, seed=s, ds=10.0 * r + s + 5.0, policy="clear") for r in range(6) for s in range(2)]
    diff = paired_difference(a, b)
    assert diff.mean == pytest.approx(5.0)
    assert diff.low == pytest.approx(5.0) and diff.high == pytest.approx(5.0)  # pairing removes route spread
    assert paired_difference(b, a).mean == pytest.approx(-5.0)  # B - A, not |B - A|


def test_paired_difference_averages_each_routes_seeds_first():
    # A: route 0 at 80 and 60 (mean 70), route 1 at 40. B: 90 and 50, one seed each. Differences 20, 10;
    # the resampled mean differences are 10, 15, 20 w.p. 1/4, 1/2, 1/4, so the 95 % interval is [10, 20].
    a = [episode(0, seed=0, ds=80.0), episode(0, seed=1, ds=60.0), episode(1, ds=40.0)]
    b = [episode(0, ds=90.0, policy="clear"), episode(1, ds=50.0, policy="clear")]
    diff = paired_difference(a, b)
    assert diff.mean == pytest.approx(15.0) and (diff.low, diff.high) == (10.0, 20.0)
    success = paired_difference(a, b, metric="success_rate")  # the table's percent, not a 0..1 share
    assert success.mean == 0.0
    with pytest.raises(ValueError, match="unknown table metric 'ds'"):
        paired_difference(a, b, metric="ds")


def test_paired_difference_names_the_routes_the_sets_do_not_share():
    a = [episode(r) for r in (0, 1, 2)]
    b = [episode(r, policy="clear") for r in (1, 2, 3)]
    with pytest.raises(ValueError, match=r"only in A \[longest6/0\], only in B \[longest6/3\]"):
        paired_difference(a, b)
    assert paired_difference(a, b, common_routes_only=True).routes == 2
    with pytest.raises(ValueError, match=r"only in A \[longest6/0\], only in B \[longest6/5\] \(no route in common"):
        paired_difference([episode(0)], [episode(5)], common_routes_only=True)


def test_seed_spread():
    spread = seed_spread([1.0, 2.0, 3.0, 4.0])
    assert spread.mean == 2.5 and spread.min == 1.0 and spread.max == 4.0 and spread.seeds == 4
    assert spread.std == pytest.approx(math.sqrt(5.0 / 3.0))  # sample std: sum of squares 5 over n - 1 = 3
    assert math.isnan(seed_spread([7.0]).std)
    with pytest.raises(ValueError, match="at least one"):
        seed_spread([])


def test_episode_results_round_trip_as_json_records_and_csv_rows(tmp_path):
    results = [
        episode(
            0,
            seed=4,
            ability="traffic_sign",
            ability_success=False,
            termination="timeout",
            protocol="leaderboard",
            min_speed_segments=[93.39, 19.75],
            note="true",  # a string that reads as JSON must stay a string
        ),
        EpisodeResult("bench2drive", 7, None, None, "expert", {"driving_score": 12.5, "success": False}),
    ]
    for result in results:
        assert EpisodeResult.from_dict(result.to_dict()) == result
        assert EpisodeResult.from_row(result.to_row()) == result
    row = results[0].to_row()
    assert row["infractions.collision_vehicle"] == "0" and row["termination"] == "timeout"
    assert read_csv(write_csv(tmp_path / "episodes.csv", results)) == results
    with pytest.raises(ValueError, match="needs its route_id"):
        EpisodeResult.from_metrics({"driving_score": 1.0})
