"""Compare finetune variants on the validation route stream, never on the held-out suites (issue #10).

Each variant (a name and finetune overrides) is finetuned at every training seed from the same IL
checkpoint (finetune stages: a rerun reuses them from the cache), then every finetuned policy and the IL
plan (zero residual) drive validation routes 0 .. ``--routes`` - 1 deterministically under the
leaderboard protocol: the finetune stage's validation mini-suite (``clear.eval.validation``), a seed
stream disjoint from training and from longest6 / bench2drive. Printed as JSON: per variant its per-seed
DS / RC / SR, the mean, and the paired difference (variant - first variant, and variant - IL) over routes
with its 95 % bootstrap CI, where a route's value is its mean over training seeds.

    python scripts/validation_ab.py --vla runs/pretrain/latest/vla.pt --seeds 0 1 2 --routes 10 \\
        --variant constant ppo.lr_schedule=constant --variant linear ppo.lr_schedule=linear \\
        --common total_samples=20480 validation.every_samples=0

Each variant's record also holds what sizes a held-out run (issue #25): its seeds x routes matrix of DS
minus IL's on the same route (``minus_IL_by_seed_and_route``), the crossed two-level interval of that
difference, its variance components (seed, route, residual) and the smallest difference a held-out design
of S training seeds x R routes detects at 80 % power with a 95 % interval (``clear.eval.two_level``).

``--policy NAME PATH [PATH ...]`` drives already finetuned checkpoints instead (one per ``--seeds`` entry,
in that order), e.g. to compare the runs of an earlier reproduction on another validation family; both
options may be mixed, and the first one given is the reference arm.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clear.cluster.connection import connect  # noqa: E402
from clear.envs import DriveEnvFactory  # noqa: E402
from clear.envs.drive_env import DriveEnvConfig  # noqa: E402
from clear.eval import two_level  # noqa: E402
from clear.eval.aggregate import paired_difference, summarize  # noqa: E402
from clear.eval.policies import load_acting_policy  # noqa: E402
from clear.eval.validation import VALIDATION_PROTOCOL, VALIDATION_SUITE, ValidationConfig  # noqa: E402
from clear.rollout import SimPoolConfig  # noqa: E402
from clear.rollout.episode_result import EpisodeResult  # noqa: E402
from clear.rollout.episode_runner import EpisodeRunner  # noqa: E402
from clear.rollout.local_pool import build_pool  # noqa: E402
from pipelines import finetune  # noqa: E402

METRICS = {"DS": "driving_score", "RC": "route_completion", "SR": "success_rate"}
# Held-out designs to size: (training seeds, routes). longest6 has 36 routes, bench2drive 50.
DESIGNS = {"5 seeds x 36 routes": (5, 36), "5 seeds x 50 routes": (5, 50), "10 seeds x 36 routes": (10, 36)}


def relabel(results: Sequence[EpisodeResult], policy: str, seed: int) -> list[EpisodeResult]:
    """One finetuned policy's episodes as one training seed of ``policy`` (route means pool the seeds)."""
    return [dataclasses.replace(r, policy=policy, seed=seed) for r in results]


def drive(source: str, label: str, routes: int, family: str | None = None) -> list[EpisodeResult]:
    """``source``'s deterministic episodes on the validation mini-suite: the evaluate stage's local pool
    (one simulator actor, 4 envs in 2 lanes, so the simulators step while the VLA acts)."""
    env = DriveEnvConfig(suite=VALIDATION_SUITE, protocol=VALIDATION_PROTOCOL)
    loaded = load_acting_policy(source, env)
    config = ValidationConfig(routes=routes, family=family)
    pool_config = SimPoolConfig(num_actors=1, envs_per_actor=4, groups_per_actor=2, autoreset=False)
    pool = build_pool(pool_config, DriveEnvFactory(loaded.env_config))
    try:
        return EpisodeRunner(pool, loaded.policy, deterministic=True, policy_name=label).run(config.jobs())
    finally:
        pool.close()


def design(il: Sequence[EpisodeResult], arm: dict[int, list[EpisodeResult]]) -> dict[str, Any]:
    """The arm's DS minus IL's per (training seed, route), its interval and what it says about sizing."""
    il_ds = {r.route_id: r.metrics["driving_score"] for r in il}
    cells = {
        (seed, r.route_id): [r.metrics["driving_score"] - il_ds[r.route_id]] for seed, rows in arm.items() for r in rows
    }
    matrix = two_level.score_matrix(cells)
    interval = two_level.crossed_interval(two_level.mean_score, [matrix])
    out: dict[str, Any] = {
        "minus_IL_by_seed_and_route": {
            str(seed): {str(route): round(v, 2) for route, v in zip(matrix.routes, row, strict=True)}
            for seed, row in zip(matrix.seeds, matrix.values, strict=True)
        },
        "minus_IL_DS_two_level": {
            "mean": round(interval.estimate, 2),
            "ci": [round(interval.low, 2), round(interval.high, 2)],
        },
    }
    if len(matrix.seeds) >= 2 and len(matrix.routes) >= 2:
        parts = two_level.variance_components(matrix.values)
        out["variance_components"] = {"seed": parts.seed, "route": parts.route, "residual": parts.residual}
        out["detectable_DS_difference_80pct_power"] = {
            name: round(two_level.detectable_difference(parts, s, r), 2) for name, (s, r) in DESIGNS.items()
        }
    return out


def difference(a: Sequence[EpisodeResult], b: Sequence[EpisodeResult], metric: str) -> dict[str, float]:
    d = paired_difference(a, b, metric)
    return {"mean": round(d.mean, 2), "ci_low": round(d.low, 2), "ci_high": round(d.high, 2), "routes": d.routes}


class ArmAction(argparse.Action):
    """Collect --variant and --policy arms into one list, in command-line order (the first is the reference)."""

    def __call__(self, parser, namespace, values, option_string=None):
        arms = list(getattr(namespace, "arms", None) or [])
        name, *rest = values
        arms.append((name, self.dest, rest))  # dest: "variant" (finetune, then drive) or "policy" (drive)
        namespace.arms = arms


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vla", required=True, help="the IL checkpoint (pretrain's vla.pt)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--routes", type=int, default=10, help="validation routes: ids 0 .. N-1 (of --family only, if given)"
    )
    parser.add_argument(
        "--family", default=None, help="only validation routes of this generator family (longest6: the long routes)"
    )
    parser.add_argument(
        "--variant", nargs="+", action=ArmAction, metavar="NAME [KEY=VALUE ...]", help="finetune, then drive"
    )
    parser.add_argument("--policy", nargs="+", action=ArmAction, metavar="NAME PATH", help="drive these (one per seed)")
    parser.set_defaults(arms=[])
    parser.add_argument("--common", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for every variant")
    return parser


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = build_parser()
    args = parser.parse_args(argv)
    arms: list[tuple[str, str, list[str]]] = args.arms
    names = [name for name, _, _ in arms]
    if not arms:
        parser.error("give at least one --variant or --policy")
    if len(set(names)) != len(names):
        parser.error(f"variant and policy names must be distinct, got {names}")
    for name, kind, rest in arms:
        if kind == "policy" and len(rest) != len(args.seeds):
            parser.error(f"--policy {name}: {len(rest)} checkpoint(s) for {len(args.seeds)} seed(s) {args.seeds}")
        for path in rest if kind == "policy" else []:
            if not Path(path).is_file():
                parser.error(f"--policy {name}: checkpoint file not found: {path}")

    checkpoints: dict[str, str] = {}
    for name, kind, rest in arms:
        for i, seed in enumerate(args.seeds):
            if kind == "policy":
                checkpoints[f"{name}_s{seed}"] = rest[i]
                continue
            argv_ft = [f"pretrain_checkpoint={args.vla}", *args.common, *rest, f"seed={seed}"]
            checkpoints[f"{name}_s{seed}"] = str(finetune.main(argv_ft))
    connect()  # the local Ray the finetunes used (or a new one): the simulator actor runs there
    episodes = drive(args.vla, "IL", args.routes, args.family)
    for label, path in checkpoints.items():
        episodes += drive(path, label, args.routes, args.family)
    il = [r for r in episodes if r.policy == "IL"]
    groups: dict[str, list[EpisodeResult]] = {}
    report: dict[str, Any] = {"vla": args.vla, "seeds": args.seeds, "routes": args.routes, "family": args.family}
    report["variants"] = {}
    report["IL"] = {k: round(summarize(il)[m], 2) for k, m in METRICS.items()}
    for name, kind, rest in arms:
        pooled: list[EpisodeResult] = []
        per_seed: dict[str, dict[str, float]] = {}
        by_seed: dict[int, list[EpisodeResult]] = {}
        for seed in args.seeds:
            mine = [r for r in episodes if r.policy == f"{name}_s{seed}"]
            per_seed[str(seed)] = {k: round(summarize(mine)[m], 2) for k, m in METRICS.items()}
            pooled += relabel(mine, name, seed)
            by_seed[seed] = mine
        groups[name] = pooled
        table = summarize(pooled)
        report["variants"][name] = {
            ("overrides" if kind == "variant" else "checkpoints"): rest,
            "per_seed": per_seed,
            "mean": {k: round(table[m], 2) for k, m in METRICS.items()},
            "minus_IL_DS": difference(relabel(il, "IL", 0), pooled, "driving_score"),
            **design(il, by_seed),
        }
        if name != names[0]:
            report["variants"][name][f"minus_{names[0]}_DS"] = difference(groups[names[0]], pooled, "driving_score")
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
