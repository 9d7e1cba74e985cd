"""Shared test setup: process environment for Ray / pygame, a small multi-node local Ray cluster, and the
session's two shared results: a tiny prep dataset and a tiny finished pipeline, each made once.

The environment variables must be set before anything imports ray or pygame, hence module level here.
The shared results are read-only: a test that changes or reruns one works on a copy (``copy_to``), so no
test depends on which ran before it.
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_AUTH_MODE", "disabled")  # Ray 2.60 enables token auth by default
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")
# Ray Train's controller polls its workers every 2 s by default and only then sees that training ended: about
# 3 s of every learner stage's tail here, over dozens of stages. 0.2 s costs one cheap remote call per poll.
os.environ.setdefault("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.2")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame rendering
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402
from shared_runs import TINY_PIPELINE, TINY_PREP, TinyPipeline, TinyPrep, stage_where  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# -- parallel runs (make test: pytest-xdist, --dist loadscope) --------------------------------------------
# A worker is handed whole modules, so module fixtures are made once. Most of the suite waits on process
# start-ups, so two workers overlap those waits on 2 cores. The modules that take minutes go first (longest
# first), so no worker starts one near the end while the other is idle; the rest keep their order.
# (loadgroup's xdist_group marks would be simpler, but pytest-xdist 3.8 cannot apply them under pytest 9.2,
# whose node ids no longer read the attribute xdist rewrites.)
LONGEST_MODULES_FIRST = (
    "tests/test_stage_identity.py",  # makes the session's tiny pipeline (shared_once) and reruns it
    "tests/test_services.py",
    "tests/test_finetune.py",
    "tests/test_evaluate.py",
    "tests/test_benchmarks.py",
    "tests/test_sim_pool.py",
    "tests/test_mlflow_postgres.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {module: index for index, module in enumerate(LONGEST_MODULES_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable


# -- the checkout's held-out log ------------------------------------------------------------------------------
# results/heldout_log.jsonl is the committed record of every look at the held-out suites (clear/eval/
# heldout_log.py). A test that drives them must log to its own folder (evaluate's heldout_log key): the run
# fails if the checkout's log changed, so no test drive can pass as a real one.
REPO_HELDOUT_LOG = ROOT / "results" / "heldout_log.jsonl"
_LOG_KEY = pytest.StashKey[tuple[int, int] | None]()


def _log_state() -> tuple[int, int] | None:
    return (REPO_HELDOUT_LOG.stat().st_size, REPO_HELDOUT_LOG.stat().st_mtime_ns) if REPO_HELDOUT_LOG.exists() else None


def pytest_sessionstart(session: pytest.Session) -> None:
    session.config.stash[_LOG_KEY] = _log_state()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if hasattr(session.config, "workerinput"):  # xdist workers: the controller checks once, after all of them
        return
    if _log_state() != session.config.stash.get(_LOG_KEY, None):
        session.config.get_terminal_writer().line(
            f"ERROR: the tests appended to the checkout's {REPO_HELDOUT_LOG.relative_to(ROOT)}; a test that drives "
            "a held-out suite must set evaluate's heldout_log to its own folder",
            red=True,
        )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def shared_once(tmp_path_factory: pytest.TempPathFactory, name: str, make: Callable[[Path], str]) -> tuple[Path, str]:
    """A session result made once per test run: (its folder, the text ``make(folder)`` returned). In a serial
    run the folder is a fresh temp folder. Under xdist every worker runs session fixtures, so the first one
    makes it in the run's shared temp folder under a file lock and writes the text beside it last (its file
    says the folder is whole); the others wait for it and read both. A failed ``make`` there leaves nothing."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        folder = tmp_path_factory.mktemp(name)
        return folder, make(folder)
    from filelock import FileLock

    from clear.atomic import atomic_output

    folder = tmp_path_factory.getbasetemp().parent / name
    made = folder.with_suffix(".made")
    with FileLock(folder.with_suffix(".lock")):
        if not made.exists():
            shutil.rmtree(folder, ignore_errors=True)  # what a failed attempt of another worker left
            folder.mkdir()
            try:
                text = make(folder)
            except BaseException:
                shutil.rmtree(folder, ignore_errors=True)
                raise
            with atomic_output(made) as partial:  # whole or absent, even if this worker dies here
                partial.write_text(text)
        return folder, made.read_text()


def _free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class RayTestCluster:
    """A running heterogeneous test cluster: a bare head, a "sim" node and a "learner" node."""

    cluster: Any  # ray.cluster_utils.Cluster
    head_node_id: str
    sim_node_id: str
    learner_node_id: str

    def alive_actors(self, class_name: str) -> list:
        """This cluster's live actors of ``class_name``, asked at its own GCS address: an address-less state
        API call finds the machine's most recent Ray, which may be another test suite's cluster."""
        from ray.util.state import list_actors

        filters = [("class_name", "=", class_name), ("state", "=", "ALIVE")]
        return list_actors(address=self.cluster.address, filters=filters)


@pytest.fixture(scope="session")
def ray_cluster() -> Iterator[RayTestCluster]:
    """Three-node Ray cluster on this machine, the driver connected to it (~1.5 GiB, a few seconds).

    The head offers no custom resources, so anything requiring "sim" or "learner" must land on the
    corresponding node: placement bugs show up as wrong node ids instead of passing by accident.
    """
    import ray
    from ray.cluster_utils import Cluster

    from clear.cluster.connection import ClusterConfig, connect

    cluster = Cluster(
        initialize_head=True,
        head_node_args={
            "num_cpus": 1,
            "include_dashboard": True,  # Ray Train needs the state API (dashboard) on the head
            "dashboard_port": _free_port(),  # the default 8265 may be taken by another local Ray
            "resources": {},
            # Notice a removed node in ~2 s instead of ~15 s (period x threshold); a live but slow node
            # still has the default 10 s per health check before a check counts as failed.
            "_system_config": {"health_check_period_ms": 500, "health_check_failure_threshold": 4},
        },
    )
    try:
        sim_node = cluster.add_node(num_cpus=2, resources={"sim": 2})
        learner_node = cluster.add_node(num_cpus=1, resources={"learner": 1})
        cluster.wait_for_nodes()
        connect(ClusterConfig(address=cluster.address))
        yield RayTestCluster(
            cluster=cluster,
            head_node_id=cluster.head_node.node_id,
            sim_node_id=sim_node.node_id,
            learner_node_id=learner_node.node_id,
        )
    finally:
        ray.shutdown()
        cluster.shutdown()


# -- the shared results (tests/shared_runs.py) ------------------------------------------------------------
@pytest.fixture(scope="session")
def tiny_prep(ray_cluster, tmp_path_factory) -> TinyPrep:
    """``TINY_PREP`` made once on the test cluster; read it, or change a ``copy_to`` of it."""
    from clear.config import load_config
    from clear.data.shards import read_manifest
    from clear.runs.recipe import run_stage
    from pipelines.prep import DEFAULT_CONFIG, PrepConfig, PrepRecipe

    def make(root: Path) -> str:
        result = run_stage(PrepRecipe(load_config(PrepConfig, DEFAULT_CONFIG, [*stage_where(root), *TINY_PREP])))
        return str(result.folder)

    root, dataset = shared_once(tmp_path_factory, "tiny_prep", make)
    return TinyPrep(root, Path(dataset), read_manifest(Path(dataset)))


@pytest.fixture(scope="session")
def tiny_pipeline(tmp_path_factory) -> TinyPipeline:
    """``TINY_PIPELINE`` run once as its own process (its own embedded Ray, like ``make run``)."""

    def make(root: Path) -> str:
        proc = subprocess.run(
            [sys.executable, str(ROOT / "pipelines/full.py"), *TINY_PIPELINE],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "RAY_AUTH_MODE": "disabled", "SDL_VIDEODRIVER": "dummy"},
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        (root / "stderr.txt").write_text(proc.stderr)  # what the user's terminal showed besides stdout
        return proc.stdout

    root, stdout = shared_once(tmp_path_factory, "tiny_pipeline", make)
    marker = "pipeline summary (every stage's outputs and metrics): "
    summary_file = next(line.removeprefix(marker) for line in stdout.splitlines() if line.startswith(marker))
    summary = json.loads(Path(summary_file).read_text())
    return TinyPipeline(root, TINY_PIPELINE, summary, stdout)
