"""Intervals with two levels of variation: training seeds and routes (issue #25's statistics).

An RL arm's result varies with the route (some routes are harder for every policy) and with the training
seed (one finetune run learns a better policy than another, on every route). The unit is the route; the
data of one arm on one suite is a matrix, training seeds x routes, each cell the route's mean over its
evaluation seeds (``score_matrix``).

``crossed_interval`` is a percentile bootstrap that resamples both levels in every replicate: one draw of
routes, shared by every arm compared (so route difficulty cancels in a difference: the comparison is paired
by route), and for each arm one draw of its training seeds, the same seeds for all of its routes. Why not
rliable's ``StratifiedBootstrap(task_bootstrap=True)``: it redraws the runs independently within each task,
which treats a seed's effect as if it were new on every route. A seed that is better on all routes (what
separates finetune runs: CLEAR - IL on longest6 by seed was 8.9 +- 9.3 DS) then averages out over the
routes, and the interval shrinks by about sqrt(routes) on that component; ``benchmarks/bootstrap_coverage.py``
measures the coverage of both on a seeded random-effects model. rliable's aggregates are the statistics' definitions,
computed here on stacks of replicates at once and tested equal to rliable's own functions
(``metrics.aggregate_iqm``, ``metrics.probability_of_improvement``; the latter runs scipy's Mann-Whitney U
per route, 0.1 s a call: 17 minutes for one 10,000-replicate interval).

A reference row (IL, the expert) is one model: a matrix with one row, so only its routes vary. IL's own
training seed is not a level here (one pretrained model), and the verdict says so.

``variance_components`` and ``detectable_difference`` turn a validation run's matrix of differences into
the smallest difference a design (seeds, routes) detects at a given power: how a held-out run is sized.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
REPLICATES = 10_000


class NonFiniteScores(ValueError):
    """A cell of a score matrix is NaN or infinite: a broken metric, never averaged."""


@dataclass(frozen=True)
class ScoreMatrix:
    """One arm on one suite: ``values[i, j]`` is training seed ``seeds[i]`` on route ``routes[j]``, the mean
    over that route's evaluation episodes (``evaluation_seeds`` of them in every cell)."""

    seeds: tuple[int, ...]
    routes: tuple[int, ...]
    values: np.ndarray
    evaluation_seeds: int

    def __post_init__(self) -> None:
        if self.values.shape != (len(self.seeds), len(self.routes)) or not self.seeds or not self.routes:
            raise ValueError(
                f"a score matrix needs training seeds x routes values, got shape {self.values.shape} for "
                f"{len(self.seeds)} seeds and {len(self.routes)} routes"
            )
        if not np.all(np.isfinite(self.values)):
            raise NonFiniteScores("a score matrix holds a NaN or infinite cell")


def score_matrix(cells: dict[tuple[int, int], list[float]]) -> ScoreMatrix:
    """``cells``: (training seed, route id) -> the route's episode values of that seed. Every seed must have
    driven every route with the same number of evaluation episodes: a missing or short cell is an error
    naming it, never a smaller average."""
    if not cells:
        raise ValueError("no episodes to put in a score matrix")
    seeds = tuple(sorted({seed for seed, _ in cells}))
    routes = tuple(sorted({route for _, route in cells}))
    counts = {len(values) for values in cells.values()}
    for seed in seeds:
        for route in routes:
            if (seed, route) not in cells:
                raise ValueError(f"training seed {seed} did not drive route {route}; every seed needs every route")
    if len(counts) != 1:
        uneven = {key: len(values) for key, values in cells.items() if len(values) != max(counts)}
        raise ValueError(f"cells with fewer evaluation episodes than the others: {uneven}")
    values = np.array([[float(np.mean(cells[seed, route])) for route in routes] for seed in seeds])
    return ScoreMatrix(seeds, routes, values, counts.pop())


@dataclass(frozen=True)
class Interval:
    """A statistic's value on the data and its percentile bootstrap interval."""

    estimate: float
    low: float
    high: float
    confidence: float
    replicates: int

    def excludes(self, value: float = 0.0) -> bool:
        return self.low > value or self.high < value


def _check_paired(matrices: Sequence[ScoreMatrix]) -> None:
    routes = {m.routes for m in matrices}
    if len(routes) != 1:
        raise ValueError(f"the arms compared drove different routes: {sorted(map(list, routes))}")


def crossed_interval(
    statistic: Callable[..., np.ndarray],
    matrices: Sequence[ScoreMatrix],
    replicates: int = REPLICATES,
    confidence: float = CONFIDENCE,
    seed: int = 0,
    block: int = 1_000,
) -> Interval:
    """``statistic`` of the matrices' values with its crossed bootstrap interval: each replicate draws the
    routes once for all matrices and each matrix's training seeds once for all routes, with replacement.

    ``statistic`` takes one array per matrix, each (..., seeds, routes), and returns one value per leading
    index: the replicates are drawn ``block`` at a time as (block, seeds, routes) stacks."""
    _check_paired(matrices)
    rng = np.random.default_rng(seed)
    routes = len(matrices[0].routes)
    arrays = [m.values for m in matrices]
    draws = np.empty(replicates)
    for start in range(0, replicates, block):
        n = min(block, replicates - start)
        cols = rng.integers(routes, size=(n, routes))[:, None, :]
        stacks = [a[rng.integers(len(a), size=(n, len(a)))[:, :, None], cols] for a in arrays]
        draws[start : start + n] = statistic(*stacks)
    tail = (1.0 - confidence) / 2.0 * 100.0
    low, high = np.percentile(draws, [tail, 100.0 - tail])
    return Interval(float(statistic(*arrays)), float(low), float(high), confidence, replicates)


def mean_score(values: np.ndarray) -> np.ndarray:
    """The arm's number: the mean over routes of its mean over training seeds (every cell weighs the same)."""
    return values.mean(axis=(-2, -1))


def scaled_difference(scale: float) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``mean(arm) - scale * mean(baseline)``: the difference (scale 1) or a ratio criterion as a difference
    (CLEAR's DS >= 1.5x IL's is ``mean(CLEAR) - 1.5 mean(IL) >= 0``, an interval instead of a point ratio)."""

    def statistic(arm: np.ndarray, baseline: np.ndarray) -> np.ndarray:
        return arm.mean(axis=(-2, -1)) - scale * baseline.mean(axis=(-2, -1))

    return statistic


def probability_of_improvement(arm: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """P(a run of ``arm`` beats a run of ``baseline`` on the same route), ties counting half, averaged over
    routes: rliable's ``metrics.probability_of_improvement`` (the Mann-Whitney U per route), vectorized."""
    a, b = arm[..., :, None, :], baseline[..., None, :, :]
    per_route = (a > b).mean(axis=(-3, -2)) + 0.5 * (a == b).mean(axis=(-3, -2))
    return per_route.mean(axis=-1)


def interquartile_mean(values: np.ndarray) -> np.ndarray:
    """rliable's IQM (``metrics.aggregate_iqm``: the mean of the middle 50 % of all (seed, route) cells), per
    leading index."""
    flat = values.reshape(*values.shape[:-2], -1)
    return np.asarray(stats.trim_mean(flat, proportiontocut=0.25, axis=-1))


# -- sizing a held-out run from validation data ---------------------------------------------------------------
@dataclass(frozen=True)
class VarianceComponents:
    """A seeds x routes matrix of differences as seed effect + route effect + residual (two-way random
    effects, one value per cell, method of moments; a negative estimate is clipped to 0)."""

    seed: float
    route: float
    residual: float
    seeds: int
    routes: int
    mean: float


def variance_components(values: np.ndarray) -> VarianceComponents:
    seeds, routes = values.shape
    if seeds < 2 or routes < 2:
        raise ValueError(f"variance components need >= 2 training seeds and >= 2 routes, got {seeds} x {routes}")
    grand = values.mean()
    seed_means, route_means = values.mean(axis=1), values.mean(axis=0)
    ms_seed = routes * ((seed_means - grand) ** 2).sum() / (seeds - 1)
    ms_route = seeds * ((route_means - grand) ** 2).sum() / (routes - 1)
    residuals = values - seed_means[:, None] - route_means[None, :] + grand
    ms_residual = (residuals**2).sum() / ((seeds - 1) * (routes - 1))
    return VarianceComponents(
        seed=max(0.0, (ms_seed - ms_residual) / routes),
        route=max(0.0, (ms_route - ms_residual) / seeds),
        residual=float(ms_residual),
        seeds=seeds,
        routes=routes,
        mean=float(grand),
    )


def standard_error(components: VarianceComponents, seeds: int, routes: int) -> float:
    """The standard error of a mean difference over ``seeds`` training seeds and ``routes`` routes."""
    return math.sqrt(components.seed / seeds + components.route / routes + components.residual / (seeds * routes))


def detectable_difference(
    components: VarianceComponents, seeds: int, routes: int, power: float = 0.8, confidence: float = CONFIDENCE
) -> float:
    """The smallest true difference whose two-sided ``confidence`` interval excludes 0 with probability
    ``power`` (normal approximation), for a design of ``seeds`` x ``routes``."""
    z = stats.norm.ppf(1.0 - (1.0 - confidence) / 2.0) + stats.norm.ppf(power)
    return float(z * standard_error(components, seeds, routes))
