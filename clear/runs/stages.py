"""Stage identity and the run folder it owns: a rerun never returns another config's result, and two
runs never write into one folder.

Identity: ``clear.runs.identity`` (the stage's resolved config and its inputs' content hashes); a changed
config or a rebuilt input is a new identity, so a new folder, Ray Train run and MLflow run.

Layout, ``<runs_root>/<stage>/<identity>/``:

    .lock          flock'd by the run in progress, naming it (``clear.runs.folder_lock``)
    run.json       the stage's MLflow run (id, tracking URI): a resumed stage reopens that run
    complete.json  written last, atomically: the outputs and the SHA-256 and size of each of their files
    ...            the stage's own files (Ray Train storage in ray_train/, vla.pt, dataset shards)

An object-store ``runs_root`` (``s3://...``): the same layout in this node's cache of the store, each
completed folder published there and fetched from there by a node that lacks it
(``clear.runs.store``); Ray Train's storage is in the store.

``<runs_root>/<stage>/latest`` is a relative symlink to the identity that last completed or was reused
(replaced atomically), so ``runs/pretrain/latest/vla.pt`` is always a finished checkpoint.

``StageRun.open`` decides, holding the lock:

- complete.json there and every file matches it -> reused, nothing runs; under a pipeline parent a
  child run tagged ``reused=true``, ``reused_from=<the FINISHED run>`` records the reuse;
- complete.json there but a file is missing or changed, or ``force`` -> rebuilt: the folder is emptied
  first, so nothing the old run left survives (stale shards, old Ray Train checkpoints);
- run.json there but no complete.json -> an attempt that was killed or failed: its MLflow run is
  reopened (status RUNNING again, metrics continue) and its files stay, so Ray Train resumes from
  the latest checkpoint in ray_train/;
- nothing there -> a new MLflow run.

Folders of the same stage whose attempt died (lock free, no complete.json, MLflow run still RUNNING)
are closed as KILLED by the next run of that stage, so no run stays RUNNING forever.

A stage adopts all this by being a ``clear.runs.recipe.Recipe``: ``run_stage`` opens, completes and
closes its ``StageRun``; ``full.py`` passes ``StageOptions(force=..., parent_run_id=...)``.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import sys
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mlflow.exceptions import MlflowException

from clear.atomic import write_json_atomic
from clear.config import StageInputError
from clear.data.shards import sha256_file
from clear.runs.folder_lock import LOCK_FILE, FolderLock, try_flock
from clear.runs.store import (
    COMPLETE_FILE,
    TRAIN_STORAGE,
    StoreMismatchError,
    open_store,
    read_marker,
    scrub,
    verify_outputs,
)
from clear.runs.tracking import PARENT_TAG, Tracker

RUN_FILE = "run.json"
LATEST = "latest"


@dataclass(frozen=True)
class StageOptions:
    """How a caller (``full.py``, a stage's command line) runs a stage; not part of its identity."""

    force: bool = False  # rebuild even if a verified result exists (the folder is emptied first)
    parent_run_id: str | None = None  # MLflow run to nest this stage's run under (the pipeline's)


@dataclass(frozen=True)
class StageResult:
    """What a finished (or reused) stage hands over: its folder, outputs and MLflow run."""

    stage: str
    identity: str
    folder: Path
    mlflow_run_id: str  # this run's record: the run that made the outputs, or the child noting reuse
    outputs: dict[str, Path] = field(default_factory=dict)
    reused_from: str | None = None  # the FINISHED run whose outputs were reused (None: made now)
    metrics: dict[str, float] = field(default_factory=dict)  # the producer run's latest values (run_stage)

    @property
    def producer_run_id(self) -> str:
        """The run that made the outputs (and holds their metrics)."""
        return self.reused_from or self.mlflow_run_id


def _read_json(path: Path) -> dict[str, Any]:
    try:
        payload = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return payload if isinstance(payload, dict) else {}


class StageRun:
    """One stage identity's folder, held for the length of one run (see the module docstring).

    ``reuse=False`` (the pipeline's own record): a completed folder starts a new run instead of being
    reused; an incomplete one still resumes.
    """

    def __init__(
        self,
        runs_root: str | Path,
        stage: str,
        identity: str,
        tracker: Tracker,
        options: StageOptions | None = None,
        *,
        reuse: bool = True,
        label: str | None = None,
    ):
        self.stage, self.identity, self.tracker = stage, identity, tracker
        self.options = options or StageOptions()
        self.reuse = reuse
        # An object-store runs_root: this folder is the node's cache of it, published on completion.
        self.store = open_store(runs_root)
        self.stage_dir = (self.store.cache if self.store is not None else Path(runs_root).resolve()) / stage
        self.folder = self.stage_dir / identity
        self.run_name = f"{stage}-{identity}"  # the Ray Train run name (its storage folder: what resumes it)
        # What the MLflow UI shows: what the run is ("finetune waypoint 8k seed 0"); the identity is a tag.
        self.label = label or self.run_name
        self.resumed = False  # an earlier attempt's MLflow run was reopened
        self.result: StageResult | None = None
        self._folder_lock = FolderLock(self.folder, f"{stage} {identity}")
        self._started = False  # this StageRun started or reopened the MLflow run (and must end it)

    # -- the lock -----------------------------------------------------------------------------------
    def _lock(self) -> None:
        if self.stage_dir.exists() and not self.stage_dir.is_dir():
            raise StageInputError(f"{self.stage_dir} is a file, not a folder of {self.stage} runs: move it away")
        self._folder_lock.acquire()
        self._write_holder()

    def _write_holder(self) -> None:
        self._folder_lock.write_holder(self.tracker.run_id if self._started else None)

    # -- opening --------------------------------------------------------------------------------------
    def open(self, params: Mapping[str, Any], tags: Mapping[str, str] | None = None) -> StageResult | None:
        """Lock the folder, then: the verified cached result (nothing to run), or None once the folder
        is ready (emptied for a rebuild, kept for a resume) and the MLflow run started or reopened.

        A ``StageBusyError`` if another process holds this identity; nothing is changed then.
        """
        self._lock()
        try:  # a store URI's secret (s3://KEY:SECRET@...) never reaches MLflow
            return self._open(scrub(dict(params)), scrub(dict(tags or {})))
        except BaseException:
            self.close("FAILED")
            raise

    def _open(self, params: Mapping[str, Any], tags: dict[str, str]) -> StageResult | None:
        marker = read_marker(self.folder)
        fresh_because = None
        if self.options.force:
            fresh_because = "forced"
        elif marker is not None and not self.reuse:
            fresh_because = "new attempt after a completed one"
        elif self.store is not None and self.reuse:
            fetched, fresh_because = self._from_store(marker)
            if fetched is not None:
                return self._reuse(fetched, params, tags)
        elif marker is not None:
            problem = verify_outputs(self.folder, marker)
            if problem is None:
                return self._reuse(marker, params, tags)
            fresh_because = f"outputs failed verification: {problem}"
        if fresh_because is not None:
            if "verification" in fresh_because:
                print(f"{self.stage}: {self.run_name} is rebuilt: {fresh_because}", file=sys.stderr)
            self.clear()
            (self.folder / RUN_FILE).unlink(missing_ok=True)
            tags["fresh_because"] = fresh_because
        self._close_orphans()
        tags.update(stage=self.stage, stage_identity=self.identity)
        parent = self.options.parent_run_id
        previous = _read_json(self.folder / RUN_FILE)
        if not previous and self.store is not None:  # an attempt another node (or a wiped cache) left
            previous = self.store.read_json(self.folder / RUN_FILE) or {}
        previous_id = previous.get("mlflow_run_id")
        if previous_id and previous.get("tracking_uri") == self.tracker.uri and self.tracker.status(previous_id):
            old_parent = self.tracker.tags(previous_id).get(PARENT_TAG)
            if parent is not None and old_parent != parent:
                tags.update({PARENT_TAG: parent, "previous_parent_run_id": str(old_parent)})
            attempts = int(self.tracker.tags(previous_id).get("attempts", "1")) + 1
            self.tracker.reopen(previous_id, {**tags, "attempts": str(attempts)})
            self.resumed = True
            print(
                f"{self.stage}: resuming {self.run_name} (MLflow run {previous_id}, attempt {attempts})",
                file=sys.stderr,
            )
        else:
            if previous_id:  # recorded in another tracking store, or deleted there: link it, start anew
                tags.update(previous_mlflow_run_id=previous_id, previous_tracking_uri=str(previous.get("tracking_uri")))
            if parent is not None:
                tags[PARENT_TAG] = parent
            self.tracker.start(self.label, params, {**tags, "attempts": "1"})
        self._started = True
        record = {
            "mlflow_run_id": self.tracker.active_run_id,
            "tracking_uri": self.tracker.uri,
            "experiment": self.tracker.experiment,
            "stage": self.stage,
            "identity": self.identity,
        }
        write_json_atomic(self.folder / RUN_FILE, record)
        if self.store is not None:  # so a rerun on another node reopens this run and resumes its checkpoints
            self.store.put_json(self.folder / RUN_FILE, record)
        self._write_holder()
        return None

    def _from_store(self, marker: dict[str, Any] | None) -> tuple[dict[str, Any] | None, str | None]:
        """An object-store runs_root: (a verified marker to reuse, or None and why to rebuild, or None and
        None: resume or start). The store's copy is the reference: the cache's is reused only while it is
        the same build (published again if the store lost it); otherwise the store's is fetched, file by
        file checked (completed on another node, rebuilt there, or this node's cache was wiped)."""
        assert self.store is not None
        published = self.store.read_marker(self.folder)
        problem = None
        if marker is not None:
            problem = verify_outputs(self.folder, marker)
            if problem is None and published is None:
                self.store.publish(self.folder, marker)
                return marker, None
            if problem is None and published == marker:
                return marker, None
        if published is None:
            return None, None if problem is None else f"outputs failed verification: {problem}"
        try:
            fetched = self.store.fetch(self.folder)
        except StoreMismatchError as error:
            return None, f"published outputs failed verification: {error}"
        if fetched is None:  # deleted from the store since it was read
            return None, None if problem is None else f"outputs failed verification: {problem}"
        return fetched, None

    def _reuse(self, marker: Mapping[str, Any], params: Mapping[str, Any], tags: dict[str, str]) -> StageResult:
        producer = str(marker.get("mlflow_run_id", ""))
        status = self.tracker.status(producer) if producer else None
        if status == "RUNNING":  # killed after writing complete.json, before ending its run
            self.tracker.client.set_terminated(producer, "FINISHED")
        outputs = {name: (self.folder / relative).resolve() for name, relative in marker["outputs"].items()}
        parent = self.options.parent_run_id
        run_id = producer
        # A parent reopened after a kill may already hold the record of these outputs (the run that made
        # them, or a child noting their reuse): one record per stage and parent.
        recorded = [] if parent is None else self._records_under(parent, producer)
        if recorded:
            run_id = recorded[0]
            self.tracker.run_id = run_id
        elif parent is not None:
            run_id = self.tracker.start(
                f"{self.label} (reused)",
                params,
                {
                    **tags,
                    "stage": self.stage,
                    "stage_identity": self.identity,
                    PARENT_TAG: parent,
                    "reused": "true",
                    "reused_from": producer,
                    **{f"output.{name}": str(path) for name, path in outputs.items()},
                },
            )
            self.tracker.end("FINISHED")
        else:
            self.tracker.run_id = producer
        self._point_latest()
        print(f"{self.stage}: reusing {self.folder} (verified; made by MLflow run {producer})", file=sys.stderr)
        self.result = StageResult(self.stage, self.identity, self.folder, run_id, outputs, reused_from=producer)
        return self.result

    def _records_under(self, parent: str, producer: str) -> list[str]:
        """FINISHED runs nested under ``parent`` that are ``producer`` or note reusing its outputs."""
        candidates = self.tracker.find_runs(
            f"tags.`{PARENT_TAG}` = '{parent}' and tags.stage = '{self.stage}' and "
            f"tags.stage_identity = '{self.identity}' and attributes.status = 'FINISHED'"
        )
        return [run for run in candidates if run == producer or self.tracker.tags(run).get("reused_from") == producer]

    def _close_orphans(self) -> None:
        """Mark KILLED the still-RUNNING MLflow runs of this stage's other folders whose process died."""
        for sibling in sorted(self.stage_dir.iterdir()):
            if sibling == self.folder or sibling.is_symlink() or not sibling.is_dir():
                continue
            record = _read_json(sibling / RUN_FILE)
            run_id = record.get("mlflow_run_id")
            lock = sibling / LOCK_FILE
            if not run_id or record.get("tracking_uri") != self.tracker.uri or (sibling / COMPLETE_FILE).exists():
                continue
            if not lock.exists():
                continue
            fd = os.open(lock, os.O_RDONLY)
            try:
                if not try_flock(fd, fcntl.LOCK_SH):
                    continue  # alive
                try:
                    if self.tracker.status(run_id) == "RUNNING":
                        client = self.tracker.client
                        client.set_tag(run_id, "closed_as_orphan_by", self.run_name)
                        client.set_terminated(run_id, "KILLED")
                except MlflowException:
                    pass  # best effort: a store hiccup must not stop this stage
            finally:
                os.close(fd)

    # -- the folder -------------------------------------------------------------------------------------
    def clear(self) -> None:
        """Remove what an earlier attempt left in the folder (its lock and MLflow record stay), and in the
        store its published copy and Ray Train checkpoints."""
        (self.folder / COMPLETE_FILE).unlink(missing_ok=True)  # first: a half-cleared folder is never "complete"
        if self.store is not None:
            self.store.clear(self.folder)
        for child in self.folder.iterdir():
            if child.name in (LOCK_FILE, RUN_FILE):
                continue
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()

    def _point_latest(self) -> None:
        link = self.stage_dir / LATEST
        if link.exists() and not link.is_symlink():
            raise StageInputError(f"{link} is not a symlink (it points at the last {self.stage} run): move it away")
        staging = self.stage_dir / f".{LATEST}.{os.getpid()}"
        staging.unlink(missing_ok=True)
        os.symlink(self.identity, staging)  # relative: the runs folder can move
        os.replace(staging, link)

    # -- closing ------------------------------------------------------------------------------------------
    def complete(
        self, outputs: Mapping[str, Path], files: Iterable[Path] | None = None, published: Iterable[Path] = ()
    ) -> StageResult:
        """Record the outputs (``files``: what to checksum; default the outputs that are files), end the
        MLflow run FINISHED, point ``latest`` here. The outputs must lie inside the folder. ``published``:
        files a task already uploaded to the store and the caller checked, so they are not uploaded again."""
        outputs = {name: Path(path).resolve() for name, path in outputs.items()}
        files = (
            [Path(p).resolve() for p in files] if files is not None else [p for p in outputs.values() if p.is_file()]
        )
        folder = self.folder.resolve()
        marker = {
            "stage": self.stage,
            "identity": self.identity,
            "mlflow_run_id": self.tracker.active_run_id,
            "finished_unix": time.time(),
            "outputs": {name: str(path.relative_to(folder)) for name, path in outputs.items()},
            "files": {
                str(path.relative_to(folder)): {"sha256": sha256_file(path), "bytes": path.stat().st_size}
                for path in files
            },
        }
        self.tracker.set_tags({f"output.{name}": str(path) for name, path in outputs.items()})
        if self.store is not None:  # before the local marker: a failed upload leaves the stage incomplete
            skip = {str(Path(p).resolve().relative_to(folder)) for p in published}
            self.store.publish(self.folder, marker, skip=skip)
        write_json_atomic(self.folder / COMPLETE_FILE, marker)
        self.tracker.end("FINISHED")
        self._started = False
        self._point_latest()
        self.result = StageResult(self.stage, self.identity, self.folder, self.tracker.active_run_id, outputs)
        return self.result

    def train_storage(self) -> tuple[str, Any]:
        """Ray Train's ``storage_path`` and ``storage_filesystem`` for this stage: ``ray_train/`` in the
        folder (filesystem None: local), or in the store for an object-store runs_root."""
        if self.store is not None:
            return self.store.train_storage(self.folder)
        return str(self.folder / TRAIN_STORAGE), None

    def close(self, status: str = "FAILED") -> None:
        """End the MLflow run with ``status`` unless it completed or was reused; release the lock."""
        try:
            if self._started:
                self._started = False
                self.tracker.end(status)
        finally:
            self._folder_lock.release()
