"""The path rule for Ray jobs (clear/runs/job_paths.py); the real `ray job submit` is in test_services.py."""

import json
from pathlib import Path

import pytest

from clear.config import ConfigError
from clear.runs.job_paths import (
    JOB_CONFIG_ENV_VAR,
    check_job_paths,
    in_ray_working_dir_copy,
    ray_job_submission_id,
    relative_tracking_path,
    resolve_runs_root,
    running_as_ray_job,
)
from clear.runs.store import check_runs_root

JOB_ENV = {JOB_CONFIG_ENV_VAR: json.dumps({"runtime_env": {}, "metadata": {"job_submission_id": "raysubmit_abc"}})}
RAY_COPY = "/tmp/ray/session_2026/runtime_resources/working_dir_files/_ray_pkg_0123abcd"


def test_a_job_driver_is_recognised_by_the_supervisor_env_or_the_unpacked_working_dir(tmp_path):
    assert ray_job_submission_id(JOB_ENV) == "raysubmit_abc"
    assert ray_job_submission_id({JOB_CONFIG_ENV_VAR: "not json"}) == "unknown"  # still set by a supervisor
    assert ray_job_submission_id({}) is None
    assert in_ray_working_dir_copy(RAY_COPY) and in_ray_working_dir_copy(RAY_COPY + "/pipelines")
    assert not in_ray_working_dir_copy(tmp_path)
    assert running_as_ray_job(JOB_ENV, tmp_path)
    assert running_as_ray_job({}, RAY_COPY)
    assert not running_as_ray_job({}, tmp_path)


@pytest.mark.parametrize(
    ("uri", "relative"),
    [
        ("sqlite:///mlflow.db", "mlflow.db"),
        ("sqlite:///runs/mlflow.db", "runs/mlflow.db"),
        ("sqlite:////abs/mlflow.db", None),
        ("file:mlruns", "mlruns"),
        ("file:./mlruns", "./mlruns"),
        ("file:///abs/mlruns", None),
        ("file:/abs/mlruns", None),
        ("mlruns", "mlruns"),
        ("/abs/mlruns", None),
        ("http://127.0.0.1:5000", None),
        ("https://mlflow.example.org", None),
        ("postgresql://user@db/mlflow", None),
        ("databricks", None),
    ],
)
def test_relative_tracking_path_tells_a_relative_file_store_from_everything_else(uri, relative):
    assert relative_tracking_path(uri) == relative


def test_inside_a_job_a_relative_output_path_is_refused_naming_its_key():
    with pytest.raises(ConfigError) as error:
        check_job_paths(
            {"prep.output_dir": "/shared/runs/data", "pretrain.output_dir": "runs/pretrain"},
            "http://127.0.0.1:5000",
            in_job=True,
        )
    message = str(error.value)
    assert message.startswith("config key 'pretrain.output_dir': relative path 'runs/pretrain' in a Ray job")
    assert "absolute path" in message and "\n" not in message


def test_inside_a_job_a_relative_sqlite_store_is_refused_naming_the_tracking_key():
    with pytest.raises(ConfigError) as error:
        check_job_paths({"prep.output_dir": "/shared/runs/data"}, "sqlite:///mlflow.db", in_job=True)
    message = str(error.value)
    assert message.startswith("config key 'tracking.tracking_uri': 'sqlite:///mlflow.db' is a file relative")
    assert "http://host:5000" in message and "sqlite:////path/to/mlflow.db" in message and "\n" not in message
    with pytest.raises(ConfigError, match="config key 'full.tracking.uri'"):
        check_job_paths({}, "mlruns", tracking_key="full.tracking.uri", in_job=True)


def test_inside_a_job_absolute_paths_and_server_or_absolute_stores_pass():
    for uri in ("http://127.0.0.1:5000", "sqlite:////shared/mlflow.db", "postgresql://db/mlflow"):
        check_job_paths({"prep.output_dir": "/shared/runs/data", "x.storage": "s3://bucket/runs"}, uri, in_job=True)


def test_outside_a_job_relative_paths_keep_meaning_the_current_directory(monkeypatch, tmp_path):
    monkeypatch.delenv(JOB_CONFIG_ENV_VAR, raising=False)
    monkeypatch.chdir(tmp_path)
    check_job_paths({"prep.output_dir": "runs/data"}, "sqlite:///mlflow.db")  # detected: not a job
    check_job_paths({"prep.output_dir": "runs/data"}, "sqlite:///mlflow.db", in_job=False)


def test_detection_uses_the_process_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(JOB_CONFIG_ENV_VAR, JOB_ENV[JOB_CONFIG_ENV_VAR])
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="config key 'prep.output_dir'"):
        check_job_paths({"prep.output_dir": "runs/data"}, "http://127.0.0.1:5000")


def test_the_runs_folder_is_a_path_or_an_object_store_uri():
    # A URI of another scheme used to become a local folder named "ftp:/host/clear" under the working directory.
    for uri in ("s3://bucket/clear", "gs://bucket/runs", "hdfs://namenode/clear", "s3://KEY:SECRET@bucket/x"):
        check_runs_root("finetune.runs_root", uri)
        assert resolve_runs_root(uri) == uri
    with pytest.raises(ConfigError, match=r"'runs_root': 'file:///mnt/clear' is a URI; pass the plain path '/mnt"):
        check_runs_root("runs_root", "file:///mnt/clear")
    with pytest.raises(
        ConfigError, match=r"config key 'finetune.runs_root': 'ftp://user:\*\*\*@host/x' has the scheme 'ftp'"
    ):
        check_runs_root("finetune.runs_root", "ftp://user:pw@host/x")  # the password is not echoed
    check_runs_root("runs_root", "/mnt/clear/runs")
    check_runs_root("runs_root", "runs")  # relative paths are check_job_paths' business
    assert resolve_runs_root("runs") == str(Path("runs").resolve())
