"""The verdict statistics: the crossed two-level bootstrap, rliable's aggregates, variance components and
the tri-state verdicts (clear/eval/two_level.py, clear/eval/verdict.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from clear.eval import two_level as tl
from clear.eval import verdict as vd


def _matrix(values, evaluation_seeds: int = 1) -> tl.ScoreMatrix:
    values = np.asarray(values, dtype=float)
    return tl.ScoreMatrix(tuple(range(values.shape[0])), tuple(range(values.shape[1])), values, evaluation_seeds)


def test_a_score_matrix_needs_every_seed_on_every_route_with_as_many_episodes():
    cells = {(0, 1): [10.0, 20.0], (0, 2): [30.0, 30.0], (1, 1): [0.0, 4.0], (1, 2): [8.0, 8.0]}
    matrix = tl.score_matrix(cells)
    assert matrix.seeds == (0, 1) and matrix.routes == (1, 2) and matrix.evaluation_seeds == 2
    assert matrix.values.tolist() == [[15.0, 30.0], [2.0, 8.0]]
    with pytest.raises(ValueError, match="training seed 1 did not drive route 2"):
        tl.score_matrix({k: v for k, v in cells.items() if k != (1, 2)})
    with pytest.raises(ValueError, match=r"fewer evaluation episodes than the others: \{\(1, 2\): 1\}"):
        tl.score_matrix({**cells, (1, 2): [8.0]})
    with pytest.raises(ValueError, match="NaN or infinite"):
        _matrix([[1.0, float("nan")]])


def test_a_difference_is_paired_by_route_and_reproducible():
    rng = np.random.default_rng(3)
    baseline = rng.uniform(0, 100, size=(1, 30))
    arm = baseline + 5.0 + np.zeros((4, 1))  # every seed exactly 5 above the baseline on every route
    interval = tl.crossed_interval(tl.scaled_difference(1.0), [_matrix(arm), _matrix(baseline)], 2000)
    # The routes are drawn once for both arms: route difficulty cancels, whatever the routes' spread.
    assert interval.estimate == pytest.approx(5.0) and interval.low == pytest.approx(5.0)
    assert interval.high == pytest.approx(5.0)
    a, b = _matrix(arm), _matrix(baseline)
    assert tl.crossed_interval(tl.scaled_difference(1.5), [a, b], 500, seed=7) == tl.crossed_interval(
        tl.scaled_difference(1.5), [a, b], 500, seed=7
    )
    with pytest.raises(ValueError, match="drove different routes"):
        tl.crossed_interval(tl.scaled_difference(1.0), [a, tl.ScoreMatrix((0,), tuple(range(1, 31)), baseline, 1)])


def test_a_seed_effect_shared_by_all_routes_widens_the_crossed_interval_but_not_rliables():
    from rliable import library

    # Pure seed effect: one training seed is 40 DS better than another on every route.
    values = np.repeat(np.array([[0.0], [10.0], [20.0], [30.0], [40.0]]), 36, axis=1)
    crossed = tl.crossed_interval(tl.mean_score, [_matrix(values)], 4000)
    np.random.seed(0)  # rliable draws from numpy's global generator
    _, intervals = library.get_interval_estimates(
        {"arm": values}, lambda x: np.array([x.mean()]), task_bootstrap=True, reps=4000
    )
    rliable_width = float(np.diff(intervals["arm"][:, 0])[0])
    # With five seeds the mean is uncertain by the seeds' spread / sqrt(5); rliable redraws the seed within each
    # route, so the seed effect averages over 36 routes and its interval is about sqrt(36) = 6x narrower.
    assert crossed.high - crossed.low > 4 * rliable_width
    assert crossed.low < 20.0 < crossed.high


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.int64, (3, 6), elements=st.integers(0, 4)),
    arrays(np.int64, (4, 6), elements=st.integers(0, 4)),
)
def test_probability_of_improvement_is_rliables(arm, baseline):
    from rliable import metrics

    expected = metrics.probability_of_improvement(arm.astype(float), baseline.astype(float))
    assert float(tl.probability_of_improvement(arm.astype(float), baseline.astype(float))) == pytest.approx(expected)
    stacked = tl.probability_of_improvement(np.stack([arm, baseline[:3]]), np.stack([baseline, baseline]))
    assert stacked.shape == (2,) and stacked[0] == pytest.approx(expected)  # one value per replicate


def test_the_interquartile_mean_is_rliables():
    from rliable import metrics

    values = np.random.default_rng(1).uniform(0, 100, size=(5, 36))
    assert float(tl.interquartile_mean(values)) == pytest.approx(metrics.aggregate_iqm(values))
    stacked = tl.interquartile_mean(np.stack([values, values[::-1] * 2]))
    assert stacked == pytest.approx([metrics.aggregate_iqm(values), 2 * metrics.aggregate_iqm(values)])


def test_variance_components_recover_a_known_model_and_size_a_design():
    rng = np.random.default_rng(0)
    seeds, routes = 60, 400
    values = rng.normal(0, 3.0, (seeds, 1)) + rng.normal(0, 5.0, (1, routes)) + rng.normal(0, 2.0, (seeds, routes))
    parts = tl.variance_components(values + 7.0)
    assert parts.seed == pytest.approx(9.0, rel=0.35) and parts.route == pytest.approx(25.0, rel=0.15)
    assert parts.residual == pytest.approx(4.0, rel=0.05) and parts.mean == pytest.approx(7.0, abs=1.0)
    known = tl.VarianceComponents(seed=9.0, route=25.0, residual=4.0, seeds=5, routes=36, mean=0.0)
    se = np.sqrt(9.0 / 5 + 25.0 / 36 + 4.0 / (5 * 36))
    assert tl.standard_error(known, 5, 36) == pytest.approx(se)
    assert tl.detectable_difference(known, 5, 36) == pytest.approx((1.959964 + 0.841621) * se, rel=1e-5)
    assert tl.detectable_difference(known, 10, 36) < tl.detectable_difference(known, 5, 36)
    assert tl.detectable_difference(known, 5, 86) < tl.detectable_difference(known, 5, 36)
    with pytest.raises(ValueError, match="need >= 2 training seeds and >= 2 routes, got 1 x 5"):
        tl.variance_components(np.zeros((1, 5)))


def _interval(low: float, high: float) -> tl.Interval:
    return tl.Interval((low + high) / 2, low, high, 0.95, 100)


def test_a_criterion_holds_fails_or_is_inconclusive_by_its_interval():
    assert vd.judge("d", "> 0", _interval(0.5, 3.0)).state == vd.HOLDS
    failed = vd.judge("d", "> 0", _interval(-3.0, -0.1))
    assert failed.state == vd.FAILS and "below 0" in failed.reason
    tie = vd.judge("d", "> 0", _interval(-10.7, 7.6))  # finding 2 of the old record: a tie, once scored a pass
    assert tie.state == vd.INCONCLUSIVE and "covers 0" in tie.reason
    assert vd.judge("d", "> 0", _interval(0.0, 3.0)).state == vd.INCONCLUSIVE  # a bound at 0 is not above it
    zeros = np.zeros((3, 5))
    vacuous = vd.judge("sr", ">= 0", _interval(0.0, 0.0), zeros, np.zeros((1, 5)))  # SR 0 vs 0 on longest6
    assert vacuous.state == vd.NOT_INFORMATIVE and "every run scored 0" in vacuous.reason


def test_a_finding_holds_only_when_every_counted_criterion_does():
    holds, fails, tie = (vd.judge("x", "", _interval(*b)) for b in ((1, 2), (-2, -1), (-1, 1)))
    vacuous = vd.judge("sr", "", _interval(0, 0), np.zeros((2, 2)), np.zeros((1, 2)))
    assert vd.finding_verdict([holds, holds, vacuous]) == vd.HOLDS
    assert vd.finding_verdict([holds, tie]) == vd.INCONCLUSIVE
    assert vd.finding_verdict([holds, tie, fails]) == vd.FAILS
    assert vd.finding_verdict([vacuous]) == vd.INCONCLUSIVE  # nothing could tell
    assert vd.finding_verdict([holds, vd.missing("x", "", "bench2drive was not driven")]) == vd.INCONCLUSIVE
