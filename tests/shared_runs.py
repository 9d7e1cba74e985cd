"""The session's shared results (conftest's ``tiny_prep`` and ``tiny_pipeline`` fixtures): their configs,
what they hold, and how a test copies one to change or rerun it without touching the original.

A shared result is read-only: a test that reruns stages against one (reuse, --force, a resume) works on
``copy_to(tmp_path / ...)``, so no test depends on which test ran before it.
"""

from __future__ import annotations

import shutil
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any


def stage_where(root: Path) -> list[str]:
    """Overrides that put a stage's runs folder and sqlite MLflow store (and its artifacts) under ``root``."""
    return [
        f"runs_root={root / 'runs'}",
        f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}",
        f"tracking.artifact_root={root / 'art'}",
    ]


def copy_tracked_root(source: Path, dest: Path) -> Path:
    """``source`` (a runs folder beside its sqlite ``mlflow.db`` and artifacts) copied to ``dest`` as if it
    had moved there: the store's artifact locations are rewritten to the copy, so runs a test makes in the
    copy never write into the shared original. The ``latest`` links are relative and stay valid."""
    shutil.copytree(source, dest, symlinks=True)
    db = sqlite3.connect(dest / "mlflow.db")
    try:
        with db:  # one transaction, committed
            for table, column in (("experiments", "artifact_location"), ("runs", "artifact_uri")):
                moved = (f"{source.as_uri()}/", f"{dest.as_uri()}/")
                db.execute(f"UPDATE {table} SET {column} = replace({column}, ?, ?)", moved)
    finally:
        db.close()
    return dest


# The 2-route dataset several modules pretrain on (two routes: one per split; one route per shard task).
TINY_PREP = ("num_routes=2", "max_steps_per_route=30", "routes_per_task=1")


@dataclass(frozen=True)
class TinyPrep:
    """The session's tiny prep run: ``root`` holds runs/, mlflow.db and art/ (see ``stage_where``)."""

    root: Path
    dataset: Path  # <root>/runs/prep/<identity>
    manifest: dict[str, Any]

    def copy_to(self, dest: Path) -> TinyPrep:
        copy_tracked_root(self.root, dest)
        return TinyPrep(dest, dest / self.dataset.relative_to(self.root), self.manifest)


# The whole pipeline at its smallest, every output made: 2 routes of prep, 1 epoch, 128 finetune samples
# with a validation route at 0 and 128 (evaluate's learning curve), and evaluate's IL, CLEAR and expert
# rows, its video and open-loop numbers on one bench2drive route.
TINY_PIPELINE = (
    "prep.num_routes=2",
    "prep.max_steps_per_route=30",
    "pretrain.epochs=1",
    "finetune.total_samples=128",
    "finetune.ppo.total_batch=64",
    "finetune.ppo.minibatch=16",
    "finetune.simulators.num_actors=1",  # the local default 1 x 8 spends start-up on 128 samples
    "finetune.simulators.envs_per_actor=4",
    "finetune.checkpoint_every=1",  # a Ray Train checkpoint per update: a killed rerun has one to resume
    "finetune.validation.routes=1",
    "finetune.validation.first_route=1",
    "evaluate.simulators.num_actors=1",  # one route, one seed: one env drives; the 2 x 8 default starts 2 actors
    "evaluate.simulators.envs_per_actor=2",
    "evaluate.suites=[bench2drive]",
    "evaluate.route_limit=1",
    "evaluate.seeds=1",
    "evaluate.video.routes=[{suite: bench2drive, route_id: 0}]",
    # The short route limits in validation and evaluation: LB2.0's (the default) let an untrained policy
    # stand 180 s or crawl to a 300 s+ time-out per route, and what these runs test does not depend on
    # them (tests/test_leaderboard_protocol.py tests LB2.0's).
    "finetune.env.route_limits=short",  # evaluate.env is finetune's (full.py wires it)
)


@dataclass(frozen=True)
class TinyPipeline:
    """The session's finished ``pipelines/full.py`` run, started as a user starts it: in ``root`` (its
    working directory) with the relative defaults, so runs/, mlflow.db and mlartifacts/ are in ``root``."""

    root: Path
    overrides: tuple[str, ...]
    summary: dict[str, Any]  # the JSON summary it printed
    stdout: str

    def copy_to(self, dest: Path) -> Path:
        """A copy of ``root`` to rerun against (reuse, --force, resume): the shared run stays as it was."""
        return copy_tracked_root(self.root, dest)
