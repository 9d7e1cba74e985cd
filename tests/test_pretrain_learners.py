"""Pretrain with several learners: equal DDP step counts on every rank whatever the sample count, and a
bad dataset refused before any work, in one line naming the file.

The Ray test is sized so that the old per-rank slicing (``train[rank::world]``, steps from the slice's
length) gives rank 0 one more step than rank 1, which leaves rank 0 in an all-reduce nobody joins.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from clear.config import StageInputError, load_config
from clear.il.batches import rank_order
from clear.runs.recipe import run_stage
from pipelines.pretrain import DEFAULT_CONFIG, PretrainConfig, PretrainRecipe

LEARNERS = 2
PAIR_RESOURCE = "learner_pair"  # a node offering two learner slots (conftest's learner node offers one)


@pytest.mark.parametrize("num_samples,world", [(31, 2), (7, 3), (2, 3), (12, 4)])
def test_every_rank_gets_the_same_number_of_samples_and_all_samples_are_used(num_samples, world):
    for epoch in range(2):
        orders = [rank_order(num_samples, rank, world, seed=3, epoch=epoch) for rank in range(world)]
        assert {len(order) for order in orders} == {math.ceil(num_samples / world)}
        dealt = [i for order in orders for i in order]
        assert set(dealt) == set(range(num_samples))  # padding repeats samples, never skips one
        assert len(dealt) - num_samples < world
    # A fresh permutation every epoch (the same on every rank, who each compute it).
    assert rank_order(31, 0, 2, seed=3, epoch=0) != rank_order(31, 0, 2, seed=3, epoch=1)


@pytest.fixture(scope="module")
def dataset(tiny_prep) -> Path:
    return tiny_prep.dataset  # the session's 2-route dataset (conftest), read only


def _config(dataset: Path, root: Path, overrides: list[str]) -> PretrainConfig:
    return load_config(
        PretrainConfig,
        DEFAULT_CONFIG,
        [
            f"data_dir={dataset}",
            f"runs_root={root / 'runs'}",
            f"num_workers={LEARNERS}",
            f"cluster.learner_resource={PAIR_RESOURCE}",
            f"cluster.local_resources.{PAIR_RESOURCE}={LEARNERS}",
            "cpus_per_worker=1",
            f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}",
            f"tracking.artifact_root={root / 'art'}",
            *overrides,
        ],
    )


# A rank stuck in an unmatched all-reduce waits gloo's 30 min. The default "signal" method did not interrupt
# Ray Train's fit here (still waiting 200 s past its timeout), so "thread": it dumps stacks and ends pytest.
@pytest.mark.timeout(300, method="thread")
def test_two_learners_on_an_odd_sample_count_finish_with_equal_steps(ray_cluster, dataset, tmp_path):
    train = json.loads((dataset / "manifest.json").read_text())["splits"]["train"]["samples"]
    assert train % LEARNERS == 1, f"the test needs an odd train count, prep made {train}"
    # One batch holds a whole floor(train / 2) slice: the rank with the extra sample needs one more batch.
    batch_size = train // LEARNERS
    node = ray_cluster.cluster.add_node(num_cpus=LEARNERS, resources={PAIR_RESOURCE: LEARNERS})
    ray_cluster.cluster.wait_for_nodes()
    try:
        recipe = PretrainRecipe(_config(dataset, tmp_path, ["epochs=1", f"batch_size={batch_size}"]))
        final = run_stage(recipe).outputs["checkpoint"]
    finally:
        ray_cluster.cluster.remove_node(node)
    client = MlflowClient(tracking_uri=recipe.tracker.uri)
    assert client.get_run(recipe.tracker.run_id).info.status == "FINISHED"
    steps = [m.value for m in client.get_metric_history(recipe.tracker.run_id, "global_step")]
    assert steps == [math.ceil(math.ceil(train / LEARNERS) / batch_size)] == [2.0]
    assert final.is_file()


def test_a_bad_dataset_is_one_line_naming_the_file(dataset, tmp_path):
    def refusal(data_dir: Path, *overrides: str) -> str:
        config = load_config(PretrainConfig, DEFAULT_CONFIG, [f"data_dir={data_dir}", *overrides])
        with pytest.raises(StageInputError) as error:
            PretrainRecipe(config).validate()
        message = str(error.value)
        assert "\n" not in message
        return message

    assert f"{tmp_path / 'manifest.json'}" in refusal(tmp_path)  # no prep output at all
    assert "run the prep stage" in refusal(tmp_path)

    copy = tmp_path / "copy"
    copy.mkdir()
    for path in dataset.iterdir():
        (copy / path.name).write_bytes(path.read_bytes())
    shard = sorted(copy.glob("*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:-10])  # truncated: the checksum no longer matches
    message = refusal(copy)
    assert str(shard) in message and "Re-run prep" in message

    (copy / "manifest.json").write_text("{not json")
    assert str(copy / "manifest.json") in refusal(copy)

    splits = json.loads((dataset / "manifest.json").read_text())["splits"]
    split, count = min(((name, splits[name]["samples"]) for name in ("train", "val")), key=lambda item: item[1])
    message = refusal(dataset, f"num_workers={count + 1}")  # more learners than one split has samples
    assert f"the {split} split of {dataset / 'manifest.json'} has {count} sample(s)" in message
    assert "num_workers" in message


def test_the_command_line_prints_a_bad_dataset_as_one_line(tmp_path, capsys):
    from pipelines.pretrain import main

    with pytest.raises(SystemExit) as exit_info:
        main([f"data_dir={tmp_path}", f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}"])
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(tmp_path / "manifest.json") in lines[0], lines
