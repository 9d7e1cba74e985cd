"""MLflow tracking: one run per stage, params from the resolved config, metrics per epoch/update.

The driver creates the run and passes its id to the learner group; rank 0 logs through an
``MlflowClient`` (no global active-run state inside Ray workers). A relative sqlite URI is made
absolute first, because Ray workers do not share the driver's working directory. Local default:
``sqlite:///mlflow.db`` next to where the job was started, browsed with ``mlflow ui`` (127.0.0.1).

A training loop logs through a ``MetricBuffer``: metrics reach MLflow only once the checkpoint that
covers them is written, so a run killed and resumed from that checkpoint neither loses nor repeats a
step (see ``MetricBuffer``). A stage's run is reopened, not replaced, when the stage resumes
(``Tracker.reopen``; ``clear.runs.stages`` decides when).
"""

from __future__ import annotations

import logging
import os
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mlflow.entities import DatasetInput, InputTag, Metric, Param, RunTag
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient
from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

from clear.config import ConfigError, check
from clear.runs.provenance import source_tags

# A new sqlite store announces "Creating initial MLflow database tables..." at INFO on MLflow's console
# handler: nothing for a user to act on, so the main job's console leaves it out.
logging.getLogger("mlflow.store.db.utils").setLevel(logging.WARNING)

PARAM_VALUE_LIMIT = 6000  # MLflow's limit on one param value
PARENT_TAG = "mlflow.parentRunId"  # MLflow's own tag for nested runs (the UI folds children under it)
PROBE_TIMEOUT_S = 3.0  # an MLflow server that does not answer /health within this is unreachable


@dataclass
class TrackingConfig:
    """Where runs are recorded."""

    tracking_uri: str = "sqlite:///mlflow.db"  # sqlite file (local) or http://host:port of an MLflow server
    experiment: str = "clear"  # MLflow experiment the stage's runs go to
    artifact_root: str = "mlartifacts"  # where a new local experiment stores artifacts (made absolute)
    # MLflow's system metrics (system/cpu_utilization_percentage, system/system_memory_usage_megabytes, ...,
    # GPU ones where present) every this many seconds while a stage works; 0: off (clear/runs/system_metrics.py)
    system_metrics_interval_s: float = 10.0

    def validate(self) -> None:
        """Raise ``ConfigError`` naming the first bad key (relative to this config)."""
        for key in ("tracking_uri", "experiment", "artifact_root"):
            if not str(getattr(self, key)).strip():
                raise ConfigError(f"config key '{key}': must be a non-empty string, got {getattr(self, key)!r}")
        check(self, "system_metrics_interval_s", ge=0)


def resolve_tracking_uri(uri: str) -> str:
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        return prefix + str(Path(uri[len(prefix) :]).resolve())
    return uri


def probe_tracking(
    config: TrackingConfig, key: str = "tracking.tracking_uri", timeout_s: float = PROBE_TIMEOUT_S
) -> None:
    """Raise ``ConfigError`` (naming ``key``) if runs could not be recorded at ``config.tracking_uri``.

    Why before any work: MLflow's HTTP client retries an unreachable server for minutes, and a stage
    would only find out after Ray started (or, in ``full.py``, after earlier stages ran). An http(s)
    server must answer ``/health`` within ``timeout_s`` (any HTTP answer counts: it is reachable); a
    sqlite file's folder must exist (MLflow creates the file, not the folder).
    """
    uri = resolve_tracking_uri(config.tracking_uri)
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s):
                pass
        except urllib.error.HTTPError:
            return  # it answered (e.g. behind auth): reachable, MLflow reports anything else itself
        except (urllib.error.URLError, OSError) as error:
            reason = getattr(error, "reason", error)
            raise ConfigError(
                f"config key '{key}': no MLflow server answers at {uri} within {timeout_s:g} s ({reason}); "
                "start it (see README, 'MLflow') or record locally with tracking_uri=sqlite:///mlflow.db"
            ) from None
    elif uri.startswith("sqlite:///"):
        folder = Path(uri[len("sqlite:///") :]).parent
        if not folder.is_dir():
            raise ConfigError(f"config key '{key}': the sqlite file's folder {folder} does not exist")


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    flat: dict[str, str] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = str(value)[:PARAM_VALUE_LIMIT]
    return flat


class Tracker:
    """A thin, picklable handle on one MLflow run."""

    def __init__(self, config: TrackingConfig, run_id: str | None = None):
        self.uri = resolve_tracking_uri(config.tracking_uri)
        self.experiment = config.experiment
        self.artifact_root = config.artifact_root
        self.run_id = run_id

    @property
    def client(self) -> MlflowClient:
        return MlflowClient(tracking_uri=self.uri)

    def start(self, run_name: str, params: Mapping[str, Any], tags: Mapping[str, str]) -> str:
        client = self.client
        experiment = client.get_experiment_by_name(self.experiment)
        if experiment is None:
            location = None
            if self.uri.startswith("sqlite:"):
                location = Path(self.artifact_root).resolve().as_uri()
            experiment_id = client.create_experiment(self.experiment, artifact_location=location)
        else:
            experiment_id = experiment.experiment_id
        run = client.create_run(experiment_id, run_name=run_name, tags={**source_tags(), **tags})
        self.run_id = run.info.run_id
        client.log_batch(self.run_id, params=[Param(k, v) for k, v in flatten(params).items()])
        return self.run_id

    def reopen(self, run_id: str, tags: Mapping[str, str] | None = None) -> None:
        """Continue ``run_id`` (a killed or failed attempt of the same stage): status back to RUNNING.

        Params are not logged again: the run already holds them, and MLflow refuses a changed value
        (a key left out of the stage's identity may differ on the resumed attempt).
        """
        self.run_id = run_id
        self.client.update_run(run_id, status="RUNNING")
        self.set_tags(tags or {})

    def status(self, run_id: str | None = None) -> str | None:
        """The run's MLflow status (RUNNING, FINISHED, FAILED, KILLED), None if the store lacks it."""
        try:
            run = self.client.get_run(run_id or self.active_run_id)
        except MlflowException:
            return None
        return None if run.info.lifecycle_stage == "deleted" else run.info.status

    def find_runs(self, filter_string: str) -> list[str]:
        """Ids of this experiment's runs matching an MLflow search filter, the newest first."""
        client = self.client
        experiment = client.get_experiment_by_name(self.experiment)
        if experiment is None:
            return []
        runs = client.search_runs([experiment.experiment_id], filter_string, order_by=["attributes.start_time DESC"])
        return [run.info.run_id for run in runs]

    def tags(self, run_id: str | None = None) -> dict[str, str]:
        return dict(self.client.get_run(run_id or self.active_run_id).data.tags)

    @property
    def active_run_id(self) -> str:
        """The run's id; logging before ``start`` (or without a ``run_id``) is a bug, said here."""
        if self.run_id is None:
            raise RuntimeError("Tracker has no MLflow run: call start() first or pass run_id")
        return self.run_id

    def log_metrics(self, metrics: Mapping[str, float], step: int, timestamp_ms: int | None = None) -> None:
        stamp = int(time.time() * 1000) if timestamp_ms is None else timestamp_ms
        batch = [Metric(key, float(value), stamp, step) for key, value in metrics.items()]
        self.client.log_batch(self.active_run_id, metrics=batch)

    def logged_points(self) -> set[tuple[str, int]]:
        """Every (metric key, step) the run holds: what a resumed loop must not log again."""
        client, run_id = self.client, self.active_run_id
        keys = client.get_run(run_id).data.metrics
        return {(key, m.step) for key in keys for m in client.get_metric_history(run_id, key)}

    def log_artifact(self, path: str | os.PathLike, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.active_run_id, str(path), artifact_path)

    def log_dataset(self, dataset: Any, context: str) -> None:
        """Log an ``mlflow.data`` dataset on the run, with its context (``training``, ``output``, ...).

        ``_to_mlflow_entity`` is how MLflow's own ``MlflowClient.log_inputs`` example builds the input."""
        entity = dataset._to_mlflow_entity()
        self.client.log_inputs(self.active_run_id, [DatasetInput(entity, [InputTag(MLFLOW_DATASET_CONTEXT, context)])])

    def set_tag(self, key: str, value: str) -> None:
        self.client.set_tag(self.active_run_id, key, value)

    def set_tags(self, tags: Mapping[str, str]) -> None:
        if tags:
            self.client.log_batch(self.active_run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def end(self, status: str = "FINISHED") -> None:
        self.client.set_terminated(self.active_run_id, status=status)


class MetricBuffer:
    """Per-step metrics held back until the checkpoint that covers them is written.

    A training loop ``add``s each update's (epoch's) metrics here instead of logging them. At a
    checkpoint it saves ``pending()`` inside the checkpoint, reports the checkpoint (Ray Train uploads
    it before ``report`` returns), then ``flush``es: the buffered steps go to MLflow in one batch. So
    what MLflow holds is always covered by a checkpoint: a run killed after update k resumes from the
    checkpoint at or before k, and the updates it redoes were never logged (nothing twice). A run
    killed between the upload and the flush resumes from that checkpoint: ``replay`` logs its pending
    steps (nothing lost). What MLflow already holds is read once at the start (``logged_points``) and
    skipped, which also covers a checkpoint uploaded and flushed but not yet registered by Ray Train
    when the run died (that update is redone; its first logged values stay).

    ``tracker`` None (ranks other than 0) makes it a no-op.
    """

    def __init__(self, tracker: Tracker | None):
        self.tracker = tracker
        self.entries: list[dict[str, Any]] = []
        self.logged = tracker.logged_points() if tracker is not None else set()

    def add(self, metrics: Mapping[str, float], step: int) -> None:
        if self.tracker is not None:
            values = {key: float(value) for key, value in metrics.items()}
            self.entries.append({"step": int(step), "timestamp_ms": int(time.time() * 1000), "metrics": values})

    def pending(self) -> list[dict[str, Any]]:
        """The steps not yet in MLflow (plain lists and dicts: ``torch.load(weights_only=True)`` reads them)."""
        return [dict(entry) for entry in self.entries]

    def replay(self, entries: Sequence[Mapping[str, Any]]) -> None:
        """Log what a restored checkpoint covers but MLflow may not hold yet (see the class docstring)."""
        self.entries = [dict(entry) for entry in entries] + self.entries
        self.flush()

    def flush(self) -> None:
        if self.tracker is None or not self.entries:
            self.entries = []
            return
        batch: dict[tuple[str, int], Metric] = {}
        for entry in self.entries:
            step = int(entry["step"])
            for key, value in entry["metrics"].items():
                if (key, step) not in self.logged and (key, step) not in batch:
                    batch[key, step] = Metric(key, float(value), int(entry["timestamp_ms"]), step)
        if batch:
            self.tracker.client.log_batch(self.tracker.active_run_id, metrics=list(batch.values()))
            self.logged.update(batch)
        self.entries = []
