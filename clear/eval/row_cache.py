"""Evaluated rows kept once: a (policy, suite) row's episodes, reused by every evaluation that asks for it.

Why: a pipeline, each ablation arm and every rerun evaluate the IL baseline and the expert on the same
routes and seeds, and driving them again gives the same episodes: a deterministic policy's episode
depends only on its checkpoint, the env it drives, the route and the reset seed (the VLA's plan is the
same bit for bit on any pool shape: ``clear.models.acting.FORWARD_ROWS``). So the evaluate stage looks a
row up before driving it, and the tables say which rows were reused and from which run.

A row's identity (``row_key``) hashes the policy's checkpoint content (SHA-256; "expert" for the
privileged expert), its kind, the env it drives (``DriveEnvConfig`` with the suite, protocol and action
space set: every driving setting, not the simulator engine, which drives the same episodes), the IL
plan's speed horizon, and the (route, seed) jobs in order. A row lives in
``<runs_root>/evaluation_rows/<identity>.json`` (an object-store runs_root: this node's cache folder of
it, so a row is reused on the node that drove it). A file that does not parse, or holds other jobs than
the row's, is driven again and replaced; ``refresh`` (the evaluate stage's ``--force``) drives every row
again.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clear.atomic import write_json_atomic
from clear.envs.drive_env import DriveEnvConfig
from clear.rollout.episode_result import EpisodeResult
from clear.rollout.episode_runner import EpisodeJob
from clear.runs.identity import hash_payload, identity_config
from clear.runs.store import cache_folder

log = logging.getLogger("clear.evaluate")

ROWS_FOLDER = "evaluation_rows"
ROW_FORMAT = "clear-evaluation-row-v1"  # bump when what a row holds or how its identity is made changes


@dataclass(frozen=True)
class RowKey:
    """A row's identity and what was hashed into it (written beside its episodes)."""

    identity: str
    what: dict[str, Any]


@dataclass(frozen=True)
class ReusedRow:
    """A row found in the cache: its episodes (relabelled to this evaluation's row) and who drove them."""

    results: list[EpisodeResult]
    driven_by: dict[str, Any]  # the evaluate run and stage identity that drove it, and when


def row_key(
    policy_digest: str, kind: str, env: DriveEnvConfig, il_speed_horizon_s: float, jobs: Sequence[EpisodeJob]
) -> RowKey:
    """The identity of driving ``jobs`` with the policy of ``policy_digest`` in ``env`` (suite and protocol set)."""
    suites = {job.suite for job in jobs}
    if suites != {env.suite}:
        raise ValueError(f"a row's jobs drive the env's suite {env.suite!r}, got suites {sorted(suites)}")
    what = {
        "format": ROW_FORMAT,
        "policy": policy_digest,
        "kind": kind,
        "env": identity_config(env),
        "il_speed_horizon_s": il_speed_horizon_s if kind == "il" else None,
        "jobs": [[job.route_id, job.seed] for job in jobs],
    }
    return RowKey(hash_payload(what, length=16), what)


def rows_folder(runs_root: str) -> Path:
    """Where a runs_root keeps its rows (a store URI: this node's cache of it)."""
    cached = cache_folder(runs_root)
    return (cached if cached is not None else Path(runs_root)) / ROWS_FOLDER


class RowCache:
    """Look up and keep evaluated rows under a runs_root (see the module docstring)."""

    def __init__(self, runs_root: str, refresh: bool = False):
        self.folder, self.refresh = rows_folder(runs_root), refresh

    def path(self, key: RowKey) -> Path:
        return self.folder / f"{key.identity}.json"

    def load(self, key: RowKey, jobs: Sequence[EpisodeJob], label: str) -> ReusedRow | None:
        """The row's episodes in job order, labelled ``label``; None when absent, refreshed or unusable."""
        path = self.path(key)
        if self.refresh or not path.is_file():
            return None
        try:
            record = json.loads(path.read_text())
            results = [EpisodeResult.from_dict(item) for item in record["results"]]
            matches = record.get("what") == key.what and [(r.route_id, r.seed) for r in results] == [
                (job.route_id, job.seed) for job in jobs
            ]
        except (OSError, ValueError, KeyError, TypeError) as error:
            log.warning("evaluate: evaluated row %s is unreadable (%s): driving it again", path, error)
            return None
        if not matches:
            log.warning("evaluate: evaluated row %s holds other episodes than its identity's: driving it again", path)
            return None
        relabelled = [dataclasses.replace(result, policy=label) for result in results]
        return ReusedRow(relabelled, dict(record.get("driven_by", {})))

    def save(self, key: RowKey, results: Sequence[EpisodeResult], run_id: str | None, stage_identity: str) -> Path:
        """Keep a driven row (atomically: a reader sees the old file or the whole new one)."""
        driven_by = {"evaluate_run_id": run_id, "evaluate_identity": stage_identity, "at": time.time()}
        record = {"what": key.what, "driven_by": driven_by, "results": [r.to_dict() for r in results]}
        self.folder.mkdir(parents=True, exist_ok=True)
        return write_json_atomic(self.path(key), record)
