"""Stage finetune: config validation, a smoke run on the 3-node cluster (placement by tag, MLflow, the
checkpoint reloads and drives), a rerun of the same identity reused, a simulator killed mid-run, and a
learner killed mid-run resuming its checkpoint with every update logged exactly once."""

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import ray
import torch
from mlflow.tracking import MlflowClient

from clear.config import ConfigError, load_config
from clear.models.policy_checkpoint import load_policy_checkpoint
from clear.models.synthetic import save_tiny_random_vla
from clear.rl.learner import FINETUNED_FILE, TRAIN_STATE_FILE
from clear.rl.learner_metrics import simulator_seconds
from clear.runs.recipe import run_stage
from clear.runs.stages import StageResult
from pipelines.finetune import (
    DEFAULT_CONFIG,
    SCALING_LADDER,
    FinetuneConfig,
    FinetuneRecipe,
)

PAPER_CONFIG = Path(DEFAULT_CONFIG).with_name("finetune_paper.yaml")


def _config(overrides):
    return load_config(FinetuneConfig, DEFAULT_CONFIG, overrides)


# --- config ------------------------------------------------------------------------------------------
def test_local_default_file_equals_the_defaults_the_pipelines_use():
    # full.py / ablate.py take their finetune section from FinetuneConfig's defaults, and
    # pipelines/finetune.py from finetune.yaml: a key that differs would make `make run` train with
    # another config than the standalone stage (it once did: 1 x 4 envs against the file's 1 x 8).
    from clear.config import to_dict
    from pipelines.finetune import DEFAULT_CONFIG

    from_file, defaults = to_dict(load_config(FinetuneConfig, DEFAULT_CONFIG, [])), to_dict(FinetuneConfig())
    for section in ("ppo", "policy", "simulators", "collection", "validation", "env"):
        assert from_file[section] == defaults[section], section
    assert from_file["total_samples"] == defaults["total_samples"]


def test_the_initial_policy_is_drawn_from_the_seed():
    from clear.rl.learner import initial_actor_critic

    def weights(seed):
        agent = initial_actor_critic(_config([f"seed={seed}", "policy.hidden=16"]), feature_dim=8)
        return torch.cat([p.detach().flatten() for p in agent.parameters()])

    torch.manual_seed(123)  # the global stream's state must not matter
    first = weights(0)
    torch.manual_seed(456)
    assert torch.equal(first, weights(0)) and not torch.equal(first, weights(1))


def test_every_nth_checkpoint_goes_to_mlflow():
    from clear.rl.learner import to_mlflow

    # checkpoint_every 20: checkpoints at 20, 40, ...; every 25th of them is update 500, 1000, ...
    logged = [u for u in range(20, 6105, 20) if to_mlflow(u, 20, 25)]
    assert logged == list(range(500, 6001, 500))
    assert all(to_mlflow(u, 4, 1) for u in (4, 8, 9))  # 1: every checkpoint, the last (9) too
    assert not any(to_mlflow(u, 4, 0) for u in (4, 8, 9))  # 0: the final finetuned.pt only


def test_paper_config_and_scaling_ladder():
    paper = load_config(FinetuneConfig, PAPER_CONFIG, [])
    # 64 simulators: 32 actors (one per V100) hosting two CARLA servers each, stepped concurrently.
    sims = paper.simulators
    assert (paper.num_learners, sims.num_actors, sims.envs_per_actor, sims.num_gpus_per_actor) == (8, 32, 2, 1)
    assert sims.parallel_envs and paper.collection.mode == "completion"
    assert (paper.ppo.total_batch, paper.ppo.minibatch, paper.total_samples) == (16384, 4096, 100_000_000)
    assert paper.rollout_steps == 256 and paper.envs_per_learner == 8
    assert paper.cluster.simulator_resource == "accelerator_type:V100"
    for point, (samples, total, mini) in SCALING_LADDER.items():
        config = load_config(FinetuneConfig, PAPER_CONFIG, [f"scaling_point={point}"])
        assert (config.total_samples, config.ppo.total_batch, config.ppo.minibatch) == (samples, total, mini)
    ablation = _config(["policy.action_space=control"])
    assert ablation.env.action_space == "control"  # one switch for the action-space ablation


@pytest.mark.parametrize(
    "override, key",
    [
        (["scaling_point=20M"], "scaling_point"),
        (["ppo.total_batch=510", "ppo.minibatch=255"], "ppo.total_batch"),
        (["num_learners=4", "ppo.total_batch=512"], "simulators.num_actors"),
        (["rollout_groups=5"], "rollout_groups"),
        (["collection.mode=async"], "collection.mode"),
        (["collection.max_lead=0.5"], "collection.max_lead"),
        (["policy.action_space=steer"], "policy.action_space"),
        (["preemption.threshold=1.5"], "preemption.threshold"),
        (["keep_checkpoints=0"], "keep_checkpoints"),
        (["mlflow_checkpoint_every=-1"], "mlflow_checkpoint_every"),
        (["ppo.minibatch=100"], "minibatch"),
    ],
)
def test_bad_config_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        _config(override)


def test_simulator_seconds_survive_an_actor_restart():
    before = [{"env_seconds": 5.0, "uptime_s": 10.0}, {"env_seconds": 4.0, "uptime_s": 10.0}]
    after = [{"env_seconds": 8.0, "uptime_s": 14.0}, {"env_seconds": 1.0, "uptime_s": 2.0}]  # 2nd restarted
    assert simulator_seconds(before, after) == (3.0 + 1.0, 4.0 + 2.0)
    assert simulator_seconds(before, [after[0], None]) == (3.0, 4.0)  # actor 2 down at the second look


# --- runs on the cluster -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vla_checkpoint(tmp_path_factory):
    """A tiny random VLA checkpoint (finetuning works from any pretrain checkpoint)."""
    return save_tiny_random_vla(
        tmp_path_factory.mktemp("vla") / "vla.pt",
        texts=("Follow the lane. Target speed 20 m/s.",),
        extra={"dataset_hash": "test"},
    )


def _overrides(root, vla_checkpoint, **extra):
    settings = {
        "pretrain_checkpoint": vla_checkpoint,
        "runs_root": root / "runs",
        "tracking.tracking_uri": f"sqlite:///{root / 'mlflow.db'}",
        "tracking.artifact_root": root / "art",
        "ppo.total_batch": 64,
        "ppo.minibatch": 16,
        "ppo.epochs": 2,
        "total_samples": 128,
        "checkpoint_every": 1,
        "keep_checkpoints": 1,  # a killed learner restarts from the latest: the only one left
        # The shape these tests were written for (1 actor x 4 envs: episodes end within 128 samples);
        # the 2 x 8 local default runs in tests/test_main_jobs.py.
        "simulators.num_actors": 1,
        "simulators.envs_per_actor": 4,
        "simulators.step_timeout_s": 60,
        "simulators.restart_timeout_s": 120,
        "policy.hidden": 32,
        "validation.every_samples": 0,  # the smoke run drives the validation mini-suite (SMOKE_VALIDATION)
        "env.route_limits": "short",  # validation under LB2.0's limits: an untrained policy's route runs 180 s+
    }
    settings.update(extra)
    return [f"{key}={value}" for key, value in settings.items()]


def _history(recipe, key):
    client = MlflowClient(tracking_uri=recipe.tracker.uri)
    return sorted((m.step, m.value) for m in client.get_metric_history(recipe.tracker.run_id, key))


# One short validation route (a 166 m give-way), driven at 0, 64 and 128 samples.
SMOKE_VALIDATION = {
    "validation.every_samples": 64,
    "validation.routes": 1,
    "validation.first_route": 1,
    "validation.envs": 1,
}


def finetune_stage(config: FinetuneConfig) -> tuple[FinetuneRecipe, StageResult]:
    recipe = FinetuneRecipe(config)
    return recipe, run_stage(recipe)


@pytest.fixture(scope="module")
def smoke_run(ray_cluster, vla_checkpoint, tmp_path_factory):
    root = tmp_path_factory.mktemp("finetune")
    recipe, result = finetune_stage(_config(_overrides(root, vla_checkpoint, **SMOKE_VALIDATION)))
    return recipe, result.outputs["checkpoint"], recipe.last_report, root


def test_smoke_finetune_places_by_tag_logs_and_saves_a_policy(smoke_run, ray_cluster):
    recipe, final, metrics, _ = smoke_run
    assert metrics["samples"] == 128 and metrics["update"] == 2
    client = MlflowClient(tracking_uri=recipe.tracker.uri)
    run = client.get_run(recipe.tracker.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["rank0_node_id"] == ray_cluster.learner_node_id
    assert run.data.tags["simulator_node_ids"] == ray_cluster.sim_node_id
    assert run.data.params["ppo.total_batch"] == "64" and run.data.tags["action_space"] == "waypoint"
    assert [step for step, _ in _history(recipe, "samples")] == [64, 128]  # x-axis: the sample counter
    for key in (
        "ppo/approx_kl",
        "ppo/clipfrac",
        "ppo/entropy",
        "ppo/explained_variance",
        "ppo/value_loss",
        "ppo/policy_loss",
        "sps",
        "sim_utilization_incl_update",
        "sim_utilization_rollout",
        "vla_seconds",
        "elapsed_seconds",
        "reward/step_mean",
        "policy/abs_action/dy1",
        "policy/abs_mean_action/dv",
        "policy/beta_concentration/dv",
    ):
        assert len(_history(recipe, key)) == 2, key
    # The learning curve off the training routes: the untrained policy at 0, then every 64 samples.
    assert [step for step, _ in _history(recipe, "val/driving_score")] == [0, 64, 128]
    assert all(0 <= value <= 100 for _, value in _history(recipe, "val/route_completion"))
    assert sum(
        v
        for k in ("route_completed", "route_deviation", "blocked", "timeout")
        for _, v in _history(recipe, f"val/ended/{k}")[:1]
    ) == pytest.approx(1.0)  # leaderboard: no collision end
    # The untrained residual starts at alpha = beta = init_concentration (30): alpha + beta = 60.
    assert _history(recipe, "policy/beta_concentration/dy1")[0][1] == pytest.approx(60.0, rel=0.2)
    # The figure named "incl. update" must time the update: the simulators idle through it, so it is
    # the rollout-only figure scaled by rollout / (rollout + update) time (the pool's clock calls aside).
    for (_, with_update), (_, rollout_only), (_, rollout_s), (_, update_s) in zip(
        *(
            _history(recipe, k)
            for k in ("sim_utilization_incl_update", "sim_utilization_rollout", "rollout_seconds", "update_seconds")
        ),
        strict=True,
    ):
        assert 0 < with_update < rollout_only <= 1
        assert with_update / rollout_only == pytest.approx(rollout_s / (rollout_s + update_s), abs=0.1)
    assert _history(recipe, "episode/route_completion")  # untrained policies end episodes within 128 steps
    artifacts = [a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")]
    assert "checkpoints/finetuned.pt" in artifacts and "checkpoints/update_000002" in artifacts
    assert "checkpoints/update_000001" in artifacts  # mlflow_checkpoint_every 1: every checkpoint
    # Two updates checkpointed, keep_checkpoints 1: only the latest is left on Ray Train's storage.
    left = sorted(p for p in (recipe.stage.folder / "ray_train").glob("*/checkpoint_*") if p.is_dir())
    assert len(left) == 1, left

    policy, payload = load_policy_checkpoint(final)
    assert payload["extra"]["samples"] == 128 and payload["env"]["anchors_x"] == [5.0, 10.0, 15.0, 20.0]
    from clear.envs import make_env

    env = make_env(suite="train")
    obs, _ = env.reset(seed=0)
    features = policy.encode([obs])
    action, _, _ = policy.act(features)
    command = policy.env_actions(features, torch.zeros_like(action))[0]
    # A zero residual executes the frozen VLA's own plan u_hat.
    np.testing.assert_allclose(
        command,
        features["base_plan"][0].clamp(torch.tensor([-8.0] * 4 + [0.0]), torch.tensor([8.0] * 4 + [35.0])).numpy(),
        rtol=1e-6,
    )
    assert env.action_space.contains(policy.env_actions(features, action)[0])


def test_rerun_of_the_same_identity_reuses_and_a_changed_one_is_new(smoke_run, vla_checkpoint, monkeypatch):
    recipe, final, metrics, root = smoke_run
    assert final == root / "runs" / "finetune" / recipe.identity / FINETUNED_FILE
    import pipelines.finetune as finetune

    monkeypatch.setattr(finetune, "connect", lambda *a, **k: pytest.fail("Ray started for a cached result"))
    _, again = finetune_stage(_config(_overrides(root, vla_checkpoint, **SMOKE_VALIDATION)))
    assert again.outputs["checkpoint"] == final and again.reused_from is not None and again.metrics["samples"] == 128
    # A key that changes what is learned is another identity; one that changes how it runs is not.
    changed = finetune.FinetuneRecipe(
        _config(_overrides(root, vla_checkpoint, total_samples=256, **SMOKE_VALIDATION))
    ).identify()
    same = finetune.FinetuneRecipe(
        _config(_overrides(root, vla_checkpoint, checkpoint_every=3, **SMOKE_VALIDATION))
    ).identify()
    assert changed != recipe.identity and same == recipe.identity


def _kill_a_simulator_after_first_checkpoint(cluster, storage: Path, killed: list) -> None:
    """SIGKILL the simulator actor once the first update is checkpointed: the run is then mid-rollout
    of a later update, whatever the machine's speed (a fixed delay could land before or after the run)."""
    import os
    import signal

    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        alive = cluster.alive_actors("SimulatorHost")
        if alive and any(p.is_dir() for p in storage.glob("*/checkpoint_*")):
            os.kill(alive[0].pid, signal.SIGKILL)  # the actor runs on this machine (local cluster)
            killed.append(alive[0].pid)
            return
        time.sleep(0.1)


@pytest.mark.slow
def test_killed_simulator_mid_run_is_survived_with_exact_sample_accounting(
    ray_cluster, vla_checkpoint, tmp_path_factory
):
    root = tmp_path_factory.mktemp("finetune_fault")
    killed: list = []
    config = _config(_overrides(root, vla_checkpoint, total_samples=384))
    storage = root / "runs" / "finetune" / finetune_identity(config) / "ray_train"
    killer = threading.Thread(
        target=_kill_a_simulator_after_first_checkpoint, args=(ray_cluster, storage, killed), daemon=True
    )
    killer.start()
    recipe, result = finetune_stage(config)
    metrics = recipe.last_report  # Ray Train's last report
    killer.join(timeout=5)
    assert killed, "the simulator actor was never seen alive after a checkpoint"
    assert metrics["lost_episodes"] >= 1 and metrics["dropped_steps"] >= 1
    # Every env step is either trained on or dropped; the counter counts trained samples only.
    assert metrics["env_steps"] == metrics["samples"] + metrics["dropped_steps"]
    assert metrics["env_steps"] == 64 * metrics["update"]  # one learner: no preemption, full rollouts
    assert metrics["samples"] >= 384
    assert MlflowClient(tracking_uri=recipe.tracker.uri).get_run(recipe.tracker.run_id).info.status == "FINISHED"
    assert ray.is_initialized()


def _kill_learner_after_first_checkpoint(cluster, storage: Path, killed: list, earlier: set) -> None:
    import os
    import signal

    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if any(p.is_dir() for p in storage.glob("*/checkpoint_*")):
            # Not a worker of an earlier test's run that the state API still lists as alive.
            alive = [actor for actor in cluster.alive_actors("RayTrainWorker") if actor.actor_id not in earlier]
            if alive:
                os.kill(alive[0].pid, signal.SIGKILL)
                killed.append(alive[0].pid)
                return
        time.sleep(0.2)


def finetune_identity(config) -> str:
    from pipelines.finetune import FinetuneRecipe

    return FinetuneRecipe(config).identify()


@pytest.mark.slow
def test_killed_learner_restarts_from_the_latest_checkpoint(ray_cluster, vla_checkpoint, tmp_path_factory):
    root = tmp_path_factory.mktemp("finetune_learner_fault")
    killed: list = []
    config = _config(_overrides(root, vla_checkpoint, total_samples=384, max_failures=1))
    identity = finetune_identity(config)
    storage = root / "runs" / "finetune" / identity / "ray_train"
    earlier = {actor.actor_id for actor in ray_cluster.alive_actors("RayTrainWorker")}
    killer = threading.Thread(
        target=_kill_learner_after_first_checkpoint, args=(ray_cluster, storage, killed, earlier), daemon=True
    )
    killer.start()
    recipe, result = finetune_stage(config)
    final, metrics = result.outputs["checkpoint"], recipe.last_report  # Ray Train's last report
    killer.join(timeout=5)
    assert killed, "no learner was killed"
    assert recipe.identity == identity
    assert metrics["samples"] == 384 and metrics["update"] == 6  # the counter continued, nothing counted twice
    for key in ("samples", "ppo/approx_kl", "sps"):  # metrics reach MLflow with their checkpoint: each step once
        assert [step for step, _ in _history(recipe, key)] == [64 * k for k in range(1, 7)], key
    assert MlflowClient(tracking_uri=recipe.tracker.uri).get_run(recipe.tracker.run_id).info.status == "FINISHED"
    assert load_policy_checkpoint(final)[1]["extra"]["samples"] == 384
    # The optimizer was restored, not restarted: 6 updates x 2 epochs x 64/16 minibatches of Adam steps.
    latest = max((p for p in storage.glob("*/checkpoint_*") if p.is_dir()), key=lambda p: p.stat().st_mtime)
    assert int(torch.load(latest / TRAIN_STATE_FILE, weights_only=True)["optimizer"]["state"][0]["step"]) == 48
