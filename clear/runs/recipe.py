"""The one protocol every stage follows, and the one function that runs a stage (torchtune's recipe interface,
with the reuse by identity of ``clear.runs.stages``).

A stage (``pipelines/prep.py``, ``pretrain.py``, ``finetune.py``, ``evaluate.py``) is a ``Recipe``: its
config, an MLflow ``Tracker`` and the steps below. ``run_stage`` drives every stage alike:

    identity = recipe.validate()                  # every input checked: nothing has started yet
    recipe.stage = StageRun(...)                  # <runs_root>/<name>/<identity>/, locked by open()
    result = recipe.stage.open(params, recipe.tags())  # a verified earlier result, or None: work to do
    if result is None:
        recipe.setup(); recipe.run()                 # MLflow's system metrics sampled meanwhile
        result = recipe.stage.complete(...)       # recipe.outputs(): complete.json, FINISHED, latest
    recipe.stage.close(status); recipe.cleanup()  # always: FINISHED, FAILED, or KILLED (Ctrl-C, re-raised)

and hands back the ``StageResult`` (identity, folder, outputs, MLflow run, reused_from, and the producer
run's latest metrics), which is all ``full.py`` and ``ablate.py`` chain from one stage to the next.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from clear.config import to_dict
from clear.runs.stages import StageOptions, StageResult, StageRun
from clear.runs.system_metrics import system_metrics
from clear.runs.tracking import Tracker

# One line as a stage starts and as it ends or is reused (shown where the command logs INFO: full, ablate,
# evaluate, finetune); a failure is the error's own line.
_log = logging.getLogger("clear.stage")


class Recipe(Protocol):
    """One stage, as ``run_stage`` runs it (the steps in the order it calls them)."""

    name: str  # the stage's name: its folder <runs_root>/<name>/ and its Ray Train run <name>-<identity>
    config: Any  # the stage's config dataclass (``runs_root``); its fields are the MLflow run's params
    options: StageOptions  # force a rebuild, the parent MLflow run
    tracker: Tracker  # the stage's MLflow run (started, reopened or pointed at a reused one by open())
    stage: StageRun | None  # set by run_stage once validated: the folder run() writes into

    def validate(self) -> str:
        """Check every input (files, tracking server) before anything starts; return the stage's identity."""
        ...

    def tags(self) -> Mapping[str, str]:
        """The MLflow run's tags beside its params (the inputs' hashes and paths)."""
        ...

    # Optional: ``label() -> str``, the MLflow run's name ("pretrain tiny 8 ep"); without it, <name>-<identity>.

    def setup(self) -> None:
        """Take what the work needs (Ray, shared-storage checks, actors); skipped when a result is reused."""
        ...

    def run(self) -> None:
        """Do the work into ``stage.folder``, logging metrics and artifacts on ``tracker``."""
        ...

    def outputs(self) -> StageOutputs:
        """What the finished work made: the outputs by name and the files complete.json vouches for."""
        ...

    def cleanup(self) -> None:
        """Release what setup took, whatever happened (called after the stage's MLflow run is closed)."""
        ...


@dataclass(frozen=True)
class StageOutputs:
    """``StageRun.complete``'s arguments: the outputs by name (inside the folder) and the files to checksum."""

    outputs: Mapping[str, Path]
    files: Iterable[Path] | None = None  # None: the outputs that are files
    published: Iterable[Path] = ()  # files a task already uploaded to the store (and the recipe checked)


def add_force_flag(parser: Any) -> None:
    """The ``--force`` flag of a stage's command line (``clear.config.parse_stage_command``)."""
    parser.add_argument(
        "--force", action="store_true", help="run again even if a verified result of this identity exists"
    )


def run_stage(recipe: Recipe) -> StageResult:
    """The whole stage, or its verified earlier result; its MLflow run ends FINISHED, FAILED or KILLED."""
    status = "FAILED"
    try:
        identity = recipe.validate()  # fails before anything starts
        label = recipe.label() if hasattr(recipe, "label") else None  # the MLflow run's readable name
        recipe.stage = StageRun(
            recipe.config.runs_root, recipe.name, identity, recipe.tracker, recipe.options, label=label
        )
        result = recipe.stage.open(to_dict(recipe.config), recipe.tags())
        name = label or recipe.name
        if result is None:
            began = time.monotonic()
            _log.info("%s: started (identity %s)", name, identity)
            with system_metrics(recipe.tracker, recipe.config.tracking.system_metrics_interval_s):
                recipe.setup()
                recipe.run()
            made = recipe.outputs()
            result = recipe.stage.complete(made.outputs, made.files, made.published)
            _log.info("%s: done in %.0f s (%s)", name, time.monotonic() - began, result.folder)
        else:
            _log.info("%s: reused (%s, made by MLflow run %s)", name, result.folder, result.producer_run_id)
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        try:
            if recipe.stage is not None:
                recipe.stage.close(status)
        finally:
            recipe.cleanup()
    return dataclasses.replace(result, metrics=latest_metrics(recipe.tracker, result.producer_run_id))


def latest_metrics(tracker: Tracker, run_id: str) -> dict[str, float]:
    """Each metric's latest value on ``run_id`` ({} if this tracking store lacks the run)."""
    from mlflow.exceptions import MlflowException

    try:
        return dict(tracker.client.get_run(run_id).data.metrics)
    except MlflowException:  # made under another tracking store: its outputs still verified
        return {}
