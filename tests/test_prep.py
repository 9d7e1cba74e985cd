"""Stage prep: expert data on simulator-tagged nodes, sharded with a manifest, split by route."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from clear.config import ConfigError, load_config
from clear.data.shards import DatasetError, load_split, read_manifest, verify_shards
from pipelines.prep import DEFAULT_CONFIG, PrepConfig, PrepRecipe


def _prep(tmp_path, *overrides):
    config = load_config(PrepConfig, DEFAULT_CONFIG, [f"output_dir={tmp_path / 'data'}", "num_routes=4",
                                                      "max_steps_per_route=40", "routes_per_task=1", *overrides])
    recipe = PrepRecipe(config)
    recipe.setup()
    try:
        return recipe, recipe.run()
    finally:
        recipe.cleanup()


@pytest.fixture(scope="module")
def dataset(ray_cluster, tmp_path_factory):
    recipe, manifest = _prep(tmp_path_factory.mktemp("prep"))
    return recipe.root, manifest, ray_cluster


def test_prep_writes_a_manifest_that_matches_its_shards(dataset):
    root, manifest, cluster = dataset
    verify_shards(root, manifest)
    assert manifest["samples"] == sum(pq.ParquetFile(root / e["file"]).metadata.num_rows for e in manifest["shards"])
    train, val = manifest["splits"]["train"], manifest["splits"]["val"]
    assert not set(train["route_ids"]) & set(val["route_ids"])  # split by route
    assert train["samples"] + val["samples"] == manifest["samples"]
    assert {e["node_id"] for e in manifest["shards"]} == {cluster.sim_node_id}  # driven on the sim node


def test_samples_carry_images_labels_and_language(dataset):
    root, manifest, _ = dataset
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


def test_rerun_with_the_same_config_reuses_and_another_config_is_refused(dataset, tmp_path):
    root, manifest, _ = dataset
    config = load_config(PrepConfig, DEFAULT_CONFIG, [f"output_dir={root}", "num_routes=4", "max_steps_per_route=40",
                                                      "routes_per_task=2"])  # chunking does not change the data
    assert PrepRecipe(config).cached()["created_unix"] == manifest["created_unix"]
    other = load_config(PrepConfig, DEFAULT_CONFIG, [f"output_dir={root}", "num_routes=5"])
    with pytest.raises(ConfigError, match="output_dir.*another config"):
        PrepRecipe(other).run()


def test_missing_corrupt_or_mismatched_data_is_refused(dataset, tmp_path):
    root, manifest, _ = dataset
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
