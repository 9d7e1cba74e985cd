"""Stage prep: expert data on simulator-tagged nodes, sharded with a manifest, split by route.

Caching, rebuilds and locks of the stage folder: tests/test_stage_identity.py."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from clear.config import ConfigError, load_config
from clear.data.shards import DatasetError, load_split, read_manifest, verify_shards
from clear.envs import DriveEnv
from clear.envs.expert_driving import drive_route, expert_summary
from clear.runs.recipe import run_stage
from pipelines import prep
from pipelines.prep import DEFAULT_CONFIG, PrepConfig, PrepRecipe


def _where(tmp_path):
    return [
        f"runs_root={tmp_path / 'runs'}",
        f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}",
        f"tracking.artifact_root={tmp_path / 'art'}",
    ]


def _config(tmp_path, *overrides):
    return load_config(
        PrepConfig,
        DEFAULT_CONFIG,
        [*_where(tmp_path), "num_routes=4", "max_steps_per_route=40", "routes_per_task=1", *overrides],
    )


@pytest.fixture(scope="module")
def dataset(ray_cluster, tmp_path_factory):
    folder = tmp_path_factory.mktemp("prep")
    result = run_stage(PrepRecipe(_config(folder)))
    return result.folder, read_manifest(result.folder), ray_cluster, folder


def test_prep_writes_a_manifest_that_matches_its_shards(dataset):
    root, manifest, cluster, where = dataset
    assert root == where / "runs" / "prep" / recipe_identity(where) and (root.parent / "latest").resolve() == root
    verify_shards(root, manifest)
    assert manifest["samples"] == sum(pq.ParquetFile(root / e["file"]).metadata.num_rows for e in manifest["shards"])
    train, val = manifest["splits"]["train"], manifest["splits"]["val"]
    assert not set(train["route_ids"]) & set(val["route_ids"])  # split by route
    assert train["samples"] + val["samples"] == manifest["samples"]
    assert {e["node_id"] for e in manifest["shards"]} == {cluster.sim_node_id}  # driven on the sim node


def test_samples_carry_images_labels_and_language(dataset):
    root, manifest, _, _ = dataset
    samples = load_split(root, "train", expected_config_hash=manifest["config_hash"])
    assert len(samples) == manifest["splits"]["train"]["samples"]
    s = samples[3]
    assert s.image.shape == (64, 128, 3) and s.image.dtype == np.uint8
    assert s.path.shape == (20, 2) and s.speed_waypoints.shape == (12, 2)
    assert np.all(np.diff(s.path[:, 0]) > 0)  # forward along the driven path
    assert s.commentary and s.question.endswith("?") and s.answer
    assert "Current speed" in s.prompt
    assert s.vehicles_future.shape == (8, 3, 2)
    assert np.isfinite(s.vehicles_future).any()  # traffic around the ego was logged


def test_manifest_reports_the_expert_episodes(dataset):
    root, manifest, _, _ = dataset
    expert = manifest["expert_episodes"]
    assert expert["episodes"] == 4  # one record per driven route, whatever became of its samples
    per_route = [r for e in manifest["shards"] for r in e["episodes"]]
    assert sorted(r["route_id"] for r in per_route) == list(range(4))
    assert sum(r["samples"] for r in per_route) == manifest["samples"]
    assert expert["failed_episodes"] == sum(r["failed"] for r in per_route)
    assert expert["samples_dropped"] == sum(r["samples_dropped"] for r in per_route)


class _VeeringEnv(DriveEnv):
    """The expert, except that after ``after_steps`` steps it steers to the lateral limit (off the road)."""

    def __init__(self, config: PrepConfig, after_steps: int):
        super().__init__(config.env)
        self.after_steps, self.calls = after_steps, 0

    def expert_action(self) -> np.ndarray:
        command = super().expert_action()
        self.calls += 1
        if self.calls > self.after_steps:
            command[:-1] = self.config.lateral_limit
        return command


def _veering_env(config: PrepConfig, after_steps: int) -> DriveEnv:
    return _VeeringEnv(config, after_steps)


def test_failed_expert_episode_keeps_only_samples_whose_labels_end_before_the_failure():
    config = load_config(PrepConfig, DEFAULT_CONFIG, ["max_steps_per_route=120", "sample_every=1"])
    env = _veering_env(config, after_steps=40)
    rows, record = drive_route(env, 3, config)
    assert record["failed"] and record["termination"] in ("off_road", "route_deviation")
    step_dt = 1.0 / env.config.policy_frequency
    t_fail = record["steps"] * step_dt  # the failing step's end: the last recorded pose
    kept = [row["step"] for row in rows]
    assert kept == list(range(len(kept)))  # a prefix of the episode, nothing after the failure
    assert (
        kept[-1] * step_dt + config.labels.horizon_s
        <= t_fail + 1e-6
        < (kept[-1] + 1) * step_dt + config.labels.horizon_s
    )  # exactly those whose 3 s end before it
    assert record["samples"] == len(rows) and record["samples_dropped"] == record["steps"] - len(rows) > 0
    summary = expert_summary(
        [
            {
                "episodes": [
                    record,
                    {**record, "route_id": 5, "failed": False, "termination": "route_completed", "samples_dropped": 0},
                ]
            }
        ]
    )
    assert summary["episodes"] == 2 and summary["failed_episodes"] == 1 and summary["failed_route_ids"] == [3]
    assert summary["samples_dropped"] == record["samples_dropped"]


def test_expert_episode_without_failure_keeps_every_sample():
    config = load_config(PrepConfig, DEFAULT_CONFIG, ["max_steps_per_route=30", "sample_every=3"])
    rows, record = drive_route(DriveEnv(config.env), 3, config)
    assert not record["failed"] and record["samples_dropped"] == 0
    assert [row["step"] for row in rows] == list(range(0, record["steps"], 3))


def recipe_identity(where) -> str:
    return PrepRecipe(_config(where)).identity


def test_rerun_with_the_same_config_reuses_and_another_config_goes_elsewhere(dataset, monkeypatch):
    root, manifest, _, where = dataset
    monkeypatch.setattr(prep, "connect", lambda *a, **k: pytest.fail("Ray started for a cached dataset"))
    rechunked = _config(where, "routes_per_task=2")  # chunking does not change the data
    result = run_stage(PrepRecipe(rechunked))
    again = read_manifest(result.folder)
    assert result.folder == root and again["created_unix"] == manifest["created_unix"]
    assert result.reused_from is not None
    other = PrepRecipe(_config(where, "num_routes=5"))
    assert other.identity != result.identity  # its own folder: nothing to refuse
    assert other.hash != manifest["config_hash"]


def test_missing_corrupt_or_mismatched_data_is_refused(dataset, tmp_path):
    root, manifest, _, _ = dataset
    with pytest.raises(DatasetError, match="expected deadbeef"):
        read_manifest(root, expected_config_hash="deadbeef")
    broken = tmp_path / "broken"
    broken.mkdir()
    for entry in manifest["shards"]:
        (broken / entry["file"]).write_bytes((root / entry["file"]).read_bytes())
    with pytest.raises(DatasetError, match="no dataset manifest"):  # shards without a manifest: interrupted
        read_manifest(broken)
    (broken / "manifest.json").write_text(json.dumps(json.loads((root / "manifest.json").read_text())))
    victim = broken / manifest["shards"][0]["file"]
    victim.write_bytes(victim.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(DatasetError, match=victim.name):
        load_split(broken, "train" if manifest["shards"][0]["split"] == "train" else "val")
    victim.unlink()
    with pytest.raises(DatasetError, match="missing"):
        verify_shards(broken, manifest)
    with pytest.raises(DatasetError, match="no split 'test'"):
        load_split(root, "test")


def test_bad_prep_config_fails_before_work(tmp_path):
    with pytest.raises(ConfigError, match="val_fraction"):
        load_config(PrepConfig, DEFAULT_CONFIG, ["val_fraction=1.5"])
    with pytest.raises(ConfigError, match="num_routez"):
        load_config(PrepConfig, DEFAULT_CONFIG, ["num_routez=3"])
    with pytest.raises(ConfigError, match="config key 'tokenizer_vocab_size'"):  # used to fail after driving
        load_config(PrepConfig, DEFAULT_CONFIG, ["tokenizer_vocab_size=200"])
    with pytest.raises(ConfigError, match="config key 'val_fraction'.*no training route"):
        load_config(PrepConfig, DEFAULT_CONFIG, ["num_routes=2", "val_fraction=0.9"])
    with pytest.raises(ConfigError, match="config key 'labels.speed_dt'"):
        load_config(PrepConfig, DEFAULT_CONFIG, ["labels.speed_dt=0"])


def test_prep_command_line_refuses_before_driving_and_writes_nothing(tmp_path, capsys, monkeypatch):
    def no_driving(*args, **kwargs):
        raise AssertionError("prep started work before its config was checked")

    monkeypatch.setattr(prep, "connect", no_driving)
    out = tmp_path / "runs"
    with pytest.raises(SystemExit) as exit_info:
        prep.main([f"runs_root={out}", "tokenizer_vocab_size=200"])
    assert exit_info.value.code == 2
    assert "tokenizer_vocab_size" in capsys.readouterr().err
    assert not out.exists()  # no shards, no manifest, no folder
