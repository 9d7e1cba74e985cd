"""MLflow at scale, for real: infra/mlflow/mlflow-server.sh on a PostgreSQL backend store, a small pipeline
logging to it, its runs read back through the server and found in PostgreSQL's tables.

The fixture starts its own PostgreSQL (Debian's postgresql-15 binaries: `make test` installs them where
they are missing) in a temporary folder, as the unprivileged user ``nobody`` when the tests run as root
(PostgreSQL refuses to run as root, and CI runs as root), on 127.0.0.1 and a free port, asking every client
for a password (scram-sha-256). The server reads it from the file ``PGPASSFILE`` names, as
infra/mlflow/mlflow.env.example sets it up. About 30 s.
"""

from __future__ import annotations

import os
import pwd
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from service_helpers import free_port, stop_group, wait_http  # tests/service_helpers.py

ROOT = Path(__file__).resolve().parents[1]
SERVER_SCRIPT = ROOT / "infra" / "mlflow" / "mlflow-server.sh"
BIN = Path(sys.executable).parent
INITDB = shutil.which("initdb") or "/usr/lib/postgresql/15/bin/initdb"
PG_BIN = Path(INITDB).resolve().parent  # pg_ctl and createdb beside initdb
PG_USER = "nobody"

pytestmark = pytest.mark.skipif(
    not (PG_BIN / "pg_ctl").exists(), reason=f"no PostgreSQL server binaries at {PG_BIN} (make test installs them)"
)


def as_pg_user() -> list[str]:
    """The command prefix that runs a PostgreSQL program as a non-root user (none if we are not root)."""
    if os.geteuid() != 0:
        return []
    return ["setpriv", f"--reuid={PG_USER}", f"--regid={pwd.getpwnam(PG_USER).pw_gid}", "--clear-groups", "--"]


def pg(program: str, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    command = [*as_pg_user(), str(PG_BIN / program), *args]
    return subprocess.run(command, capture_output=True, text=True, check=True, env=env)


@dataclass
class Store:
    root: Path
    db_uri: str  # postgresql://mlflow@127.0.0.1:<port>/mlflow: no password in it
    passfile: Path  # libpq's password file holding it (mode 0600)
    tracking_uri: str  # http://127.0.0.1:<port> of infra/mlflow/mlflow-server.sh
    artifacts: Path


def server_env(**values: str) -> dict[str, str]:
    return {**os.environ, "MLFLOW": str(BIN / "mlflow"), **values}


@pytest.fixture(scope="module")
def store() -> Iterator[Store]:
    # Under /tmp (mode 1777), not pytest's tmp_path: nobody cannot enter root's 0700 pytest folders.
    root = Path(tempfile.mkdtemp(prefix="clear-pg-"))
    if os.geteuid() == 0:
        user = pwd.getpwnam(PG_USER)
        os.chown(root, user.pw_uid, user.pw_gid)
    data, pg_port, server, log = root / "data", free_port(), None, root / "mlflow-server.log"
    password, passfile, pwfile = secrets.token_hex(16), root / "mlflow.pgpass", root / "initdb.pw"
    pwfile.write_text(password + "\n")
    passfile.write_text(f"127.0.0.1:{pg_port}:*:mlflow:{password}\n")
    passfile.chmod(0o600)  # libpq ignores a password file others can read
    if os.geteuid() == 0:
        for path in (pwfile, passfile):
            os.chown(path, user.pw_uid, user.pw_gid)
    started = False
    try:
        pg("initdb", "-D", str(data), "-U", "mlflow", "--auth=scram-sha-256", f"--pwfile={pwfile}", "-E", "UTF8")
        options = f"-h 127.0.0.1 -p {pg_port} -k {root}"  # loopback only; the socket in our folder
        pg("pg_ctl", "-D", str(data), "-l", str(root / "postgres.log"), "-w", "-o", options, "start")
        started = True
        with_password = {**os.environ, "PGPASSFILE": str(passfile)}
        pg("createdb", "-h", "127.0.0.1", "-p", str(pg_port), "-U", "mlflow", "mlflow", env=with_password)
        db_uri = f"postgresql://mlflow@127.0.0.1:{pg_port}/mlflow"
        artifacts, port = root / "artifacts", free_port()
        env = server_env(
            MLFLOW_BACKEND_STORE_URI=db_uri,
            MLFLOW_ARTIFACTS_DESTINATION=str(artifacts),
            MLFLOW_HOST="127.0.0.1",
            MLFLOW_PORT=str(port),
            MLFLOW_WORKERS="1",
            PGPASSFILE=str(passfile),
        )
        with log.open("w") as out:
            server = subprocess.Popen(
                ["bash", str(SERVER_SCRIPT)], env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
        tracking_uri = f"http://127.0.0.1:{port}"
        wait_http(f"{tracking_uri}/health", server, log, "the MLflow server on PostgreSQL", timeout=120)
        yield Store(root, db_uri, passfile, tracking_uri, artifacts)
    finally:
        stop_group(server)
        if started:
            pg("pg_ctl", "-D", str(data), "-m", "fast", "-w", "stop")
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def prep_run(store: Store):
    """A small prep stage logged to the server: its MLflow run."""
    from mlflow.tracking import MlflowClient

    command = [
        sys.executable,
        "pipelines/prep.py",
        "num_routes=2",
        "max_steps_per_route=30",
        f"runs_root={store.root / 'runs'}",
        f"tracking.tracking_uri={store.tracking_uri}",
        "tracking.experiment=postgres-check",
    ]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    client = MlflowClient(store.tracking_uri)
    experiment = client.get_experiment_by_name("postgres-check")
    assert experiment is not None
    (run,) = client.search_runs([experiment.experiment_id])
    return client, run


@pytest.mark.service
def test_a_pipeline_logs_its_run_params_and_artifacts_through_the_server(prep_run, store):
    client, run = prep_run
    assert run.info.status == "FINISHED" and run.data.params["num_routes"] == "2"
    assert run.info.artifact_uri.startswith("mlflow-artifacts:")  # uploads go through the server
    assert client.list_artifacts(run.info.run_id), "the stage's artifacts did not reach the server"
    assert any(store.artifacts.rglob("*")), "the shared artifact root is empty"


@pytest.mark.service
def test_the_runs_are_rows_of_postgresql(prep_run, store):
    import psycopg  # the driver SQLAlchemy 2.1 gives the server for postgresql:// URIs

    _, run = prep_run
    with pytest.raises(psycopg.OperationalError, match="password"):  # the control: it does ask for one
        psycopg.connect(store.db_uri, passfile=os.devnull).close()
    with psycopg.connect(store.db_uri, passfile=str(store.passfile)) as connection, connection.cursor() as cursor:
        cursor.execute("SELECT status, name FROM runs WHERE run_uuid = %s", (run.info.run_id,))
        assert cursor.fetchone() == ("FINISHED", run.info.run_name)
        cursor.execute("SELECT count(*) FROM params WHERE run_uuid = %s", (run.info.run_id,))
        assert cursor.fetchone()[0] == len(run.data.params)


@pytest.mark.parametrize(
    "values, refusal",
    [
        ({"MLFLOW_HOST": "0.0.0.0"}, "refusing MLFLOW_HOST='0.0.0.0'"),
        ({"MLFLOW_BACKEND_STORE_URI": "sqlite:///mlflow.db"}, "must be postgresql://"),
        ({"MLFLOW_ARTIFACTS_DESTINATION": ""}, "MLFLOW_ARTIFACTS_DESTINATION"),
    ],
)
def test_the_server_script_refuses_a_public_bind_or_a_non_postgresql_store(values, refusal):
    defaults = {
        "MLFLOW_BACKEND_STORE_URI": "postgresql://mlflow@127.0.0.1:1/mlflow",
        "MLFLOW_ARTIFACTS_DESTINATION": "/srv/mlflow-artifacts",
    }
    env = server_env(**{**defaults, **values})
    done = subprocess.run(["bash", str(SERVER_SCRIPT)], env=env, capture_output=True, text=True, timeout=30)
    assert done.returncode != 0 and refusal in done.stderr
