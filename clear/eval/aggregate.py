"""The one aggregation of closed-loop episode results: the paper's table numbers and their uncertainty.

The unit is the route, not the episode: each route's numbers are first averaged over its evaluation
seeds (``route_means``), then the table averages routes, so a route driven with more seeds does not
weigh more. ``summarize`` gives, overall and per Bench2Drive ability:
- DS (LB2.0's), our extended DS with the speeding factor (``driving_score_extended``), RC, efficiency,
  comfort: means over routes of the route means (``clear.envs.metrics`` says what each episode number
  measures);
- SR (and ``ability_success_rate``, Bench2Drive's per-ability pass, where every episode carries it):
  100 x the mean over routes of the share of a route's seeds that succeeded;
- ``infractions``: per kind, the sum over routes of the route's mean count, i.e. the expected count of
  one pass over the routes (the plain total when every route was driven once); ``infractions_per_km``:
  that count / ``distance_km``, the sum over routes of the route's mean distance driven (path length,
  the episode's ``distance`` in metres). Both sums are over the same routes, so with an equal number of
  seeds per route the rate equals all episodes' infractions / all episodes' kilometres.

Uncertainty (DESIGN.md, "Evaluation protocol"): ``bootstrap_ci`` is the percentile bootstrap of a mean;
``paired_difference`` compares two policies on the same routes with a paired bootstrap over routes
(routes resampled with replacement, each route's value its seed mean); ``seed_spread`` reports training
seeds as a spread (mean, std, min, max), not as a CI. All randomness comes from a seeded numpy
``Generator``, so the same inputs and seed give the same interval.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from clear.rollout.episode_result import EpisodeResult, RouteKey

# Table number -> (episode metric it averages, scale): the rates are percentages of boolean outcomes.
TABLE_METRICS: dict[str, tuple[str, float]] = {
    "driving_score": ("driving_score", 1.0),
    "success_rate": ("success", 100.0),
    "driving_score_extended": ("driving_score_extended", 1.0),
    "route_completion": ("route_completion", 1.0),
    "efficiency": ("efficiency", 1.0),
    "comfort": ("comfort", 1.0),
    "ability_success_rate": ("ability_success", 100.0),
}
# Only episodes whose env computes Bench2Drive's ability pass carry it (DriveEnv does); where any episode of
# a table lacks it, the table leaves the number out rather than average a subset.
OPTIONAL_METRICS = frozenset({"ability_success_rate"})
CONFIDENCE = 0.95
RESAMPLES = 10_000
_RESAMPLE_CELLS = 1 << 22  # bootstrap indices drawn per block: bounds memory for many routes


@dataclass(frozen=True)
class RouteMean:
    """One route's numbers averaged over its evaluation seeds."""

    key: RouteKey
    ability: str | None
    episodes: int
    metrics: dict[str, float]  # TABLE_METRICS key -> seed mean, scaled (success_rate in percent)
    infractions: dict[str, float]  # kind -> mean count per episode
    distance: float  # mean metres driven per episode


@dataclass(frozen=True)
class PairedDifference:
    """Mean over shared routes of (B - A) for one table metric, with its paired bootstrap CI."""

    metric: str
    mean: float
    low: float
    high: float
    confidence: float
    routes: int


@dataclass(frozen=True)
class SeedSpread:
    """A number over training seeds, reported as spread (``std``: sample std, ddof=1; nan for one seed)."""

    mean: float
    std: float
    min: float
    max: float
    seeds: int


def route_means(results: Iterable[EpisodeResult]) -> list[RouteMean]:
    """Each route's seed means, sorted by (suite, route_id). Refuses results that cannot be one table:
    none at all, several policies, a route listed with two abilities, a (route, seed) driven twice."""
    episodes: dict[RouteKey, list[EpisodeResult]] = defaultdict(list)
    for result in results:
        episodes[result.route_key].append(result)
    if not episodes:
        raise ValueError("no episode results to aggregate")
    policies = sorted({r.policy for rows in episodes.values() for r in rows})
    if len(policies) > 1:
        raise ValueError(f"results of several policies in one table: {policies}; summarize each on its own")
    means = []
    for key in sorted(episodes):
        rows = episodes[key]
        abilities = {r.ability for r in rows}
        if len(abilities) > 1:
            names = sorted(map(str, abilities))
            raise ValueError(f"route {_route_name(key)} has results with several abilities: {names}")
        seeds = [r.seed for r in rows if r.seed is not None]
        repeated = sorted({s for s in seeds if seeds.count(s) > 1})
        if repeated:  # e.g. a re-queued job whose first attempt was kept too
            raise ValueError(f"route {_route_name(key)} has several results for seed(s) {repeated}")
        metrics: dict[str, float] = {}
        for table_key, (metric, scale) in TABLE_METRICS.items():
            if table_key in OPTIONAL_METRICS and not all(metric in r.metrics for r in rows):
                continue
            metrics[table_key] = scale * float(np.mean([float(_metric(r, metric)) for r in rows]))
        kinds = sorted({kind for r in rows for kind in _metric(r, "infractions")})
        infractions = {k: float(np.mean([r.metrics["infractions"].get(k, 0) for r in rows])) for k in kinds}
        distance = float(np.mean([float(_metric(r, "distance")) for r in rows]))
        means.append(RouteMean(key, rows[0].ability, len(rows), metrics, infractions, distance))
    return means


def summarize(results: Iterable[EpisodeResult]) -> dict[str, Any]:
    """The table numbers overall and, where routes have abilities, under ``"abilities"`` per ability."""
    routes = route_means(results)
    summary = _table(routes)
    abilities = sorted({r.ability for r in routes if r.ability})
    if abilities:
        summary["abilities"] = {a: _table([r for r in routes if r.ability == a]) for a in abilities}
    return summary


def _table(routes: Sequence[RouteMean]) -> dict[str, Any]:
    table: dict[str, Any] = {"routes": len(routes), "episodes": sum(r.episodes for r in routes)}
    for key in TABLE_METRICS:
        if all(key in r.metrics for r in routes):
            table[key] = float(np.mean([r.metrics[key] for r in routes]))
    kinds = sorted({kind for r in routes for kind in r.infractions})
    infractions = {k: float(sum(r.infractions.get(k, 0.0) for r in routes)) for k in kinds}
    distance_km = sum(r.distance for r in routes) / 1000.0
    table["infractions"] = infractions
    table["distance_km"] = distance_km
    # No distance driven (every route stuck at its start) leaves the rate undefined, not zero.
    table["infractions_per_km"] = {k: n / distance_km if distance_km > 0 else math.nan for k, n in infractions.items()}
    return table


def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    rng: np.random.Generator | int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values``: resample them with replacement
    ``resamples`` times, take the (1 - confidence) / 2 and (1 + confidence) / 2 quantiles of the means."""
    sample = np.asarray(values, dtype=np.float64).reshape(-1)
    if sample.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    generator = np.random.default_rng(rng)  # a Generator passes through unchanged, an int seeds a new one
    block = max(1, _RESAMPLE_CELLS // sample.size)  # resamples drawn at once
    means = np.empty(resamples)
    for start in range(0, resamples, block):
        count = min(block, resamples - start)
        means[start : start + count] = sample[generator.integers(0, sample.size, size=(count, sample.size))].mean(1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return float(low), float(high)


def paired_difference(
    results_a: Iterable[EpisodeResult],
    results_b: Iterable[EpisodeResult],
    metric: str = "driving_score",
    *,
    common_routes_only: bool = False,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    rng: np.random.Generator | int = 0,
) -> PairedDifference:
    """B - A in the table number ``metric`` (a ``TABLE_METRICS`` key) over the routes both drove.

    Each route's value is its seed mean, the difference is taken per route, and its CI is the bootstrap
    of the mean difference with routes resampled with replacement (paired: a route's A and B stay
    together, so route difficulty cancels). Two sets with different routes are an error naming the
    routes each lacks, since a dropped route would bias the comparison silently; ``common_routes_only``
    compares on the routes they share instead (still an error when they share none).
    """
    if metric not in TABLE_METRICS:
        raise ValueError(f"unknown table metric {metric!r}; one of {sorted(TABLE_METRICS)}")
    a = {r.key: r for r in route_means(results_a)}
    b = {r.key: r for r in route_means(results_b)}
    only_a, only_b = sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys())
    shared = sorted(a.keys() & b.keys())
    if not shared or ((only_a or only_b) and not common_routes_only):
        raise ValueError(
            f"the two result sets do not drive the same routes: only in A {_route_names(only_a)}, "
            f"only in B {_route_names(only_b)}" + ("" if shared else " (no route in common)")
        )
    missing = [key for key in shared if metric not in a[key].metrics or metric not in b[key].metrics]
    if missing:
        raise ValueError(f"{metric!r} is missing on route(s) {_route_names(missing)}")
    differences = np.array([b[key].metrics[metric] - a[key].metrics[metric] for key in shared])
    low, high = bootstrap_ci(differences, confidence, resamples, rng)
    return PairedDifference(metric, float(differences.mean()), low, high, confidence, len(shared))


def seed_spread(values_per_training_seed: Sequence[float] | np.ndarray) -> SeedSpread:
    """Mean, sample std, min and max of one number over training seeds (one value per seed)."""
    values = np.asarray(values_per_training_seed, dtype=np.float64).reshape(-1)
    if values.size == 0:
        raise ValueError("seed_spread needs at least one training seed's value")
    std = float(values.std(ddof=1)) if values.size > 1 else math.nan  # one seed has no spread to estimate
    return SeedSpread(float(values.mean()), std, float(values.min()), float(values.max()), int(values.size))


def _metric(result: EpisodeResult, name: str) -> Any:
    if name not in result.metrics:
        raise KeyError(f"route {_route_name(result.route_key)} seed {result.seed}: no episode metric {name!r}")
    return result.metrics[name]


def _route_name(key: RouteKey) -> str:
    suite, route_id = key
    return f"{suite}/{route_id}" if suite else str(route_id)


def _route_names(keys: Sequence[RouteKey]) -> str:
    return "[" + ", ".join(_route_name(k) for k in keys) + "]"
