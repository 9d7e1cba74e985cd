"""Coverage of three 95 % intervals for an arm's mean score over training seeds x routes.

Data are drawn from a seeded two-way random-effects model, score[s, r] = mu + seed[s] + route[r] +
noise[s, r] with normal effects of the given standard deviations, so the true mean mu is known. For each
trial every method gives an interval; coverage is the fraction of trials whose interval holds mu (a sound
95 % interval: about 0.95; the binomial standard error of 400 trials is about 0.011).

* ``crossed``: ``clear.eval.two_level.crossed_interval``: routes and training seeds each drawn once per
  replicate (the verdict's interval);
* ``rliable_stratified``: ``rliable.library.get_interval_estimates(..., task_bootstrap=True)``: tasks
  (routes) resampled, runs (seeds) redrawn independently within each route;
* ``routes_only``: the percentile bootstrap over routes of each route's mean over seeds (the reproduction's
  interval before issue #25: ``clear.eval.aggregate.bootstrap_ci``).

The default model uses the spreads seen in the local reproduction (longest6 CLEAR: DS std 9.3 between
training seeds, routes from 0 to 80 DS). ``--seed-sd 0`` shows the case where seed effects are absent.

    python benchmarks/bootstrap_coverage.py [--trials 400] [--seeds 5] [--routes 36] [--seed-sd 9]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from clear.benchmarking import emit
from clear.eval.aggregate import bootstrap_ci
from clear.eval.two_level import ScoreMatrix, crossed_interval, mean_score


def draw(rng: np.random.Generator, seeds: int, routes: int, seed_sd: float, route_sd: float, noise_sd: float):
    seed_effect = rng.normal(0.0, seed_sd, size=(seeds, 1))
    route_effect = rng.normal(0.0, route_sd, size=(1, routes))
    return seed_effect + route_effect + rng.normal(0.0, noise_sd, size=(seeds, routes))


def rliable_interval(values: np.ndarray, replicates: int, seed: int) -> tuple[float, float]:
    from rliable import library

    np.random.seed(seed)  # rliable's StratifiedBootstrap draws its indices from numpy's global generator
    _, intervals = library.get_interval_estimates(
        {"arm": values}, lambda x: np.array([x.mean()]), task_bootstrap=True, reps=replicates
    )
    low, high = intervals["arm"][:, 0]
    return float(low), float(high)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=400)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--routes", type=int, default=36)
    parser.add_argument("--seed-sd", type=float, default=9.0)
    parser.add_argument("--route-sd", type=float, default=20.0)
    parser.add_argument("--noise-sd", type=float, default=10.0)
    parser.add_argument("--replicates", type=int, default=2000)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    covered = {"crossed": 0, "rliable_stratified": 0, "routes_only": 0}
    widths: dict[str, list[float]] = {name: [] for name in covered}
    started = time.perf_counter()
    for trial in range(args.trials):
        values = draw(rng, args.seeds, args.routes, args.seed_sd, args.route_sd, args.noise_sd)
        matrix = ScoreMatrix(tuple(range(args.seeds)), tuple(range(args.routes)), values, 1)
        crossed = crossed_interval(mean_score, [matrix], args.replicates, seed=trial)
        intervals = {
            "crossed": (crossed.low, crossed.high),
            "rliable_stratified": rliable_interval(values, args.replicates, trial),
            "routes_only": bootstrap_ci(values.mean(axis=0), resamples=args.replicates, rng=trial),
        }
        for name, (low, high) in intervals.items():
            covered[name] += int(low <= 0.0 <= high)  # the model's true mean is 0
            widths[name].append(high - low)
    result = {
        "benchmark": "bootstrap_coverage",
        "model": {
            "seeds": args.seeds,
            "routes": args.routes,
            "seed_sd": args.seed_sd,
            "route_sd": args.route_sd,
            "noise_sd": args.noise_sd,
        },
        "trials": args.trials,
        "replicates": args.replicates,
        "nominal": 0.95,
        "coverage": {name: count / args.trials for name, count in covered.items()},
        "mean_width": {name: float(np.mean(w)) for name, w in widths.items()},
        "wall_s": round(time.perf_counter() - started, 1),
    }
    emit(result)
    return result


if __name__ == "__main__":
    main()
