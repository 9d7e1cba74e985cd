"""check_shared_storage: every node of a multi-node cluster must see the outputs and inputs of a stage."""

from __future__ import annotations

import pytest

from clear.config import ConfigError
from clear.runs.shared_storage import MARKER_PREFIX, check_shared_storage
from clear.runs.store import cache_folder

NODES = [{"NodeID": "a" * 56, "NodeManagerAddress": "10.0.0.1"}, {"NodeID": "b" * 56, "NodeManagerAddress": "10.0.0.7"}]


def blind(node: str, missing: str):
    """A probe for which node ``node`` does not see paths containing ``missing`` (a node-local disk)."""

    def probe(node_id: str, paths):
        return [not (node_id == node and missing in path) for path in paths]

    return probe


def test_one_node_has_nothing_to_check_and_writes_nothing(tmp_path):
    assert check_shared_storage({"runs_root": str(tmp_path / "runs")}, nodes=NODES[:1]) == []
    assert not (tmp_path / "runs").exists()


def test_an_output_folder_a_node_cannot_see_is_refused_naming_key_and_node(tmp_path):
    runs = tmp_path / "runs"
    with pytest.raises(ConfigError, match=r"'runs_root'.*not on storage every node sees: node 10\.0\.0\.7"):
        check_shared_storage({"runs_root": str(runs)}, nodes=NODES, probe=blind("b" * 56, MARKER_PREFIX))
    assert list(runs.iterdir()) == []  # the marker is removed whatever happened


def test_an_input_a_node_cannot_see_is_refused(tmp_path):
    vla = tmp_path / "vla.pt"
    vla.write_bytes(b"x")
    with pytest.raises(ConfigError, match="'pretrain_checkpoint'"):
        check_shared_storage(
            {"runs_root": str(tmp_path / "runs")},
            {"pretrain_checkpoint": str(vla)},
            nodes=NODES,
            probe=blind("a" * 56, "vla.pt"),
        )


def test_shared_paths_pass_and_storage_uris_are_not_probed(tmp_path):
    asked: list[list[str]] = []

    def probe(node_id, paths):
        asked.append(list(paths))
        return [True] * len(paths)

    checked = check_shared_storage(
        {"runs_root": str(tmp_path / "runs"), "storage": "s3://bucket/clear"}, nodes=NODES, probe=probe
    )
    assert checked == ["a" * 56, "b" * 56]
    assert len(asked) == 2 and all(len(paths) == 1 and MARKER_PREFIX in paths[0] for paths in asked)


def test_inputs_in_an_object_store_runs_roots_cache_are_not_probed(tmp_path):
    # Each node fetches them from the store itself (clear/runs/store.py ensure_local).
    asked: list[list[str]] = []
    runs_root = "s3://bucket/clear/runs"  # not opened: no region lookup, no network
    dataset = cache_folder(runs_root) / "prep" / "0123456789ab"
    local = tmp_path / "vla.pt"
    local.write_bytes(b"weights")
    check_shared_storage(
        {"runs_root": runs_root},
        {"data_dir": str(dataset), "pretrain_checkpoint": str(local)},
        nodes=NODES,
        probe=lambda node, paths: asked.append(list(paths)) or [True] * len(paths),
    )
    assert asked == [[str(local)], [str(local)]]


def test_on_a_real_multi_node_cluster_each_node_runs_the_check(ray_cluster, tmp_path):
    import ray

    checked = check_shared_storage({"runs_root": str(tmp_path / "runs")})  # one machine: every node sees it
    nodes = {ray_cluster.head_node_id, ray_cluster.sim_node_id, ray_cluster.learner_node_id}
    assert set(checked) == nodes == {node["NodeID"] for node in ray.nodes() if node["Alive"]}
    assert list((tmp_path / "runs").iterdir()) == []  # the marker is gone


def test_the_base_weights_are_an_input_every_learner_must_see(tmp_path):
    """A real-scale VLA is LoRA on InternVL3-1B: pretrain's learners read model.pretrained_path, and
    finetune's learners read the path its checkpoint's config names, so both are probed with the dataset."""
    import torch

    from clear.config import load_config
    from clear.models.synthetic import save_tiny_random_vla
    from pipelines.finetune import DEFAULT_CONFIG as FINETUNE_CONFIG
    from pipelines.finetune import FinetuneConfig, FinetuneRecipe
    from pipelines.pretrain import DEFAULT_CONFIG as PRETRAIN_CONFIG
    from pipelines.pretrain import PretrainConfig, PretrainRecipe

    base = tmp_path / "models" / "InternVL3-1B"
    data = str(tmp_path / "dataset")
    plain = PretrainRecipe(load_config(PretrainConfig, PRETRAIN_CONFIG, [f"data_dir={data}"]))
    assert plain.learner_inputs() == {"data_dir": data}

    def pretrain_recipe(*overrides: str) -> PretrainRecipe:
        return PretrainRecipe(load_config(PretrainConfig, PRETRAIN_CONFIG, [f"data_dir={data}", *overrides]))

    real = "model.preset=internvl3-1b"
    assert pretrain_recipe(real, f"model.pretrained_path={base}").learner_inputs() == {
        "data_dir": data,
        "model.pretrained_path": str(base),
    }
    # A hub id is read from each node's Hugging Face cache; the tiny preset reads no base weights.
    assert pretrain_recipe(real, "model.pretrained_path=OpenGVLab/InternVL3-1B-hf").learner_inputs() == {
        "data_dir": data
    }
    assert pretrain_recipe(f"model.pretrained_path={base}").learner_inputs() == {"data_dir": data}

    checkpoint = save_tiny_random_vla(tmp_path / "vla.pt", extra={"dataset_hash": "test"})
    where = [f"pretrain_checkpoint={checkpoint}", f"runs_root={tmp_path / 'runs'}"]
    recipe = FinetuneRecipe(load_config(FinetuneConfig, FINETUNE_CONFIG, where))
    recipe.identify()
    assert recipe.learner_inputs() == {"pretrain_checkpoint": str(checkpoint)}  # full weights: nothing else
    payload = torch.load(checkpoint, weights_only=True)
    payload["config"].update(preset="internvl3-1b", pretrained_path=str(base))  # as pretrain writes a real one
    torch.save(payload, checkpoint)
    recipe = FinetuneRecipe(load_config(FinetuneConfig, FINETUNE_CONFIG, where))
    recipe.identify()
    inputs = recipe.learner_inputs()
    assert inputs["pretrain_checkpoint's model.pretrained_path"] == str(base)

    with pytest.raises(ConfigError, match=r"config key 'pretrain_checkpoint's model.pretrained_path'.*10\.0\.0\.7"):
        check_shared_storage(
            {"runs_root": str(tmp_path / "runs")}, inputs, nodes=NODES, probe=blind("b" * 56, "InternVL3")
        )
