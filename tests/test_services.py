"""Real services, run as users run them: a token-auth Ray head, `ray job submit`, an MLflow server, its UI.

One session fixture starts a local Ray head (`ray start --head` on loopback, token auth on, as on a
real cluster) and an MLflow tracking server on 127.0.0.1, submits ONE tiny `pipelines/ablate.py
action_space` job (2 arms x 1 training seed; prep and pretrain shared) with `ray job submit
--working-dir .`, and waits for it. Every test below reads that one job: its
status, its runs and their nesting through the server's REST API, its artifacts downloaded through
the server, the UI in headless Chromium (`make chromium`), and where its files went. Both services
are stopped in teardown, whatever happened. About 5-6 minutes on 2 cores.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import struct
import subprocess
import sys
import tempfile
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import psutil
import pytest
from service_helpers import free_port, stop_group, wait_http  # tests/service_helpers.py

pytestmark = pytest.mark.service  # every test reads the services fixture's Ray head, MLflow server and job

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the venv's `ray`, `mlflow` and `python`
JOB_TIMEOUT_S = 600
EXPERIMENT = "clear"  # tracking.experiment's default: where the job's runs go
SHARED_STAGE_RUNS = ("prep", "pretrain")  # nested under the ablation's parent run, shared by every arm
# One child run per (arm, seed), its finetune + evaluate under it. One training seed: the (arm, seed) nesting
# is the same with one, and each more seed costs two finetunes and two evaluations (about 100 s here).
ARMS, SEEDS = ("waypoint", "control"), (0,)
# Files a relative default would create (README `make clean`); a job must leave none in the checkout.
LOCAL_OUTPUTS = ("runs", "mlflow.db", "mlruns", "mlartifacts")
TINY = (  # the budgets of tests/test_main_jobs.py: the whole pipeline in about a minute
    "prep.num_routes=2",
    "prep.max_steps_per_route=30",
    "pretrain.epochs=1",
    "finetune.total_samples=128",
    "finetune.ppo.total_batch=64",
    "finetune.ppo.minibatch=16",
    "finetune.simulators.num_actors=1",  # one actor of 4 envs: less start-up than the 2 x 8 local default
    "finetune.simulators.envs_per_actor=4",
    "finetune.validation.every_samples=0",  # the validation curve is tested in tests/test_main_jobs.py
    "evaluate.simulators.num_actors=1",  # one route, one seed: one env drives; the 2 x 8 default starts 2 actors
    "evaluate.simulators.envs_per_actor=2",
    "evaluate.suites=[bench2drive]",
    "evaluate.route_limit=1",
    "evaluate.seeds=1",
    "ablation.seeds=1",
    "finetune.env.route_limits=short",  # as tests/shared_runs.py's TINY_PIPELINE (evaluate's env is finetune's)
)


def job_overrides(out: Path, mlflow_uri: str) -> list[str]:
    """The submitted job's overrides, in one place: tiny budgets, absolute outputs under ``out``,
    the MLflow server, and the driver joining the cluster it was submitted to."""
    where = [f"runs_root={out}", f"evaluate.heldout_log={out / 'heldout_log.jsonl'}"]
    return [*TINY, *where, f"tracking.tracking_uri={mlflow_uri}", "cluster.address=auto"]


def relative_job_overrides(mlflow_uri: str) -> list[str]:
    """A job left at the relative output defaults (runs/...): inside a Ray job it must be refused."""
    return [*TINY, f"tracking.tracking_uri={mlflow_uri}", "tracking.experiment=refused", "cluster.address=auto"]


def relative_store_overrides(out: Path) -> list[str]:
    """Absolute outputs but the relative local default store sqlite:///mlflow.db: refused too."""
    return job_overrides(out, "sqlite:///mlflow.db")


@dataclass
class Services:
    """The running head and server, and the one job submitted to them."""

    out: Path  # the job's output root (absolute, outside the checkout)
    ray_temp: Path  # the head's --temp-dir: its sessions, logs and unpacked working dirs
    token: str
    client_env: dict[str, str]  # what a CLI client needs: RAY_AUTH_MODE=token and the token's path
    dashboard: str  # http://127.0.0.1:<port>, the job submission address
    mlflow_uri: str  # http://127.0.0.1:<port>
    artifacts: Path  # the server's --artifacts-destination
    job_id: str
    job_returncode: int
    job_output: str  # what `ray job submit` printed (the job's logs, then its final status)
    checkout_before: str  # `git status` of LOCAL_OUTPUTS before the job

    def ray(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        """A `ray` CLI call as a user makes it, from the checkout, with the client env."""
        return subprocess.run(
            [str(BIN / "ray"), *args], cwd=ROOT, env=self.client_env, capture_output=True, text=True, timeout=timeout
        )

    def require_job(self) -> None:
        if self.job_returncode != 0:
            pytest.fail(
                f"the submitted job failed (ray job submit exit {self.job_returncode}):\n{self.job_output[-4000:]}"
            )


def checkout_outputs() -> str:
    """What git sees of LOCAL_OUTPUTS in the checkout (they are git-ignored, hence --ignored)."""
    return subprocess.run(
        ["git", "status", "--porcelain", "--ignored", "--untracked-files=all", "--", *LOCAL_OUTPUTS],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout


def kill_leftovers(mark: str) -> None:
    """Kill processes whose command line names this fixture's Ray temp dir (raylet-spawned workers)."""
    for process in psutil.process_iter(["pid", "cmdline"]):
        try:
            if any(mark in part for part in process.info["cmdline"] or ()):
                process.kill()
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass


@pytest.fixture(scope="module")
def services(tmp_path_factory) -> Iterator[Services]:
    tmp = tmp_path_factory.mktemp("services")
    # Ray's unix sockets live under --temp-dir and must stay below ~107 characters: a short folder.
    ray_temp = Path(tempfile.mkdtemp(prefix="clear-ray-", dir="/tmp"))
    token = secrets.token_hex(32)  # what `ray get-auth-token --generate` makes (256 random bits)
    token_file = tmp / "auth_token"
    token_file.write_text(token)
    token_file.chmod(0o600)
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_AUTH_TOKEN", "RAY_ADDRESS", "RAY_API_SERVER_ADDRESS")}
    env.update(
        PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}",  # the job's `python` is this venv's
        RAY_AUTH_MODE="token",  # conftest disables auth for the embedded test clusters; not here
        RAY_AUTH_TOKEN_PATH=str(token_file),
        RAY_USAGE_STATS_ENABLED="0",
        SDL_VIDEODRIVER="dummy",
    )
    head_env = {**env, "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}  # teardown: no 30 s drain
    gcs, dashboard, mlflow_port = free_port(), free_port(), free_port()
    head_log, server_log = tmp / "ray_head.log", tmp / "mlflow_server.log"
    artifacts = tmp / "mlflow_artifacts"
    head = server = None
    try:
        with head_log.open("w") as log:
            head = subprocess.Popen(
                [
                    str(BIN / "ray"),
                    "start",
                    "--head",
                    "--block",  # the process owns the node: SIGTERM to it stops exactly this head
                    "--node-ip-address=127.0.0.1",
                    f"--port={gcs}",
                    "--dashboard-host=127.0.0.1",
                    f"--dashboard-port={dashboard}",
                    # Defaults 10001 and 52365 collide with any other Ray head on this machine.
                    f"--ray-client-server-port={free_port()}",
                    f"--dashboard-agent-listen-port={free_port()}",
                    "--num-cpus=2",
                    "--include-dashboard=true",
                    '--resources={"sim": 2, "learner": 1}',  # the tags ClusterConfig places actors by
                    f"--temp-dir={ray_temp}",
                    "--disable-usage-stats",
                ],
                cwd=tmp,
                env=head_env,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        with server_log.open("w") as log:
            server = subprocess.Popen(
                [
                    str(BIN / "mlflow"),
                    "server",
                    "--host=127.0.0.1",
                    f"--port={mlflow_port}",
                    f"--backend-store-uri=sqlite:///{tmp / 'mlflow.db'}",
                    f"--artifacts-destination={artifacts}",  # served: clients up/download via the server
                    "--workers=1",
                ],
                cwd=tmp,
                # as infra/mlflow/mlflow-server.sh runs it: no server jobs, so no huey consumer processes
                env={**env, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        dashboard_url = f"http://127.0.0.1:{dashboard}"
        mlflow_uri = f"http://127.0.0.1:{mlflow_port}"
        wait_http(f"{dashboard_url}/api/version", head, head_log, "the Ray head", token=token)
        wait_http(f"{mlflow_uri}/health", server, server_log, "the MLflow server")

        out = tmp / "job_outputs"
        checkout_before = checkout_outputs()
        job_id = f"clear-services-{secrets.token_hex(4)}"
        submit = [str(BIN / "ray"), "job", "submit", "--address", dashboard_url, "--working-dir", "."]
        submit += ["--submission-id", job_id, "--", "python", "pipelines/ablate.py", "action_space"]
        submit += job_overrides(out, mlflow_uri)
        try:
            job = subprocess.run(submit, cwd=ROOT, env=env, capture_output=True, text=True, timeout=JOB_TIMEOUT_S)
            returncode, output = job.returncode, job.stdout + job.stderr
        except subprocess.TimeoutExpired as expired:
            printed = [
                part.decode() if isinstance(part, bytes) else part or "" for part in (expired.stdout, expired.stderr)
            ]
            returncode, output = -1, f"timed out after {JOB_TIMEOUT_S} s\n" + "".join(printed)
        yield Services(
            out=out,
            ray_temp=ray_temp,
            token=token,
            client_env=env,
            dashboard=dashboard_url,
            mlflow_uri=mlflow_uri,
            artifacts=artifacts,
            job_id=job_id,
            job_returncode=returncode,
            job_output=output,
            checkout_before=checkout_before,
        )
    finally:
        stop_group(head)
        stop_group(server)
        kill_leftovers(str(ray_temp))
        shutil.rmtree(ray_temp, ignore_errors=True)


def mlflow_client(services: Services):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=services.mlflow_uri)


def job_runs(services: Services) -> list:
    client = mlflow_client(services)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    assert experiment is not None, f"no experiment {EXPERIMENT!r} on the server {services.mlflow_uri}"
    return client.search_runs([experiment.experiment_id], max_results=1000)


def stage_run(runs: list, stage: str):
    """The one run a stage recorded (each stage's run carries a ``stage`` tag)."""
    found = [run for run in runs if run.data.tags.get("stage") == stage]
    assert len(found) == 1, f"expected one {stage!r} run, got {[r.info.run_name for r in found]}"
    return found[0]


# --- ray job submit on a token-auth head --------------------------------------------------------------


def test_job_succeeded_on_a_token_auth_head(services):
    services.require_job()
    status = services.ray("job", "status", "--address", services.dashboard, services.job_id)
    assert status.returncode == 0, status.stderr[-2000:]
    assert f"Job '{services.job_id}' succeeded" in status.stdout + status.stderr  # JobStatus.SUCCEEDED
    # Token auth is really on: without the token the dashboard refuses, with a wrong one the CLI does.
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(f"{services.dashboard}/api/jobs/", timeout=10)
    assert refused.value.code == 401
    wrong = subprocess.run(
        [str(BIN / "ray"), "job", "status", "--address", services.dashboard, services.job_id],
        cwd=ROOT,
        env={**services.client_env, "RAY_AUTH_TOKEN": "0" * 64},  # the env var outranks the token file
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert wrong.returncode != 0 and "succeeded" not in wrong.stdout
    assert "Invalid authentication token" in wrong.stderr


def test_the_job_left_no_files_in_the_checkout_or_in_rays_copy_of_it(services):
    services.require_job()
    assert checkout_outputs() == services.checkout_before
    unpacked = services.ray_temp.glob("session_*/runtime_resources/working_dir_files/_ray_pkg_*")
    copies = [path for path in unpacked if path.is_dir()]  # (beside each: its .zip.lock)
    assert copies, f"no unpacked working dir under {services.ray_temp}: was the job submitted with --working-dir?"
    for copy in copies:
        assert (copy / "pipelines" / "full.py").is_file()  # it is the checkout's copy
        assert not [name for name in LOCAL_OUTPUTS if (copy / name).exists()], f"relative outputs landed in {copy}"
    assert any(services.out.rglob("manifest.json")), f"the dataset is not under the absolute {services.out}"


# --- the MLflow tracking server, read back through its REST API ----------------------------------------


def test_the_jobs_runs_are_on_the_tracking_server(services):
    services.require_job()
    runs = job_runs(services)
    assert all(run.info.status == "FINISHED" for run in runs), [(r.info.run_name, r.info.status) for r in runs]
    stage_run(runs, "pretrain")
    finetunes = [run for run in runs if run.data.tags.get("stage") == "finetune"]
    assert len(finetunes) == len(ARMS) * len(SEEDS), [r.info.run_name for r in finetunes]
    for finetune in finetunes:
        assert finetune.data.metrics, "a finetune run logged no metrics"
        assert finetune.data.params.get("total_samples") == "128"  # this job's config, not another's
        assert finetune.data.params.get("cluster.address") == "auto"  # the driver joined the head it was sent to
    spaces = sorted(run.data.params.get("policy.action_space") for run in finetunes)
    assert spaces == sorted(ARMS * len(SEEDS))


def test_runs_are_nested_parent_arm_seed_stage(services):
    services.require_job()
    runs = job_runs(services)
    by_id = {run.info.run_id: run for run in runs}
    roots = [run for run in runs if "mlflow.parentRunId" not in run.data.tags]
    assert len(roots) == 1, f"expected one parent run, got top-level runs {[r.info.run_name for r in roots]}"
    parent = roots[0]
    assert parent.data.tags.get("ablation") == "action_space"
    for run in runs:
        if run is not parent:  # every other run names a run of this experiment as its parent
            assert run.data.tags.get("mlflow.parentRunId") in by_id, run.info.run_name
    for stage in SHARED_STAGE_RUNS:
        child = stage_run(runs, stage)
        assert child.data.tags.get("mlflow.parentRunId") == parent.info.run_id, f"{stage} is not under the parent"
    arms = [run for run in runs if run.data.tags.get("stage") == "ablation-arm"]
    assert sorted((r.data.tags["arm"], int(r.data.tags["seed"])) for r in arms) == sorted(
        (arm, seed) for arm in ARMS for seed in SEEDS
    )
    for arm in arms:
        assert arm.data.tags["mlflow.parentRunId"] == parent.info.run_id and arm.data.tags["ablation"] == "action_space"
        nested = sorted(
            r.data.tags.get("stage") for r in runs if r.data.tags.get("mlflow.parentRunId") == arm.info.run_id
        )
        assert nested == ["evaluate", "finetune"], (arm.info.run_name, nested)
        assert "bench2drive/driving_score" in arm.data.metrics  # the compare view's column
    # The comparison on the parent: table, CSVs and plot, downloadable through the server.
    client = mlflow_client(services)
    listed = {item.path for folder in ("tables", "plots") for item in client.list_artifacts(parent.info.run_id, folder)}
    assert {
        "tables/ablation.md",
        "tables/ablation.csv",
        "tables/ablation_differences.csv",
        "plots/ablation.png",
    } <= listed
    table = Path(
        client.download_artifacts(parent.info.run_id, "tables/ablation.md", str(services.out / "dl"))
    ).read_text()
    for row in (*ARMS, "IL", "expert"):
        assert f"| {row} " in table, table
    assert f"{ARMS[0]}/bench2drive/driving_score_mean" in parent.data.metrics


def test_checkpoints_download_through_the_server(services, tmp_path):
    services.require_job()
    client = mlflow_client(services)
    pretrain = stage_run(job_runs(services), "pretrain")
    # Proxied artifacts: the client holds no path into the server's storage, only the server's URI.
    assert pretrain.info.artifact_uri.startswith("mlflow-artifacts:"), pretrain.info.artifact_uri
    listed = [item.path for item in client.list_artifacts(pretrain.info.run_id, "checkpoints")]
    assert "checkpoints/vla.pt" in listed, listed
    downloaded = Path(client.download_artifacts(pretrain.info.run_id, "checkpoints/vla.pt", str(tmp_path)))
    digest = hashlib.sha256(downloaded.read_bytes()).hexdigest()
    written = {hashlib.sha256(p.read_bytes()).hexdigest() for p in services.out.rglob("vla.pt")}
    assert digest in written, "the downloaded checkpoint is none of the vla.pt files the job wrote"
    assert any(services.artifacts.rglob("vla.pt")), "the server did not store the artifact in its destination"
    from clear.models.checkpoint import load_checkpoint

    model, _, _ = load_checkpoint(downloaded)  # rebuilds from the config stored inside it
    assert sum(p.numel() for p in model.parameters()) > 0


# --- the MLflow UI in headless Chromium -------------------------------------------------------------


def chromium() -> str:
    found = shutil.which("chromium")
    assert found, "Debian's chromium is not installed: run `make chromium` (the `make test` target does)"
    return found


def test_the_ui_runs_table_renders_the_top_level_runs(services, tmp_path):
    services.require_job()
    runs = job_runs(services)
    experiment_id = runs[0].info.experiment_id
    url = f"{services.mlflow_uri}/#/experiments/{experiment_id}/runs"  # the GenAI view is the default
    page = subprocess.run(
        [
            chromium(),
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--virtual-time-budget=15000",
            "--dump-dom",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert page.returncode == 0, page.stderr[-2000:]
    for run in runs:
        if "mlflow.parentRunId" not in run.data.tags:  # children are folded under their parent
            link = f'href="#/experiments/{experiment_id}/runs/{run.info.run_id}"'
            assert re.search(re.escape(link) + r"[^>]*>\s*<span[^>]*>" + re.escape(run.info.run_name), page.stdout), (
                f"run {run.info.run_name!r} ({run.info.run_id}) is not in the rendered runs table"
            )


def test_the_screenshot_script_renders_every_run_with_parents_expanded(services, tmp_path):
    services.require_job()
    chromium()
    shot = tmp_path / "mlflow_runs.png"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "mlflow_ui_screenshot.py"), "--tracking-uri", services.mlflow_uri]
        + ["--experiment", EXPERIMENT, "--out", str(shot)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    stored = {run.info.run_id: run.info.run_name for run in job_runs(services)}
    assert report["rendered_runs"] == stored  # every run, children included, under its own name
    header = shot.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    assert struct.unpack(">II", header[16:24]) == (1600, 900)


# --- the path rule inside a Ray job (clear/runs/job_paths.py) --------------------------------------


def submit_refused(services: Services, overrides: list[str], timeout: float = 240) -> str:
    """Submit a job like the fixture's, assert it FAILED, return its logs."""
    job_id = f"clear-refused-{secrets.token_hex(4)}"
    try:
        services.ray(
            *("job", "submit", "--address", services.dashboard, "--working-dir", ".", "--submission-id", job_id),
            *("--", "python", "pipelines/ablate.py", "action_space", *overrides),
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        services.ray("job", "stop", "--address", services.dashboard, job_id)
        pytest.fail(f"the job was not refused within {timeout:.0f} s: it ran")
    status = services.ray("job", "status", "--address", services.dashboard, job_id)
    assert f"Job '{job_id}' failed" in status.stdout + status.stderr, status.stdout[-2000:]
    assert "exit code 2" in status.stdout  # stage_main's exit status for a config error
    return services.ray("job", "logs", "--address", services.dashboard, job_id).stdout


def test_a_job_with_relative_paths_is_refused_with_one_line(services, tmp_path):
    services.require_job()
    logs = submit_refused(services, relative_job_overrides(services.mlflow_uri))
    assert re.search(r"ablate\.py: config error: config key '[a-z_.]+': relative path '[^']+' in a Ray job", logs), (
        logs[-3000:]
    )
    assert "Traceback" not in logs
    logs = submit_refused(services, relative_store_overrides(tmp_path / "out"))
    assert "config error: config key 'tracking.tracking_uri': 'sqlite:///mlflow.db' is a file relative" in logs
    assert "Traceback" not in logs
    assert not (tmp_path / "out").exists()  # refused before any work
