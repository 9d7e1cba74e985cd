"""Stage identity, caching, locks and the pipeline's MLflow record, tried as a user would hit them.

A rerun never returns another config's result (a changed config or rebuilt input is a new identity and
folder, never a resume); a cached result is reused only once its files verify, else rebuilt with the
old files removed; a second run of a running identity is refused naming the first, changing nothing;
a killed run resumes its checkpoint in the same MLflow run with every step logged once; ``full.py``
nests its stages under one parent run, records reuse, reruns one stage with ``--force``, and refuses
bad input in one line before any stage starts.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import ray.train
from mlflow.tracking import MlflowClient
from shared_runs import TINY_PREP, stage_where  # tests/shared_runs.py

from clear.config import load_config, to_dict
from clear.data.shards import read_manifest
from clear.runs.folder_lock import StageBusyError
from clear.runs.identity import identity_config, stage_identity
from clear.runs.recipe import run_stage
from clear.runs.stages import COMPLETE_FILE, LATEST, StageOptions, StageRun
from clear.runs.tracking import PARENT_TAG, MetricBuffer, Tracker, TrackingConfig
from pipelines import full, pretrain
from pipelines.finetune import DEFAULT_CONFIG as FINETUNE_CONFIG
from pipelines.finetune import FinetuneConfig
from pipelines.prep import DEFAULT_CONFIG as PREP_CONFIG
from pipelines.prep import PrepConfig, PrepRecipe
from pipelines.pretrain import DEFAULT_CONFIG as PRETRAIN_CONFIG
from pipelines.pretrain import PretrainConfig, PretrainRecipe

ROOT = Path(__file__).resolve().parents[1]


def _tracking(root: Path) -> TrackingConfig:
    return TrackingConfig(tracking_uri=f"sqlite:///{root / 'mlflow.db'}", artifact_root=str(root / "art"))


def _where(root: Path) -> list[str]:
    return stage_where(root)


def _client(root: Path) -> MlflowClient:
    return MlflowClient(tracking_uri=f"sqlite:///{root / 'mlflow.db'}")


def _steps(client: MlflowClient, run_id: str, key: str) -> list[int]:
    return sorted(m.step for m in client.get_metric_history(run_id, key))


# -- identity -----------------------------------------------------------------------------------------------
def test_identity_counts_what_a_stage_computes_not_where_or_how_it_runs():
    def identity(schema, path, overrides, inputs=None):
        return stage_identity("s", load_config(schema, path, overrides), inputs or {"data": "a"})

    base = identity(PretrainConfig, PRETRAIN_CONFIG, [])
    for how in ("runs_root=/elsewhere", "tracking.experiment=other", "cluster.num_cpus=4", "max_failures=5"):
        assert identity(PretrainConfig, PRETRAIN_CONFIG, [how]) == base, how
    assert identity(PretrainConfig, PRETRAIN_CONFIG, ["data_dir=/another/path"]) == base  # content is the input
    for what in ("epochs=2", "seed=1", "optim.lr=0.1", "model.lora_r=4"):
        assert identity(PretrainConfig, PRETRAIN_CONFIG, [what]) != base, what
    assert identity(PretrainConfig, PRETRAIN_CONFIG, [], {"data": "b"}) != base  # a rebuilt dataset
    assert stage_identity("other", load_config(PretrainConfig, PRETRAIN_CONFIG, []), {"data": "a"}) != base
    # Nested exclusions (dotted) reach into sections; the rest of the section still counts.
    finetune = identity(FinetuneConfig, FINETUNE_CONFIG, [])
    assert identity(FinetuneConfig, FINETUNE_CONFIG, ["simulators.step_timeout_s=5", "checkpoint_every=9"]) == finetune
    assert identity(FinetuneConfig, FINETUNE_CONFIG, ["simulators.envs_per_actor=2", "ppo.total_batch=256"]) != finetune
    pruned = identity_config(load_config(FinetuneConfig, FINETUNE_CONFIG, []))
    assert "step_timeout_s" not in pruned["simulators"] and "num_actors" in pruned["simulators"]
    prep_base = identity(PrepConfig, PREP_CONFIG, [])
    assert identity(PrepConfig, PREP_CONFIG, ["routes_per_task=7", "overwrite=true"]) == prep_base
    assert identity(PrepConfig, PREP_CONFIG, ["num_routes=3"]) != prep_base


# -- the run folder: lock, resume, reuse, rebuild (no Ray) ------------------------------------------------
HOLDER = """
import sys
from clear.runs.stages import StageRun
from clear.runs.tracking import Tracker, TrackingConfig
root = sys.argv[1]
stage = StageRun(root + "/runs", "demo", "abc123", Tracker(TrackingConfig(tracking_uri=f"sqlite:///{root}/mlflow.db",
                 artifact_root=root + "/art")))
stage.open({"lr": 1})
print(stage.tracker.run_id, flush=True)
sys.stdin.read()  # hold the lock until the test closes stdin
"""


def test_a_second_run_of_a_running_identity_is_refused_naming_the_first_and_changes_nothing(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(tmp_path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        holder_run = holder.stdout.readline().strip()
        assert holder_run, "the holder did not start"
        folder = tmp_path / "runs" / "demo" / "abc123"
        (folder / "work.txt").write_text("the first run's work")
        before = sorted(p.name for p in folder.iterdir())
        second = StageRun(tmp_path / "runs", "demo", "abc123", Tracker(_tracking(tmp_path)))
        with pytest.raises(StageBusyError) as refused:
            second.open({"lr": 1})
        message = str(refused.value)
        assert f"pid {holder.pid} on {socket.gethostname()}" in message and holder_run in message
        assert "\n" not in message and "changed nothing" in message
        assert sorted(p.name for p in folder.iterdir()) == before and (folder / "work.txt").is_file()
        assert _client(tmp_path).get_run(holder_run).info.status == "RUNNING"  # the first is untouched
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    # The holder exited without ending its run (as a killed one does): the next run resumes it.
    third = StageRun(tmp_path / "runs", "demo", "abc123", Tracker(_tracking(tmp_path)))
    assert third.open({"lr": 1}) is None and third.resumed and third.tracker.run_id == holder_run
    third.close("FAILED")


def test_killed_attempt_is_reopened_and_other_identities_orphans_are_closed(tmp_path):
    tracker = Tracker(_tracking(tmp_path))
    first = StageRun(tmp_path / "runs", "demo", "aaa", tracker)
    first.open({"lr": 1})
    MetricBuffer(first.tracker).replay([{"step": 1, "timestamp_ms": 1, "metrics": {"loss": 2.0}}])
    first._folder_lock.release()  # killed: the lock goes with the process, the MLflow run stays RUNNING
    killed = first.tracker.active_run_id
    client = _client(tmp_path)
    assert client.get_run(killed).info.status == "RUNNING"

    other = StageRun(tmp_path / "runs", "demo", "bbb", Tracker(_tracking(tmp_path)))
    other.open({"lr": 2})  # another identity of the stage: it closes the dead attempt's run
    assert client.get_run(killed).info.status == "KILLED"
    assert client.get_run(killed).data.tags["closed_as_orphan_by"] == "demo-bbb"
    other.close("FAILED")

    resumed = StageRun(tmp_path / "runs", "demo", "aaa", Tracker(_tracking(tmp_path)))
    resumed.open({"lr": 1})
    run = client.get_run(killed)
    assert resumed.tracker.run_id == killed and run.info.status == "RUNNING" and run.data.tags["attempts"] == "2"
    assert _steps(client, killed, "loss") == [1]  # the earlier metrics are in the same run
    resumed.close("KILLED")
    assert client.get_run(killed).info.status == "KILLED"


def test_a_completed_stage_is_reused_only_while_its_files_verify(tmp_path):
    def stage(**options):
        return StageRun(tmp_path / "runs", "demo", "ccc", Tracker(_tracking(tmp_path)), StageOptions(**options))

    first = stage()
    first.open({"lr": 1})
    out = first.folder / "model.pt"
    out.write_bytes(b"weights" * 100)
    (first.folder / "scratch").mkdir()
    made = first.complete({"model": out}).mlflow_run_id
    first.close()
    assert (tmp_path / "runs" / "demo" / LATEST).resolve() == first.folder
    assert os.readlink(tmp_path / "runs" / "demo" / LATEST) == "ccc"  # relative: the runs folder can move
    client = _client(tmp_path)
    assert client.get_run(made).info.status == "FINISHED"
    assert client.get_run(made).data.tags["output.model"] == str(out)

    again = stage()
    cached = again.open({"lr": 1})
    again.close()
    assert cached is not None and cached.reused_from == made and cached.outputs["model"] == out

    parent = Tracker(_tracking(tmp_path))
    parent.start("pipeline", {}, {})
    nested = stage(parent_run_id=parent.run_id)
    child = nested.open({"lr": 1})
    nested.close()
    assert child is not None and child.mlflow_run_id != made
    tags = client.get_run(child.mlflow_run_id).data.tags
    assert (tags["reused"], tags["reused_from"], tags[PARENT_TAG]) == ("true", made, parent.run_id)
    assert tags["output.model"] == str(out) and client.get_run(child.mlflow_run_id).info.status == "FINISHED"

    out.write_bytes(b"weights" * 99)  # truncated: no longer what complete.json vouches for
    rebuilt = stage()
    assert rebuilt.open({"lr": 1}) is None
    assert not out.exists() and not (rebuilt.folder / "scratch").exists()  # what the old run left is gone
    assert rebuilt.tracker.run_id != made
    assert "does not match its checksum" in client.get_run(rebuilt.tracker.run_id).data.tags["fresh_because"]
    rebuilt.close("FAILED")

    forced = stage(force=True)
    assert forced.open({"lr": 1}) is None and not (forced.folder / COMPLETE_FILE).exists()
    forced.close("FAILED")


def test_metric_buffer_logs_each_step_once_across_a_resume(tmp_path):
    tracker = Tracker(_tracking(tmp_path))
    tracker.start("loop", {}, {})
    buffer = MetricBuffer(tracker)
    for step in (1, 2):
        buffer.add({"loss": 1.0 / step}, step)
    checkpoint = buffer.pending()  # saved in the checkpoint of step 2
    buffer.flush()
    buffer.add({"loss": 0.3}, 3)  # after the checkpoint: dies with the process, never logged
    # Resumed from step 2's checkpoint: its pending steps replay (already there: skipped); step 3 is redone.
    resumed = MetricBuffer(Tracker(_tracking(tmp_path), tracker.run_id))
    resumed.replay(checkpoint)
    resumed.add({"loss": 0.31}, 3)
    resumed.flush()
    history = tracker.client.get_metric_history(tracker.run_id, "loss")
    assert sorted((m.step, m.value) for m in history) == [(1, 1.0), (2, 0.5), (3, 0.31)]
    lost = MetricBuffer(Tracker(_tracking(tmp_path), tracker.run_id))  # a flush that died: the replay logs it
    lost.replay([{"step": 4, "timestamp_ms": 5, "metrics": {"loss": 0.2}}])
    assert _steps(tracker.client, tracker.run_id, "loss") == [1, 2, 3, 4]


# -- the stages on the cluster -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def workspace(tiny_prep, tmp_path_factory):
    """One runs folder and MLflow store for the end-to-end tests, with the tiny dataset already made
    (a copy of the session's: these tests add runs to it)."""
    prep = tiny_prep.copy_to(tmp_path_factory.mktemp("stages") / "root")
    return prep.root, prep.dataset, prep.manifest


def test_a_damaged_dataset_is_rebuilt_and_overwrite_leaves_no_stale_shard(workspace):
    root, _, _ = workspace
    # Four routes: three train routes, so one or two routes per task name the shards differently.
    overrides = [*_where(root), "num_routes=4", "max_steps_per_route=30", "routes_per_task=1", "seed=7"]
    made = run_stage(PrepRecipe(load_config(PrepConfig, PREP_CONFIG, overrides)))
    manifest = read_manifest(made.folder)
    shard = made.folder / manifest["shards"][0]["file"]
    shard.write_bytes(shard.read_bytes()[:-10])  # truncated after the fact
    rebuilt = run_stage(PrepRecipe(load_config(PrepConfig, PREP_CONFIG, overrides)))
    again = read_manifest(rebuilt.folder)
    assert rebuilt.folder == made.folder and rebuilt.reused_from is None  # not reused: rebuilt
    assert again["created_unix"] > manifest["created_unix"]
    assert pq.ParquetFile(shard).metadata.num_rows == manifest["shards"][0]["rows"]

    # Two routes per task instead of one: the same identity (same data), other shard names.
    rechunked = run_stage(
        PrepRecipe(load_config(PrepConfig, PREP_CONFIG, [*overrides, "routes_per_task=2", "overwrite=true"]))
    )
    third = read_manifest(rechunked.folder)
    assert rechunked.folder == made.folder
    on_disk = sorted(p.name for p in made.folder.glob("*.parquet"))
    assert on_disk == sorted(e["file"] for e in third["shards"]) != sorted(e["file"] for e in again["shards"])


def test_a_changed_config_or_rebuilt_dataset_is_a_new_identity_never_a_resume(workspace):
    root, dataset, _ = workspace
    base = [*_where(root), f"data_dir={dataset}", "batch_size=16"]
    one = run_stage(PretrainRecipe(load_config(PretrainConfig, PRETRAIN_CONFIG, [*base, "epochs=1"])))
    two = run_stage(PretrainRecipe(load_config(PretrainConfig, PRETRAIN_CONFIG, [*base, "epochs=2"])))
    one_ckpt, two_ckpt = one.outputs["checkpoint"], two.outputs["checkpoint"]
    assert one.identity != two.identity and one_ckpt.parent != two_ckpt.parent
    assert one.mlflow_run_id != two.mlflow_run_id
    client = _client(root)
    assert _steps(client, two.mlflow_run_id, "epoch") == [1, 2]  # trained from scratch, not resumed
    assert _steps(client, two.mlflow_run_id, "val_l2_3s") == [0, 1, 2]
    assert client.get_run(one.mlflow_run_id).info.status == "FINISHED"

    # Prep again with another seed: runs/prep/latest moves, and the default data_dir follows it.
    other = run_stage(PrepRecipe(load_config(PrepConfig, PREP_CONFIG, [*_where(root), *TINY_PREP, "seed=3"])))
    assert (root / "runs" / "prep" / LATEST).resolve() == other.folder
    follows = PretrainRecipe(
        load_config(
            PretrainConfig, PRETRAIN_CONFIG, [*_where(root), f"data_dir={root / 'runs/prep/latest'}", "epochs=1"]
        )
    )
    assert follows.config.data_dir == str(other.folder)
    assert follows.identify() != one.identity  # same pretrain config, another dataset: another identity


def _kill_a_learner_once_checkpointed(cluster, storage: Path, killed: list, earlier: set) -> None:
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if any(p.is_dir() for p in storage.glob("*/checkpoint_*")):
            # Not a worker of an earlier test's run that the state API still lists as alive.
            alive = [actor for actor in cluster.alive_actors("RayTrainWorker") if actor.actor_id not in earlier]
            if alive:
                os.kill(alive[0].pid, signal.SIGKILL)
                killed.append(alive[0].pid)
                return
        time.sleep(0.1)


@pytest.mark.timeout(400)
@pytest.mark.slow
def test_a_killed_run_resumes_its_checkpoint_in_the_same_mlflow_run_logging_each_step_once(workspace, ray_cluster):
    root, dataset, _ = workspace
    config = lambda: load_config(  # noqa: E731
        PretrainConfig, PRETRAIN_CONFIG, [*_where(root), f"data_dir={dataset}", "epochs=8", "max_failures=0"]
    )
    identity = PretrainRecipe(config()).identify()
    storage = root / "runs" / "pretrain" / identity / "ray_train"
    killed: list = []
    earlier = {actor.actor_id for actor in ray_cluster.alive_actors("RayTrainWorker")}
    killer = threading.Thread(
        target=_kill_a_learner_once_checkpointed, args=(ray_cluster, storage, killed, earlier), daemon=True
    )
    killer.start()
    with pytest.raises(ray.train.WorkerGroupError, match="Training failed due to worker errors"):
        run_stage(PretrainRecipe(config()))  # max_failures=0: the dead worker ends the run
    killer.join(timeout=5)
    assert killed, "no learner was killed"
    client = _client(root)
    run_id = json.loads((storage.parent / "run.json").read_text())["mlflow_run_id"]
    # Killed right after a checkpoint upload: its epochs may not have reached MLflow yet (the resume replays them).
    assert len(_steps(client, run_id, "epoch")) < 8 and not (storage.parent / COMPLETE_FILE).exists()
    client.update_run(run_id, "RUNNING")  # what a killed driver leaves behind (this one could still say FAILED)

    resumed = run_stage(PretrainRecipe(config()))
    final = resumed.outputs["checkpoint"]
    assert resumed.mlflow_run_id == run_id  # the same MLflow run, reopened
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.tags["attempts"] == "2"
    assert _steps(client, run_id, "epoch") == list(range(1, 9))  # each epoch once, none lost
    assert _steps(client, run_id, "val_l2_3s") == list(range(9))
    global_steps = sorted((m.step, m.value) for m in client.get_metric_history(run_id, "global_step"))
    per_epoch = global_steps[0][1]
    assert [value for _, value in global_steps] == [per_epoch * k for k in range(1, 9)]  # the counter went on
    from clear.models.checkpoint import read_checkpoint

    assert read_checkpoint(final)["extra"]["epoch"] == 8


def test_a_run_of_an_identity_another_process_runs_is_refused_on_the_command_line(workspace, capsys, monkeypatch):
    root, dataset, _ = workspace
    overrides = [*_where(root), f"data_dir={dataset}", "epochs=3", "seed=5"]
    holder = PretrainRecipe(load_config(PretrainConfig, PRETRAIN_CONFIG, overrides))
    holder.stage = StageRun(holder.config.runs_root, "pretrain", holder.validate(), holder.tracker)
    holder.stage.open(to_dict(holder.config))  # holds the lock as a running pretrain would
    monkeypatch.setattr(pretrain, "connect", lambda *a, **k: pytest.fail("the refused run started Ray"))
    try:
        with pytest.raises(SystemExit) as exited:
            pretrain.main(overrides)
        assert exited.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and "input error" in lines[0] and "already running" in lines[0]
        assert f"pid {os.getpid()}" in lines[0] and holder.tracker.run_id in lines[0]
    finally:
        holder.stage.close("KILLED")
    assert _client(root).get_run(holder.tracker.run_id).info.status == "KILLED"


# -- full.py ----------------------------------------------------------------------------------------------------
# The evaluate stage at its smallest, for the reruns below: the CLEAR row on one bench2drive route, one seed.
CLEAR_ROW_ONLY = (
    "evaluate.policies.expert=null",
    "evaluate.policies.IL=null",
    "evaluate.baseline=null",
    "evaluate.video.routes=[]",
    "evaluate.open_loop.enabled=false",
)


def _full(root: Path, overrides: tuple[str, ...], *extra: str) -> dict:
    return full.main([*_where(root), f"evaluate.heldout_log={root / 'heldout_log.jsonl'}", *overrides, *extra])


@pytest.mark.timeout(1200)  # with the session's tiny pipeline (conftest) when this test is its first user
@pytest.mark.slow
def test_full_nests_its_stages_reuses_them_and_reruns_one_when_forced(tiny_pipeline, ray_cluster, tmp_path):
    # The session's finished pipeline (conftest), copied: the reruns below add runs and remove files.
    first, overrides = tiny_pipeline.summary, tiny_pipeline.overrides
    root = tiny_pipeline.copy_to(tmp_path / "pipeline")
    client = _client(root)
    parent = first["parent_run_id"]
    stages = first["stages"]
    for name, stage in stages.items():
        tags = client.get_run(stage["mlflow_run_id"]).data.tags
        assert tags[PARENT_TAG] == parent and tags["stage"] == name, name
    pretrain_tags = client.get_run(stages["pretrain"]["mlflow_run_id"]).data.tags
    assert pretrain_tags["data_dir"] == stages["prep"]["outputs"]["dataset"]  # handed over by prep's run's tag
    finetune_tags = client.get_run(stages["finetune"]["mlflow_run_id"]).data.tags
    assert finetune_tags["pretrain_checkpoint"] == pretrain_tags["output.checkpoint"]
    assert client.get_run(parent).info.status == "FINISHED"

    again = _full(root, overrides)  # nothing changed: every stage reused, under a new parent run
    assert again["parent_run_id"] != parent
    for name, stage in again["stages"].items():
        tags = client.get_run(stage["mlflow_run_id"]).data.tags
        assert tags["reused"] == "true" and tags[PARENT_TAG] == again["parent_run_id"], name
        assert stage["reused_from"] == stages[name]["mlflow_run_id"], name
        assert Path(stage["folder"]) == root / "runs" / name / stages[name]["identity"], name  # the copy's
    assert again["stages"]["finetune"]["metrics"]["samples"] == 128  # the producing run's metrics
    dataset = again["stages"]["prep"]["outputs"]["dataset"]
    assert client.get_run(again["stages"]["pretrain"]["mlflow_run_id"]).data.tags["data_dir"] == dataset

    # From here on the evaluate stage drives the CLEAR row alone (a new evaluate identity, one episode).
    forced = _full(root, (*overrides, *CLEAR_ROW_ONLY), "--force", "finetune")
    assert forced["stages"]["pretrain"]["reused_from"] == stages["pretrain"]["mlflow_run_id"]
    rerun = forced["stages"]["finetune"]
    assert rerun["reused_from"] is None and rerun["mlflow_run_id"] != stages["finetune"]["mlflow_run_id"]
    assert rerun["folder"] == again["stages"]["finetune"]["folder"]  # same identity, rebuilt from update 0
    assert _steps(client, rerun["mlflow_run_id"], "samples") == [64, 128]

    # Killed mid-finetune: its run RUNNING with a Ray Train checkpoint, the parent RUNNING, no complete.json.
    folder = Path(rerun["folder"])
    (folder / COMPLETE_FILE).unlink()
    (folder / "finetuned.pt").unlink()
    client.update_run(rerun["mlflow_run_id"], "RUNNING")
    pipeline_folder = (root / "runs" / "full" / LATEST).resolve()  # the pipeline's own folder (its parent run)
    (pipeline_folder / COMPLETE_FILE).unlink()
    client.update_run(forced["parent_run_id"], "RUNNING")
    resumed = _full(root, (*overrides, *CLEAR_ROW_ONLY))
    assert resumed["parent_run_id"] == forced["parent_run_id"]  # the killed pipeline's parent, reopened
    finetune = resumed["stages"]["finetune"]
    assert finetune["mlflow_run_id"] == rerun["mlflow_run_id"] and finetune["reused_from"] is None
    assert _steps(client, finetune["mlflow_run_id"], "samples") == [64, 128]  # nothing logged twice
    assert (folder / "finetuned.pt").is_file() and client.get_run(finetune["mlflow_run_id"]).info.status == "FINISHED"
    children = client.search_runs(
        [client.get_run(parent).info.experiment_id], f"tags.`{PARENT_TAG}` = '{forced['parent_run_id']}'"
    )
    assert sorted(r.data.tags["stage"] for r in children) == [
        "evaluate",
        "finetune",
        "prep",
        "pretrain",
    ]  # no duplicates


# -- bad input: one line, exit 2, before any stage starts ----------------------------------------------------
def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.parametrize(
    "args, needle",
    [
        (
            ["--force", "pretrian"],
            "--force 'pretrian': not a stage of this pipeline (stages: prep, pretrain, finetune, evaluate)",
        ),
        (["pretrain.no_such_key=1"], "config key 'pretrain.no_such_key'"),
        (["finetune.pretrain_checkpoint=/nowhere/vla.pt"], "config key 'finetune.pretrain_checkpoint'"),
        (["prep.runs_root=/elsewhere"], "config key 'prep.runs_root'"),
        ([f"tracking.tracking_uri=http://127.0.0.1:{_free_port()}"], "config key 'tracking.tracking_uri': no MLflow"),
    ],
)
def test_full_refuses_bad_input_in_one_line_before_any_stage(args, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(full, "connect", lambda *a, **k: pytest.fail("a stage started"))
    started = time.monotonic()
    with pytest.raises(SystemExit) as exited:
        full.main(args)
    assert exited.value.code == 2 and time.monotonic() - started < 30
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert not (tmp_path / "runs").exists() and not (tmp_path / "mlflow.db").exists()


def test_a_stage_refuses_a_missing_checkpoint_or_unreachable_tracking_in_one_line(tmp_path, capsys, monkeypatch):
    from pipelines import finetune

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(finetune, "connect", lambda *a, **k: pytest.fail("Ray started"))
    for args, needle in (
        ([f"pretrain_checkpoint={tmp_path / 'none' / 'vla.pt'}"], f"{tmp_path / 'none' / 'vla.pt'}"),
        ([f"tracking.tracking_uri=http://127.0.0.1:{_free_port()}"], "config key 'tracking.tracking_uri'"),
    ):
        with pytest.raises(SystemExit) as exited:
            finetune.main(args)
        lines = capsys.readouterr().err.strip().splitlines()
        assert exited.value.code == 2 and len(lines) == 1 and needle in lines[0], lines
    assert not (tmp_path / "runs").exists() and not (tmp_path / "mlflow.db").exists()
