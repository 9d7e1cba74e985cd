"""Paths inside a Ray job: relative output paths and a relative sqlite store are refused there.

Why refuse instead of resolving against some base: ``ray job submit --working-dir .`` starts the
driver in Ray's unpacked copy of the working dir (``<ray temp>/session_*/runtime_resources/
working_dir_files/_ray_pkg_*``). A relative ``runs/`` or ``sqlite:///mlflow.db`` would land in that
copy, which lives on one node, is not the submitter's checkout, and is deleted when Ray garbage-collects
the package; Ray Train workers and prep tasks on other nodes never see it. No base directory is right
on every cluster (a shared mount, object storage, a tracking server), so the user names it: an
absolute path on storage every node sees, or a storage / tracking-server URI. Outside a Ray job
(``make run``, ``python pipelines/full.py``) relative paths keep meaning "under the current directory".
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from clear.config import ConfigError
from clear.runs.store import check_runs_root, is_store_uri, uri_scheme
from clear.runs.tracking import resolve_tracking_uri

# Set by Ray's job supervisor on every entrypoint it starts (ray/_private/runtime_env/constants.py);
# its metadata carries the job's submission id.
JOB_CONFIG_ENV_VAR = "RAY_JOB_CONFIG_JSON_ENV_VAR"
# Where Ray unpacks a ``working_dir`` runtime env (ray/_private/runtime_env/working_dir.py).
WORKING_DIR_COPY_MARK = f"{os.sep}runtime_resources{os.sep}working_dir_files{os.sep}"
# Tracking URIs MLflow accepts without a scheme that are not file paths.
SCHEMELESS_TRACKING_URIS = frozenset({"databricks", "databricks-uc", "uc"})


def ray_job_submission_id(environ: Mapping[str, str] | None = None) -> str | None:
    """The submission id when this process is a Ray job's entrypoint (or its child), else None."""
    environ = os.environ if environ is None else environ
    raw = environ.get(JOB_CONFIG_ENV_VAR)
    if not raw:
        return None
    try:
        metadata = json.loads(raw).get("metadata") or {}
    except (ValueError, AttributeError):
        return "unknown"  # set, so a job supervisor started us, even if its format changed
    return str(metadata.get("job_submission_id") or "unknown")


def in_ray_working_dir_copy(cwd: str | os.PathLike[str] | None = None) -> bool:
    """Whether ``cwd`` (default: the current directory) is inside Ray's unpacked working_dir copy."""
    where = str(Path(os.getcwd() if cwd is None else cwd).resolve()) + os.sep
    return WORKING_DIR_COPY_MARK in where


def running_as_ray_job(environ: Mapping[str, str] | None = None, cwd: str | os.PathLike[str] | None = None) -> bool:
    """True for a Ray job driver: started by the job supervisor, or running in a working_dir copy."""
    return ray_job_submission_id(environ) is not None or in_ray_working_dir_copy(cwd)


def _is_relative_path(value: str) -> bool:
    return uri_scheme(value) is None and not os.path.isabs(value)  # "s3://b/x", "file:///abs": not relative


def relative_tracking_path(uri: str) -> str | None:
    """The relative file path a tracking URI points at (None for a server, a database or an absolute file).

    ``sqlite:///mlflow.db`` (three slashes) is relative, ``sqlite:////abs/mlflow.db`` absolute;
    ``file:mlruns``, ``file:./mlruns`` and a bare ``mlruns`` are relative, ``file:///abs`` is not.
    """
    if uri.startswith("sqlite:///"):
        path = uri[len("sqlite:///") :]
        return path if path and not path.startswith("/") else None
    if uri.startswith("file:"):
        rest = uri[len("file:") :]
        return None if rest.startswith("/") else rest or "."
    if uri in SCHEMELESS_TRACKING_URIS or ":" in uri.split("/", 1)[0] or os.path.isabs(uri):
        return None  # a named backend, any other "scheme:" (left to MLflow), or an absolute path
    return uri  # a bare relative path: MLflow's file store


def check_job_paths(
    named_paths: Mapping[str, str],
    tracking_uri: str,
    *,
    tracking_key: str = "tracking.tracking_uri",
    in_job: bool | None = None,
) -> None:
    """Inside a Ray job, refuse relative output paths and a relative file tracking store.

    ``named_paths`` maps each config key (full dotted name, e.g. ``prep.output_dir``) to its value as
    the user gave it, before a stage resolves it against the current directory. Pass only paths the
    run writes or reads (e.g. ``tracking.artifact_root`` only with a sqlite store: a tracking server
    keeps artifacts itself). ``in_job`` overrides the detection (``running_as_ray_job``). Outside a
    job this does nothing. Raises ``ConfigError`` naming the first offending key.
    """
    if not (running_as_ray_job() if in_job is None else in_job):
        return
    where = os.getcwd()
    for key, value in named_paths.items():
        if _is_relative_path(str(value)):
            raise ConfigError(
                f"config key '{key}': relative path {str(value)!r} in a Ray job would land in Ray's temporary "
                f"copy of the working dir ({where}); pass an absolute path on storage every node sees "
                f"(e.g. /mnt/shared/clear/{value})" + (" or a storage URI" if key.endswith("artifact_root") else "")
            )
    relative = relative_tracking_path(tracking_uri)
    if relative is not None:
        raise ConfigError(
            f"config key '{tracking_key}': {tracking_uri!r} is a file relative to the working dir, which in a "
            f"Ray job is Ray's temporary copy ({where}); pass an MLflow server URI (http://host:5000) or an "
            f"absolute sqlite:////path/to/{Path(relative).name or 'mlflow.db'}"
        )


def resolve_runs_root(value: str) -> str:
    """An absolute runs folder; an object-store URI as given (``clear.runs.store``)."""
    return value if is_store_uri(value) else str(Path(value).resolve())


def check_stage_paths(config: Any, prefix: str = "") -> None:
    """``check_job_paths`` for a stage config's outputs: ``runs_root`` and, with a sqlite store, the
    artifact root (a tracking server keeps artifacts itself). Call it before the paths are resolved."""
    tracking = config.tracking
    key = f"{prefix}tracking.tracking_uri"
    check_runs_root(f"{prefix}runs_root", str(config.runs_root))
    check_job_paths({f"{prefix}runs_root": config.runs_root}, tracking.tracking_uri, tracking_key=key)
    if str(tracking.tracking_uri).startswith("sqlite:"):  # (checked after the store itself, which names the fix)
        check_job_paths({f"{prefix}tracking.artifact_root": tracking.artifact_root}, tracking.tracking_uri)


def resolve_stage_paths(config: Any) -> None:
    """The last step of a stage config's ``validate``: ``check_stage_paths``, then ``runs_root`` and the
    tracking store made absolute, because Ray tasks and Train workers do not run in the driver's working
    directory (relative outputs would land in Ray's temporary copy of it)."""
    check_stage_paths(config)
    config.runs_root = resolve_runs_root(config.runs_root)
    config.tracking.tracking_uri = resolve_tracking_uri(config.tracking.tracking_uri)
    config.tracking.artifact_root = str(Path(config.tracking.artifact_root).resolve())
