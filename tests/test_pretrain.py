"""Stage pretrain: Ray Train learners on learner-tagged nodes, IL lowers validation L2, MLflow run,
checkpoint that rebuilds its model, a rerun of the same identity reuses it. (Resume after a kill, new
identities for changed configs or data: tests/test_stage_identity.py.)"""

import json

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from clear.config import ConfigError, StageInputError, load_config
from clear.il.dataset import dataset_content_hash
from clear.models.checkpoint import load_checkpoint
from clear.runs.recipe import run_stage
from pipelines import pretrain
from pipelines.prep import DEFAULT_CONFIG as PREP_CONFIG
from pipelines.prep import PrepConfig, PrepRecipe
from pipelines.pretrain import DEFAULT_CONFIG, PretrainConfig, PretrainRecipe


def _run_pretrain(overrides):
    """(the recipe, its StageResult's checkpoint, the StageResult)."""
    recipe = PretrainRecipe(load_config(PretrainConfig, DEFAULT_CONFIG, overrides))
    result = run_stage(recipe)
    return recipe, result.outputs["checkpoint"], result


@pytest.fixture(scope="module")
def pretrained(ray_cluster, tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain")
    where = [
        f"runs_root={root / 'runs'}",
        f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}",
        f"tracking.artifact_root={root / 'art'}",
    ]
    run_stage(
        PrepRecipe(
            load_config(
                PrepConfig, PREP_CONFIG, [*where, "num_routes=4", "max_steps_per_route=60", "routes_per_task=2"]
            )
        )
    )
    overrides = [
        f"data_dir={root / 'runs' / 'prep' / 'latest'}",
        f"runs_root={root / 'runs'}",
        "epochs=3",
        "batch_size=16",
        f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}",
        f"tracking.artifact_root={root / 'art'}",
        "tracking.system_metrics_interval_s=1",  # the default 10 s would log none in a run this short
    ]
    recipe, final, _ = _run_pretrain(overrides)
    return recipe, final, overrides, root, ray_cluster


def _history(recipe, key):
    client = MlflowClient(tracking_uri=recipe.tracker.uri)
    return sorted((m.step, m.value) for m in client.get_metric_history(recipe.tracker.run_id, key))


def test_pretraining_lowers_validation_l2_and_logs_to_mlflow(pretrained):
    recipe, final, _, _, cluster = pretrained
    l2 = _history(recipe, "val_l2_3s")
    assert [step for step, _ in l2] == [0, 1, 2, 3]  # step 0 is the untrained model
    assert l2[-1][1] < l2[0][1]  # IL lowers the open-loop error
    client = MlflowClient(tracking_uri=recipe.tracker.uri)
    run = client.get_run(recipe.tracker.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["dataset_manifest_hash"] == recipe.manifest["config_hash"]
    assert run.data.params["model.preset"] == "tiny" and run.data.params["optim.weight_decay"] == "0.1"
    assert [a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")] == ["checkpoints/vla.pt"]
    assert run.data.tags["rank0_node_id"] == cluster.learner_node_id  # learners land by the learner tag
    # MLflow's own system metrics, sampled while the stage worked (steps 0, 1, ...).
    cpu = client.get_metric_history(run.info.run_id, "system/cpu_utilization_percentage")
    assert len(cpu) >= 2 and [m.step for m in cpu] == list(range(len(cpu)))
    assert 0.0 <= min(m.value for m in cpu) and max(m.value for m in cpu) <= 100.0
    assert run.data.metrics["system/system_memory_usage_megabytes"] > 0


def test_prep_s_dataset_is_the_pretrain_run_s_mlflow_input_and_prep_s_output(pretrained):
    recipe, _, _, root, _ = pretrained
    client = MlflowClient(tracking_uri=recipe.tracker.uri)
    run = client.get_run(recipe.tracker.run_id)
    (prep_run,) = client.search_runs([run.info.experiment_id], "attributes.run_name = 'prep 4 routes'")
    splits = {split: entry["samples"] for split, entry in recipe.manifest["splits"].items()}
    for logged, context in ((run, "training"), (prep_run, "output")):
        (item,) = logged.inputs.dataset_inputs
        dataset = item.dataset
        assert {tag.key: tag.value for tag in item.tags} == {"mlflow.data.context": context}
        assert dataset.name == "clear-expert-drives" and dataset.digest == dataset_content_hash(recipe.manifest)
        assert (
            json.loads(dataset.source)["uri"]
            == (root / "runs" / "prep" / recipe.manifest["identity"]).resolve().as_uri()
        )
        columns = {c["name"]: c["type"] for c in json.loads(dataset.schema)["mlflow_colspec"]}
        assert columns["image"] == "binary" and columns["prompt"] == "string" and len(columns) == 14
        assert json.loads(dataset.profile) == {
            "num_rows": recipe.manifest["samples"],
            **{f"{split}_rows": rows for split, rows in splits.items()},
        }


def test_final_checkpoint_rebuilds_the_model(pretrained):
    _, final, _, _, _ = pretrained
    model, tokenizer, extra = load_checkpoint(final)
    assert extra["epoch"] == 3
    obs = {
        "image": np.zeros((64, 128, 3), np.uint8),
        "speed": np.array([10.0], np.float32),
        "target_points": np.array([[20.0, 0.0], [50.0, 0.0]], np.float32),
        "command": 0,
        "speed_limit": np.array([25.0], np.float32),
        "prompt": "Current speed: 10.0 m/s.",
    }
    out = model.plan([obs], tokenizer)
    assert out.path.shape == (1, 20, 2) and np.isfinite(out.speed.numpy()).all()


def test_outputs_live_in_the_identity_folder_and_a_rerun_reuses_them(pretrained, monkeypatch):
    recipe, final, overrides, root, _ = pretrained
    assert final == root / "runs" / "pretrain" / recipe.identity / "vla.pt"
    assert (root / "runs" / "pretrain" / "latest" / "vla.pt").resolve() == final
    ray_train = root / "runs" / "pretrain" / recipe.identity / "ray_train" / f"pretrain-{recipe.identity}"
    # The Ray Train run is named after the identity too; of its 3 epoch checkpoints keep_checkpoints=2 are left.
    assert len([p for p in ray_train.glob("checkpoint_*") if p.is_dir()]) == 2
    monkeypatch.setattr(pretrain, "connect", lambda *a, **k: pytest.fail("Ray started for a cached result"))
    again, final_again, result = _run_pretrain(overrides)
    assert final_again == final and result.reused_from is not None
    assert again.tracker.run_id == recipe.tracker.run_id  # standalone: the run that made it, unchanged
    assert [step for step, _ in _history(again, "epoch")] == [1, 2, 3]


def test_bad_pretrain_input_is_refused(tmp_path):
    with pytest.raises(StageInputError, match="no dataset manifest"):  # more cases: test_pretrain_learners.py
        PretrainRecipe(load_config(PretrainConfig, DEFAULT_CONFIG, [f"data_dir={tmp_path}"])).validate()
    with pytest.raises(ConfigError, match="preset"):
        load_config(PretrainConfig, DEFAULT_CONFIG, ["model.preset=gpt5"])
