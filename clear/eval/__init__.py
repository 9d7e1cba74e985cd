"""Evaluation: closed-loop results and their one aggregation (table numbers, bootstrap CIs). No Ray here.

Modules beside the ones exported here (imported where used, they pull in torch / the env / matplotlib):
``policies`` (the IL, finetuned and expert acting policies and their loader), ``closed_loop`` (one policy
driven on one suite's pool), ``report`` (an evaluation's numbers, tables, plots, summary.json and MLflow
record), ``tables`` (the paper's tables as Markdown / CSV), ``plots`` (PNG figures), ``open_loop`` (a VLA's
L2 / collision rate on expert logs), ``qualitative`` / ``videos`` (the plan-vs-corrected-waypoints video),
``ablation_arms`` / ``ablation`` / ``ablation_report`` (an ablation's arms, tables and verdicts).
"""

from clear.eval.aggregate import (
    TABLE_METRICS,
    PairedDifference,
    RouteMean,
    SeedSpread,
    bootstrap_ci,
    paired_difference,
    route_means,
    seed_spread,
    summarize,
)
from clear.rollout.episode_result import EpisodeResult, RouteKey, read_csv, write_csv

__all__ = [
    "TABLE_METRICS",
    "EpisodeResult",
    "PairedDifference",
    "RouteKey",
    "RouteMean",
    "SeedSpread",
    "bootstrap_ci",
    "paired_difference",
    "read_csv",
    "route_means",
    "seed_spread",
    "summarize",
    "write_csv",
]
