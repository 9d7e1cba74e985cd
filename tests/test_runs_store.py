"""An object-store runs_root (clear/runs/store.py) against a real S3 API: moto's server on loopback.

Each test gets its own bucket prefix, so its cache folder (named after the URI) is its own too. "Another
node" is a second cache folder (``CLEAR_CACHE_DIR``) or the cache wiped: all it shares with the first is
the store.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import uuid
from pathlib import Path

import pytest

from clear.config import StageInputError, load_config
from clear.data.shards import sha256_file
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import (
    COMPLETE_FILE,
    RunsStore,
    StoreMismatchError,
    ensure_local,
    open_store,
    redact,
    scrub,
)
from clear.runs.tracking import Tracker, TrackingConfig


@pytest.fixture(scope="module")
def s3_endpoint():
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # not a log line per request
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield f"{host}:{port}"
    finally:
        server.stop()


@pytest.fixture
def runs_uri(s3_endpoint):
    """A fresh runs folder in the store. The credentials ride in the URI, so Ray workers started before
    this test (whose environment has no AWS variables) reach the store as well."""
    prefix = uuid.uuid4().hex[:8]
    uri = (
        f"s3://testing:testing@clear-test/{prefix}/runs?endpoint_override={s3_endpoint}&scheme=http"
        "&region=us-east-1&allow_bucket_creation=true"
    )
    store = open_store(uri)
    assert store is not None
    store.fs.create_dir("clear-test")
    yield uri
    shutil.rmtree(store.cache, ignore_errors=True)


def _objects(store: RunsStore, under: str = "") -> set[str]:
    from pyarrow.fs import FileSelector, FileType

    base = f"{store.root}/{under}".rstrip("/")
    infos = store.fs.get_file_info(FileSelector(base, recursive=True, allow_not_found=True))
    return {info.path[len(base) + 1 :] for info in infos if info.type == FileType.File}


def _stage_folder(store: RunsStore, identity: str = "abc123") -> tuple[Path, dict]:
    folder = store.cache / "toy" / identity
    (folder / "sub").mkdir(parents=True)
    files = {"out.bin": b"\x00\x01" * 1000, "sub/notes.txt": b"made by the toy stage"}
    for relative, data in files.items():
        (folder / relative).write_bytes(data)
    marker = {
        "stage": "toy",
        "identity": identity,
        "outputs": {"out": "out.bin"},
        "files": {r: {"sha256": hashlib.sha256(d).hexdigest(), "bytes": len(d)} for r, d in files.items()},
    }
    return folder, marker


@pytest.mark.service  # moto's S3 server
def test_a_published_folder_is_fetched_on_another_node_file_by_file_verified(runs_uri, tmp_path, monkeypatch):
    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-a"))
    here = open_store(runs_uri)
    folder, marker = _stage_folder(here)
    here.publish(folder, marker)
    assert _objects(here) == {"toy/abc123/out.bin", "toy/abc123/sub/notes.txt", f"toy/abc123/{COMPLETE_FILE}"}
    assert "testing:testing" not in here.shown and "testing:***@clear-test" in here.shown

    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-b"))
    there = open_store(runs_uri)
    assert there.cache != here.cache and there.cache.is_relative_to(tmp_path / "node-b")
    other = there.cache / "toy" / "abc123"
    assert there.fetch(other) == marker
    for relative in marker["files"]:
        assert (other / relative).read_bytes() == (folder / relative).read_bytes()
    assert json.loads((other / COMPLETE_FILE).read_text()) == marker
    assert there.fetch(there.cache / "toy" / "never-published") is None

    # A file overwritten in the store: refused by name, and the folder is not marked complete.
    with there.fs.open_output_stream(there.remote(other / "out.bin")) as sink:
        sink.write(b"tampered")
    shutil.rmtree(other)
    with pytest.raises(StoreMismatchError, match=r"toy/abc123/out.bin does not match the checksum"):
        there.fetch(other)
    assert not (other / COMPLETE_FILE).exists() and not (other / "out.bin").exists()

    there.fs.delete_file(there.remote(other / "out.bin"))  # expired in the store: refused by name, not an OSError
    with pytest.raises(StoreMismatchError, match=r"toy/abc123/out.bin is listed in its complete.json but missing"):
        there.fetch(other)


@pytest.mark.service  # moto's S3 server
def test_complete_json_goes_last_so_an_interrupted_publish_is_not_complete(runs_uri, tmp_path, monkeypatch):
    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-a"))
    store = open_store(runs_uri)
    folder, marker = _stage_folder(store)
    uploaded: list[str] = []
    real_upload = RunsStore.upload

    def upload_then_die(self, local):
        if uploaded:
            raise ConnectionError("the store went away")
        uploaded.append(real_upload(self, local))

    monkeypatch.setattr(RunsStore, "upload", upload_then_die)
    with pytest.raises(ConnectionError):
        store.publish(folder, marker)
    assert _objects(store) == {"toy/abc123/out.bin"}  # one file there, and no complete.json
    assert store.read_marker(folder) is None


@pytest.mark.service  # moto's S3 server
def test_a_stage_run_publishes_is_reused_on_another_node_and_a_rebuild_clears_the_store(
    runs_uri, tmp_path, monkeypatch
):
    tracker = Tracker(TrackingConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}"))
    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-a"))
    first = StageRun(runs_uri, "toy", "id1", tracker)
    assert first.store is not None and first.folder.is_relative_to(tmp_path / "node-a")
    assert first.open({"runs_root": runs_uri}) is None
    storage_path, storage_fs = first.train_storage()
    assert storage_fs is first.store.fs and storage_path == f"{first.store.root}/toy/id1/ray_train"
    with storage_fs.open_output_stream(f"{storage_path}/checkpoint_0/state.pt") as sink:
        sink.write(b"a Ray Train checkpoint")  # where Ray Train writes, as the learners would
    (first.folder / "result.txt").write_text("42")
    made = first.complete({"result": first.folder / "result.txt"})
    first.close()
    assert _objects(first.store, "toy/id1") == {
        "result.txt",
        COMPLETE_FILE,
        "run.json",
        "ray_train/checkpoint_0/state.pt",
    }

    params = tracker.client.get_run(made.mlflow_run_id).data.params
    assert params["runs_root"].startswith("s3://testing:***@") and "testing:testing" not in str(params)

    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-b"))
    second = StageRun(runs_uri, "toy", "id1", tracker)
    reused = second.open({})
    second.close()
    assert reused is not None and reused.reused_from == made.mlflow_run_id
    assert reused.outputs["result"].read_text() == "42" and reused.folder.is_relative_to(tmp_path / "node-b")

    # The store lost its copy: the cache's verified one is published again.
    second.store.fs.delete_file(second.store.remote(second.folder / COMPLETE_FILE))
    again = StageRun(runs_uri, "toy", "id1", tracker)
    assert again.open({"runs_root": runs_uri}) is not None
    again.close()
    assert second.store.read_marker(second.folder) == json.loads((second.folder / COMPLETE_FILE).read_text())

    # Forced: the published copy and its Ray Train checkpoints go before the new attempt starts.
    forced = StageRun(runs_uri, "toy", "id1", tracker, StageOptions(force=True))
    assert forced.open({}) is None
    assert _objects(forced.store, "toy/id1") == {"run.json"}  # only the new attempt's record
    assert not (forced.folder / "result.txt").exists()
    (forced.folder / "result.txt").write_text("43")  # this build's result differs (another seed of chance)
    rebuilt = forced.complete({"result": forced.folder / "result.txt"})
    forced.close()

    # Node a still holds the first build, verified: the store's build wins.
    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-a"))
    back = StageRun(runs_uri, "toy", "id1", tracker)
    seen = back.open({})
    back.close()
    assert seen is not None and seen.reused_from == rebuilt.mlflow_run_id
    assert seen.outputs["result"].read_text() == "43"


@pytest.mark.service  # moto's S3 server
def test_an_attempt_killed_on_one_node_resumes_on_another(runs_uri, tmp_path, monkeypatch):
    tracker = Tracker(TrackingConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}"))
    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-a"))
    first = StageRun(runs_uri, "toy", "id3", tracker)
    assert first.open({}) is None
    started = tracker.run_id
    first.close("KILLED")  # killed before complete.json: run.json and the checkpoints are in the store

    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-b"))
    second = StageRun(runs_uri, "toy", "id3", tracker)
    assert second.open({}) is None
    assert second.resumed and tracker.run_id == started and tracker.tags(started)["attempts"] == "2"
    second.close("KILLED")


@pytest.mark.service  # moto's S3 server
def test_a_store_copy_that_fails_verification_is_rebuilt_not_reused(runs_uri, tmp_path, monkeypatch, capsys):
    tracker = Tracker(TrackingConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}"))
    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-a"))
    first = StageRun(runs_uri, "toy", "id2", tracker)
    first.open({})
    (first.folder / "result.txt").write_text("42")
    first.complete({"result": first.folder / "result.txt"})
    first.close()
    with first.store.fs.open_output_stream(first.store.remote(first.folder / "result.txt")) as sink:
        sink.write(b"41")

    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-b"))
    second = StageRun(runs_uri, "toy", "id2", tracker)
    assert second.open({}) is None  # not reused: a fresh attempt
    assert "published outputs failed verification" in capsys.readouterr().err
    assert tracker.tags(tracker.run_id)["fresh_because"].startswith("published outputs failed verification")
    assert _objects(second.store, "toy/id2") == {"run.json"}  # only the new attempt's record
    second.close("KILLED")


@pytest.mark.service  # moto's S3 server
def test_ensure_local_fetches_the_stage_folder_holding_a_path(runs_uri, tmp_path, monkeypatch):
    monkeypatch.setenv("CLEAR_CACHE_DIR", str(tmp_path / "node-a"))
    store = open_store(runs_uri)
    folder, marker = _stage_folder(store)
    store.publish(folder, marker)
    shutil.rmtree(store.cache)  # this node's cache is gone; the path handed over still names it
    wanted = folder / "sub" / "notes.txt"
    assert ensure_local(wanted, runs_uri) == str(wanted)
    assert wanted.read_bytes() == b"made by the toy stage" and (folder / COMPLETE_FILE).is_file()
    # A folder a task of this node half-wrote (no complete.json): fetched, not taken as it is.
    (folder / COMPLETE_FILE).unlink()
    wanted.write_text("half")
    assert ensure_local(wanted, runs_uri) == str(wanted)
    assert wanted.read_bytes() == b"made by the toy stage" and (folder / COMPLETE_FILE).is_file()
    with pytest.raises(StageInputError, match=r"is not on this node, and .*toy/other is not published"):
        ensure_local(store.cache / "toy" / "other" / "x.pt", runs_uri)
    local = tmp_path / "elsewhere.txt"
    assert ensure_local(local, runs_uri) == str(local)  # not a cache path: the caller's "not found" names it
    assert ensure_local(wanted, str(tmp_path / "runs")) == str(wanted)  # a POSIX runs_root: nothing to do


def test_redact_hides_credentials_only():
    assert redact("s3://AKIA:secret@bucket/x?region=eu") == "s3://AKIA:***@bucket/x?region=eu"
    assert (
        redact("abfs://container@account.dfs.core.windows.net/x") == "abfs://container@account.dfs.core.windows.net/x"
    )
    assert redact("gs://bucket/x") == "gs://bucket/x"
    assert scrub({"a": ["runs_root=s3://k:s@b/x", 3], "b": "/plain"}) == {
        "a": ["runs_root=s3://k:***@b/x", 3],
        "b": "/plain",
    }
    # two containers of one account are two stores: two caches
    assert (
        open_store("abfs://one@acct.dfs.core.windows.net/r").cache
        != open_store("abfs://two@acct.dfs.core.windows.net/r").cache
    )


# -- the stages on the cluster --------------------------------------------------------------------------------
@pytest.mark.service  # moto's S3 server
def test_prep_and_pretrain_on_the_cluster_keep_everything_in_the_store(ray_cluster, runs_uri, tmp_path, monkeypatch):
    """Shards driven on the sim node, the dataset fetched back after the cache is wiped, Ray Train's
    checkpoints written to the store by the learner node, vla.pt published and reused from there."""
    from clear.data.shards import read_manifest
    from clear.runs.recipe import run_stage
    from pipelines.prep import DEFAULT_CONFIG as PREP_CONFIG
    from pipelines.prep import PrepConfig, PrepRecipe
    from pipelines.pretrain import DEFAULT_CONFIG as PRETRAIN_CONFIG
    from pipelines.pretrain import PretrainConfig, PretrainRecipe

    where = [f"runs_root={runs_uri}", f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}"]
    where.append(f"tracking.artifact_root={tmp_path / 'art'}")
    driver_uploads: list[str] = []  # this process's: the shard tasks run in Ray workers
    real_upload = RunsStore.upload
    monkeypatch.setattr(
        RunsStore, "upload", lambda self, local: driver_uploads.append(Path(local).name) or real_upload(self, local)
    )
    prep = PrepRecipe(
        load_config(PrepConfig, PREP_CONFIG, [*where, "num_routes=2", "max_steps_per_route=30", "routes_per_task=1"])
    )
    dataset = run_stage(prep)
    manifest = read_manifest(dataset.folder)
    assert prep.stage is not None
    store = prep.stage.store
    assert store is not None and {e["node_id"] for e in manifest["shards"]} == {ray_cluster.sim_node_id}
    identity = prep.stage.identity
    assert "testing:testing" not in json.dumps(manifest["config"])  # the secret stays out of the dataset
    published = _objects(store, f"prep/{identity}")
    assert {e["file"] for e in manifest["shards"]} | {"manifest.json", "tokenizer.json", COMPLETE_FILE} <= published
    assert sorted(driver_uploads) == ["manifest.json", "tokenizer.json"]  # each shard uploaded once, by its task
    monkeypatch.setattr(RunsStore, "upload", real_upload)

    shutil.rmtree(store.cache)  # the pretrain driver as a node that never saw the dataset
    overrides = [*where, f"data_dir={dataset.folder}", "epochs=1", "batch_size=16"]
    pretrain = run_stage(PretrainRecipe(load_config(PretrainConfig, PRETRAIN_CONFIG, overrides)))
    checkpoint = pretrain.outputs["checkpoint"]
    assert pretrain.reused_from is None
    folder = f"pretrain/{pretrain.identity}"
    in_store = _objects(store, folder)
    assert {"vla.pt", COMPLETE_FILE} <= in_store
    assert any(name.startswith("ray_train/") for name in in_store)  # Ray Train wrote to the store...
    assert not (pretrain.folder / "ray_train").exists()  # ...not to the cache
    digest = sha256_file(checkpoint)

    shutil.rmtree(store.cache)
    again = run_stage(PretrainRecipe(load_config(PretrainConfig, PRETRAIN_CONFIG, overrides)))
    assert again.reused_from is not None and again.identity == pretrain.identity  # reused: nothing trained
    assert sha256_file(again.outputs["checkpoint"]) == digest
