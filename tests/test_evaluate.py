"""Stage evaluate: the three acting policies and their loader, the paper's tables, paired differences,
config and input errors, and a tiny end-to-end run on the in-process pool (MLflow artifacts, summary =
aggregate.summarize of the results CSV, same seeds for every policy, the plan-vs-command video)."""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from clear.config import ConfigError, StageInputError, load_config, to_dict
from clear.data.shards import read_manifest, write_manifest, write_shard
from clear.envs import DriveEnv, make_env, make_env_config
from clear.envs.expert_driving import OPEN_LOOP_HORIZONS_S, drive_route
from clear.eval import heldout_log
from clear.eval.aggregate import paired_difference, summarize
from clear.eval.policies import ExpertPolicy, VLAPlanPolicy, load_acting_policy
from clear.eval.report import baseline_differences, closed_loop_summaries
from clear.eval.tables import closed_loop_markdown, closed_loop_rows, csv_text, differences_markdown
from clear.models.acting import FrozenVLAPolicy, PolicyConfig, build_actor_critic
from clear.models.checkpoint import CheckpointError, CheckpointNotFoundError, read_checkpoint
from clear.models.policies import BASE_PLAN
from clear.models.policy_checkpoint import save_policy_checkpoint
from clear.models.synthetic import save_tiny_random_vla, tiny_random_vla
from clear.rl.learner import ENV_SETTINGS
from clear.rollout.episode_result import EpisodeResult, read_csv
from clear.runs.recipe import run_stage
from clear.runs.tracking import Tracker, TrackingConfig
from pipelines.evaluate import DEFAULT_CONFIG, EvaluateConfig, EvaluateRecipe, main, read_summary
from pipelines.prep import PrepConfig

MODES = {"IL": "IL", "CLEAR": "IL+RL", "expert": "privileged"}
# 2 policy steps per second (5 simulator frames each): a route's episode is 2.5x fewer VLA forwards than at
# the default 5 Hz, which keeps the end-to-end run short; the finetuned checkpoints are trained "at" it.
POLICY_FREQUENCY = 2


# --- inputs: a tiny VLA, finetuned policies on it, a held-out expert log ------------------------------------
def _finetuned(path: Path, vla_payload: dict, action_space: str = "waypoint") -> Path:
    vla, _ = tiny_random_vla()
    env = make_env_config(suite="train", action_space=action_space, policy_frequency=POLICY_FREQUENCY)
    config = PolicyConfig(action_space=action_space, hidden=32)
    torch.manual_seed(1)
    agent = build_actor_critic(
        config, vla.feature_dim, env.anchors_x, env.lateral_limit, (env.min_speed_command, env.max_speed_command)
    )
    settings = {key: getattr(env, key) for key in ENV_SETTINGS}
    return save_policy_checkpoint(path, agent, config, settings, vla_payload, extra={"samples": 0})


def _val_dataset(root: Path) -> Path:
    """The prep dataset's layout with one held-out expert route (drive_route, no Ray)."""
    prep = PrepConfig(max_steps_per_route=30)
    rows, _ = drive_route(DriveEnv(prep.env), 0, prep)
    entry = write_shard(rows, root / "val-00000-00000.parquet")
    entry["split"] = "val"
    manifest = {
        "config_hash": "test",
        "image_shape": [prep.env.image_height, prep.env.image_width, 3],
        "labels": to_dict(prep.labels),
        "open_loop_horizons_s": list(OPEN_LOOP_HORIZONS_S),
        "splits": {"val": {"route_ids": [0], "samples": len(rows)}},
        "shards": [entry],
    }
    write_manifest(root, manifest)
    return root


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate-inputs")
    vla = save_tiny_random_vla(root / "vla.pt", texts=("Follow the lane.",))
    payload = read_checkpoint(vla)
    return {
        "vla": vla,
        "finetuned": _finetuned(root / "finetuned.pt", payload),
        "control": _finetuned(root / "control.pt", payload, "control"),
        "data": _val_dataset(root / "data"),
    }


def _overrides(inputs, root: Path, *extra: str) -> list[str]:
    return [
        f"policies.IL={inputs['vla']}",
        f"policies.CLEAR={inputs['finetuned']}",
        f"open_loop.data_dir={inputs['data']}",
        f"env.policy_frequency={POLICY_FREQUENCY}",
        f"runs_root={root / 'runs'}",
        f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}",
        f"tracking.artifact_root={root / 'art'}",
        f"heldout_log={root / 'heldout_log.jsonl'}",
        # The short route limits: LB2.0's (the default) let an untrained policy stand 180 s or crawl to a
        # 300 s+ time-out per route (tests/test_leaderboard_protocol.py tests them).
        "env.route_limits=short",
        *extra,
    ]


# --- the acting policies -----------------------------------------------------------------------------------
def test_loader_builds_each_kind_on_one_acting_interface(inputs):
    env = make_env(suite="bench2drive", protocol="leaderboard", policy_frequency=POLICY_FREQUENCY)
    obs, _ = env.reset(seed=3, options={"route_id": 12})

    expert = load_acting_policy("expert", env.config)
    assert expert.kind == "expert" and expert.mode == "privileged" and not expert.has_vla
    assert isinstance(expert.policy, ExpertPolicy) and expert.policy.observes == "expert_action"
    wanted = env.expert_action()
    features = expert.policy.encode([wanted])
    actions, _, _ = expert.policy.act(features, deterministic=True)
    np.testing.assert_allclose(expert.policy.env_actions(features, actions)[0], wanted, rtol=1e-6)

    il = load_acting_policy(str(inputs["vla"]), env.config)
    assert il.kind == "il" and il.mode == "IL" and il.action_space == "waypoint"
    assert isinstance(il.policy, VLAPlanPolicy) and isinstance(il.policy, FrozenVLAPolicy)
    il_features = il.policy.encode([obs])
    residual, _, value = il.policy.act(il_features, deterministic=False)  # zero residual, sampled or not
    assert not residual.abs().any() and not value.any()
    plan = il_features[BASE_PLAN][0].numpy()
    executed = il.policy.env_actions(il_features, residual)[0]
    np.testing.assert_allclose(executed, np.clip(plan, env.action_space.low, env.action_space.high), rtol=1e-6)

    clear = load_acting_policy(str(inputs["finetuned"]), env.config)
    assert clear.kind == "finetuned" and clear.mode == "IL+RL" and clear.action_space == "waypoint"
    clear_features = clear.policy.encode([obs])
    torch.testing.assert_close(clear_features[BASE_PLAN], il_features[BASE_PLAN])  # IL = CLEAR's own plan
    mean, _, _ = clear.policy.act(clear_features, deterministic=True)
    again, _, _ = clear.policy.act(clear_features, deterministic=True)
    assert torch.equal(mean, again) and mean.abs().max() > 0  # the Beta mean of an untrained head: small, not 0
    np.testing.assert_allclose(
        clear.policy.env_actions(clear_features, mean)[0],
        np.clip(plan + mean[0].numpy(), env.action_space.low, env.action_space.high),
        rtol=1e-5,
        atol=1e-5,
    )

    control = load_acting_policy(str(inputs["control"]), env.config)
    assert control.env_config.action_space == "control"  # it drives in the space it was trained in
    control_features = control.policy.encode([obs])
    steer_eta = control.policy.env_actions(control_features, control.policy.act(control_features, True)[0])[0]
    assert steer_eta.shape == (2,) and np.all(np.abs(steer_eta) <= 1)


def test_loader_refuses_files_it_cannot_drive(inputs, tmp_path):
    env = make_env_config(suite="longest6", protocol="leaderboard", policy_frequency=POLICY_FREQUENCY)
    with pytest.raises(CheckpointNotFoundError, match="nope.pt"):
        load_acting_policy(str(tmp_path / "nope.pt"), env)
    other = tmp_path / "other.pt"
    torch.save({"format": "someone-else/3"}, other)
    with pytest.raises(CheckpointError, match=r"other\.pt is neither .*'someone-else/3'"):
        load_acting_policy(str(other), env)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read policy checkpoint .*garbage.pt"):
        load_acting_policy(str(garbage), env)
    moved = make_env_config(suite="longest6", policy_frequency=POLICY_FREQUENCY, anchors_x=[4.0, 8.0, 12.0, 16.0])
    with pytest.raises(StageInputError, match="anchors_x"):
        load_acting_policy(str(inputs["finetuned"]), moved)
    wider = make_env_config(suite="longest6", image_width=96)
    with pytest.raises(StageInputError, match="64x128 camera images"):
        load_acting_policy(str(inputs["vla"]), wider)
    with pytest.raises(ConfigError, match="il_speed_horizon_s"):
        load_acting_policy(str(inputs["vla"]), env, il_speed_horizon_s=0.3)  # not a whole number of 0.25 s


# --- tables ------------------------------------------------------------------------------------------------
def _result(policy, suite, route_id, seed, ds, ability=None, success=False, collisions=0, distance=500.0):
    metrics = {
        "driving_score": ds,
        "driving_score_extended": ds,
        "route_completion": min(100.0, ds + 10.0),
        "success": success,
        "efficiency": 80.0 + route_id,
        "comfort": 50.0,
        "infractions": {"collision_vehicle": collisions, "timeout": 0},
        "distance": distance,
    }
    if suite == "bench2drive":
        metrics["ability_success"] = success
    return EpisodeResult(suite, route_id, ability, seed, policy, metrics)


def _synthetic_results() -> list[EpisodeResult]:
    """IL, CLEAR = IL + 10 DS on every route, and the expert; 3 longest6 routes, one per ability on b2d."""
    results = []
    abilities = {0: "merging", 10: "overtaking", 20: "emergency_brake", 30: "give_way", 40: "traffic_sign"}
    for seed in (11, 12):
        for route_id in range(3):
            il = 20.0 + 5 * route_id + seed
            results += [
                _result("IL", "longest6", route_id, seed, il, collisions=2),
                _result("CLEAR", "longest6", route_id, seed, il + 10.0, collisions=1),
                _result("expert", "longest6", route_id, seed, 90.0 - route_id, success=True),
            ]
        for route_id, ability in abilities.items():
            passed = route_id < 20
            results += [
                _result("IL", "bench2drive", route_id, seed, 40.0, ability),
                _result("CLEAR", "bench2drive", route_id, seed, 60.0, ability, success=passed and seed == 11),
                _result("expert", "bench2drive", route_id, seed, 95.0, ability, success=True),
            ]
    return results


def _recipe(inputs, tmp_path, *extra) -> EvaluateRecipe:
    recipe = EvaluateRecipe(load_config(EvaluateConfig, DEFAULT_CONFIG, _overrides(inputs, tmp_path, *extra)))
    recipe.kinds = {"IL": "il", "CLEAR": "finetuned", "expert": "expert"}
    return recipe


def _cells(markdown: str, header_start: str) -> list[list[str]]:
    """The rows (cells) of the Markdown table whose header line starts with ``header_start``."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return [rows[0], *rows[2:]]  # header and body, without the |---| rule


def test_closed_loop_tables_follow_the_papers_layout(inputs, tmp_path):
    recipe = _recipe(inputs, tmp_path)
    recipe.results = _synthetic_results()
    summaries = closed_loop_summaries(recipe.results, list(recipe.config.policies), recipe.config.suites)
    markdown = closed_loop_markdown(summaries, MODES)

    longest6 = _cells(markdown.split("## bench2drive")[0], "| Method | Mode | DS")
    assert longest6[0] == ["Method", "Mode", "DS", "DS 95% CI", "SR (%)", "RC (%)"]
    assert [row[0] for row in longest6[1:]] == ["IL", "CLEAR", "expert"]  # the paper's row order
    il = summarize(r for r in recipe.results if r.policy == "IL" and r.suite == "longest6")
    assert (
        longest6[1][1:3] == ["IL", f"{il['driving_score']:.2f}"] and longest6[1][5] == f"{il['route_completion']:.2f}"
    )
    assert longest6[3][4] == "100.00"  # the expert succeeded everywhere

    b2d = _cells(markdown.split("## bench2drive")[1], "| Method | Mode | DS")
    assert b2d[0] == [
        "Method",
        "Mode",
        "DS",
        "DS 95% CI",
        "SR (%)",
        "Efficiency",
        "Comfort",
        "Merging",
        "Overtaking",
        "E-Brake",
        "Give Way",
        "T.Sign",
        "Mean",
    ]
    clear = b2d[2]
    # CLEAR passed merging and overtaking on one of two seeds: 50 % each, 0 elsewhere, mean 20 %.
    assert clear[7:] == ["50.00", "50.00", "0.00", "0.00", "0.00", "20.00"]
    assert clear[4] == "20.00"  # SR: 2 of 10 route-seeds

    infractions = _cells(markdown.split("## bench2drive")[0], "| Method | collision_vehicle")
    km = il["distance_km"]
    assert infractions[1][1] == f"{il['infractions']['collision_vehicle'] / km:.2f}"  # per km driven

    rows = list(csv.DictReader(io.StringIO(csv_text(closed_loop_rows(summaries, MODES)))))
    assert [(r["method"], r["suite"]) for r in rows] == [
        (p, s) for p in ("IL", "CLEAR", "expert") for s in ("longest6", "bench2drive")
    ]
    clear_b2d = rows[3]
    assert float(clear_b2d["driving_score"]) == summaries["CLEAR"]["bench2drive"]["driving_score"] == 60.0
    assert float(clear_b2d["multi_ability_mean"]) == pytest.approx(20.0)
    assert (
        float(clear_b2d["infractions.collision_vehicle"])
        == summaries["CLEAR"]["bench2drive"]["infractions"]["collision_vehicle"]
    )
    low, high = summaries["IL"]["longest6"]["driving_score_ci"]
    assert low < il["driving_score"] < high


def test_paired_differences_against_the_baseline_row(inputs, tmp_path):
    recipe = _recipe(inputs, tmp_path)
    recipe.results = _synthetic_results()
    cfg = recipe.config
    differences = baseline_differences(recipe.results, list(cfg.policies), cfg.suites, cfg.baseline)
    assert {(d.suite, d.policy, d.result.metric) for d in differences} == {
        (s, p, m)
        for s in ("longest6", "bench2drive")
        for p in ("CLEAR", "expert")
        for m in ("driving_score", "success_rate", "route_completion")
    }
    ds = next(d for d in differences if (d.suite, d.policy, d.result.metric) == ("longest6", "CLEAR", "driving_score"))
    assert (ds.baseline, ds.result.mean, ds.result.low, ds.result.high, ds.result.routes) == ("IL", 10.0, 10.0, 10.0, 3)
    expert = next(
        d for d in differences if (d.suite, d.policy, d.result.metric) == ("longest6", "expert", "driving_score")
    )
    base = [r for r in recipe.results if r.policy == "IL" and r.suite == "longest6"]
    other = [r for r in recipe.results if r.policy == "expert" and r.suite == "longest6"]
    assert expert.result == paired_difference(base, other, "driving_score")
    table = _cells(differences_markdown(differences), "| Suite | Policy")
    assert table[0] == ["Suite", "Policy", "vs", "Metric", "Difference", "95% CI", "Routes", "CI excludes 0"]
    assert table[1] == ["longest6", "CLEAR", "IL", "DS", "10.00", "[10.00, 10.00]", "3", "yes"]
    assert baseline_differences(recipe.results, list(cfg.policies), cfg.suites, None) == []


# --- config and input errors ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "override, key",
    [
        ("suites=[longest6,town99]", "suites"),
        ("suites=[train]", "suites"),  # not held out
        ("protocol=train", "protocol"),
        ("simulators.autoreset=true", "simulators.autoreset"),
        ("simulators.backend=slurm", "simulators.backend"),
        ("baseline=BC", "baseline"),
        ("video.policies=[IL,BC]", "video.policies"),
        ("video.routes=[{suite: bench2drive, route_id: 99}]", "video.routes.0.route_id"),
        ("env.route_id=3", "env.route_id"),
        ("seeds=0", "seeds"),
        ("route_limit=0", "route_limit"),
        ("open_loop.horizons=[2.0,1.0]", "open_loop.horizons"),
        ("policies.CLEAR=null", "video.policies"),  # dropping a row the video records
    ],
)
def test_bad_config_names_the_key(inputs, tmp_path, override, key):
    with pytest.raises(ConfigError, match=f"config key '{key}'"):
        load_config(EvaluateConfig, DEFAULT_CONFIG, _overrides(inputs, tmp_path, override))


def test_command_line_error_is_one_line_and_nothing_runs(inputs, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(_overrides(inputs, tmp_path, "policies.CLEAR=/no/such/finetuned.pt"))
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "policies.CLEAR" in lines[0] and "/no/such/finetuned.pt" in lines[0]
    assert not (tmp_path / "runs").exists() and not (tmp_path / "mlflow.db").exists()


@pytest.mark.parametrize("case", ["not_a_checkpoint", "horizon", "no_run"])
def test_bad_inputs_fail_in_setup_before_any_run(inputs, tmp_path, case):
    extra = ["simulators.backend=local"]
    if case == "not_a_checkpoint":
        (tmp_path / "notes.pt").write_text("hello")
        extra.append(f"policies.CLEAR={tmp_path / 'notes.pt'}")
        error, match = StageInputError, r"policies\.CLEAR: cannot read policy checkpoint"
    elif case == "horizon":
        extra.append("open_loop.horizons=[1.5]")
        error, match = ConfigError, r"config key 'open_loop\.horizons'.*1\.5"
    else:
        extra.append("finetune_run_id=0123456789abcdef")
        error, match = StageInputError, "finetune_run_id: no MLflow run"
    recipe = EvaluateRecipe(load_config(EvaluateConfig, DEFAULT_CONFIG, _overrides(inputs, tmp_path, *extra)))
    with pytest.raises(error, match=match):
        recipe.validate()
    assert recipe.tracker.run_id is None  # no MLflow run was started


# --- end to end on the in-process pool -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def evaluated(inputs, tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate-run")
    tracking = TrackingConfig(tracking_uri=f"sqlite:///{root / 'mlflow.db'}", artifact_root=str(root / "art"))
    finetune = Tracker(tracking)  # a finetune run's learning curve to read back
    finetune.start("finetune", {}, {"stage": "finetune"})
    for samples, ds in ((512, 10.0), (1024, 14.0), (1536, 21.0)):
        finetune.log_metrics({"val/driving_score": ds}, step=samples)
    finetune.end()
    overrides = _overrides(
        inputs,
        root,
        "suites=[bench2drive]",
        "route_limit=2",
        "seeds=2",
        "simulators.backend=local",
        "video.routes=[{suite: bench2drive, route_id: 1}]",
        f"finetune_run_id={finetune.run_id}",
    )
    recipe = EvaluateRecipe(load_config(EvaluateConfig, DEFAULT_CONFIG, overrides))
    return recipe, read_summary(run_stage(recipe)), root


def test_every_held_out_drive_is_one_line_of_the_held_out_log(evaluated):
    from clear.data.shards import sha256_file

    recipe, summary, root = evaluated
    lines = heldout_log.read(root / "heldout_log.jsonl")
    assert [line["policy"] for line in lines] == ["IL", "CLEAR", "expert"]
    for line in lines:
        label = line["policy"]
        assert line["suite"] == "bench2drive" and line["stage"] == "evaluate"
        assert line["identity"] == recipe.identity and line["mlflow_run_id"] == summary["run_id"]
        assert line["compared"] == ["IL", "CLEAR", "expert"] and line["baseline"] == "IL"
        assert line["routes"] == recipe.config.route_ids("bench2drive") and line["evaluation_seeds"] == 2
        assert line["episodes"] == 4 and line["commit"] == recipe.commit and line["route_limits"] == "short"
        table = summary["closed_loop"][label]["bench2drive"]
        for key in ("driving_score", "success_rate", "route_completion"):
            assert line["result"][key] == pytest.approx(table[key]), (label, key)
    assert lines[0]["checkpoint_sha256"] == sha256_file(Path(recipe.config.policies["IL"]))
    assert lines[2]["kind"] == "expert" and lines[2]["checkpoint_sha256"] == "expert"
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?|unknown \(\w+\)", recipe.commit)


def test_a_damaged_held_out_log_line_is_named_and_a_relative_log_in_a_ray_job_refused(tmp_path, monkeypatch):
    log = tmp_path / "heldout_log.jsonl"
    log.write_text('{"suite": "longest6"}\n{"suite": "bench2\n')
    with pytest.raises(ValueError, match=r"heldout_log.jsonl:2: not a JSON line"):
        heldout_log.read(log)
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", '{"metadata": {"job_submission_id": "x"}}')
    overrides = [f"runs_root={tmp_path / 'runs'}", f"tracking.tracking_uri=sqlite:///{tmp_path / 'm.db'}"]
    overrides += [f"tracking.artifact_root={tmp_path / 'art'}"]
    with pytest.raises(ConfigError, match=r"config key 'heldout_log': relative path"):
        load_config(EvaluateConfig, DEFAULT_CONFIG, overrides)
    with pytest.raises(ConfigError, match=r"config key 'heldout_log': 's3://b/log.jsonl' is an object-store URI"):
        load_config(EvaluateConfig, DEFAULT_CONFIG, [*overrides, "heldout_log=s3://b/log.jsonl"])


def _flat(values, prefix=""):
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def test_end_to_end_logs_tables_plots_and_video_to_mlflow(evaluated):
    recipe, summary, root = evaluated
    client = MlflowClient(tracking_uri=recipe.tracker.uri)
    run = client.get_run(recipe.tracker.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["stage"] == "evaluate"
    assert run.data.tags["simulator_node_ids"] == "local"  # simulators.backend=local: no Ray
    logged = {
        a.path
        for folder in ("results", "tables", "plots", "videos")
        for a in client.list_artifacts(run.info.run_id, folder)
    }
    assert {
        "results/episodes.csv",
        "tables/closed_loop.md",
        "tables/closed_loop.csv",
        "tables/differences.md",
        "tables/differences.csv",
        "tables/open_loop.md",
        "tables/open_loop.csv",
        "plots/suite_scores.png",
        "plots/learning_curve.png",
        "videos/bench2drive_route001_IL-vs-CLEAR.gif",
    } <= logged
    for png in ("suite_scores", "learning_curve"):
        assert (root / "runs" / "evaluate" / "latest" / "plots" / f"{png}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    csv_path = client.download_artifacts(run.info.run_id, "results/episodes.csv", str(root / "download"))
    results = read_csv(csv_path)
    assert len(results) == 3 * 2 * 2  # policies x routes x seeds
    for label in ("IL", "CLEAR", "expert"):
        expected = _flat(summarize(r for r in results if r.policy == label))
        got = _flat({k: v for k, v in summary["closed_loop"][label]["bench2drive"].items() if k != "driving_score_ci"})
        assert got.keys() == expected.keys()
        for key, value in expected.items():
            assert got[key] == value or (math.isnan(got[key]) and math.isnan(value)), key
        metric = client.get_metric_history(run.info.run_id, f"{label}/bench2drive/driving_score")[0].value
        assert metric == pytest.approx(summary["closed_loop"][label]["bench2drive"]["driving_score"])
    # MLflow holds what a user compares; infraction counts and rates, km and counts stay in the files.
    logged = client.get_run(run.info.run_id).data.metrics
    assert {"IL/bench2drive/route_completion", "CLEAR/bench2drive/driving_score_ci_low"} <= logged.keys()
    assert not [k for k in logged if "infractions" in k or k.endswith(("/distance_km", "/episodes", "/routes"))]
    assert all(k.rsplit("/", 1)[1] in ("driving_score", "ability_success_rate") for k in logged if "/abilities/" in k)
    # Every policy met the same routes with the same reset seeds (what the paired comparison needs).
    episodes = {
        label: {(r.route_id, r.seed) for r in results if r.policy == label} for label in ("IL", "CLEAR", "expert")
    }
    assert episodes["IL"] == episodes["CLEAR"] == episodes["expert"] and len(episodes["IL"]) == 4
    assert (
        summary["closed_loop"]["expert"]["bench2drive"]["driving_score"]
        > summary["closed_loop"]["IL"]["bench2drive"]["driving_score"]
    )
    differences = {(d["policy"], d["metric"]): d for d in summary["differences"]}
    assert set(differences) == {
        (p, m) for p in ("CLEAR", "expert") for m in ("driving_score", "success_rate", "route_completion")
    }

    open_loop = summary["open_loop"]
    assert set(open_loop) == {"IL", "CLEAR"}  # the expert has no VLA
    samples = read_manifest(recipe.config.open_loop.data_dir)["splits"]["val"]["samples"]
    assert open_loop["IL"]["samples"] == samples and open_loop["IL"]["l2_3s"] > open_loop["IL"]["l2_1s"] > 0
    assert open_loop["CLEAR"] == open_loop["IL"]  # the same frozen VLA inside: the residual is closed-loop only
    table = (root / "runs" / "evaluate" / "latest" / "tables" / "closed_loop.md").read_text()
    assert table.startswith("## bench2drive") and "| CLEAR | IL+RL |" in table


def test_video_stacks_the_plan_and_the_corrected_waypoints(evaluated):
    recipe, _, root = evaluated
    video = root / "runs" / "evaluate" / "latest" / "videos" / "bench2drive_route001_IL-vs-CLEAR.gif"
    frames = iio.imread(video, index=None)[..., :3]
    scale = recipe.config.video.scale
    assert frames.shape[1:3] == (2 * (16 + 64 * scale), 128 * scale)  # two captioned panels, IL over CLEAR
    first = frames[0].astype(int)
    red = (first[..., 0] > 200) & (first[..., 1] < 130) & (first[..., 2] < 130)
    yellow = (first[..., 0] > 200) & (first[..., 1] > 180) & (first[..., 2] < 100)
    for top in (0, 16 + 64 * scale):  # both panels show the executed command and the VLA plan around it
        panel = slice(top + 16, top + 16 + 64 * scale)
        assert red[panel].any() and yellow[panel].any()


def test_rows_driven_before_are_reused_and_named_and_force_or_damage_drives_them_again(inputs, tmp_path, monkeypatch):
    """A second evaluation with another CLEAR policy drives only that row: IL and the expert, same
    checkpoints, env, routes and seeds, come from the first run's rows, and its table says so."""
    import pipelines.evaluate as evaluate_stage
    from clear.eval.row_cache import ROWS_FOLDER
    from clear.runs.stages import StageOptions

    driven: list[str] = []
    drive_suite = evaluate_stage.drive_suite

    def counted(label, *args, **kwargs):
        driven.append(label)
        return drive_suite(label, *args, **kwargs)

    monkeypatch.setattr(evaluate_stage, "drive_suite", counted)
    quick = ["suites=[bench2drive]", "route_limit=2", "seeds=1", "simulators.backend=local", "video.routes=[]"]
    quick += ["open_loop.enabled=false"]

    every_drive: list[str] = []

    def evaluate(*extra, force=False):
        every_drive.extend(driven)
        driven.clear()
        config = load_config(EvaluateConfig, DEFAULT_CONFIG, _overrides(inputs, tmp_path, *quick, *extra))
        return read_summary(run_stage(EvaluateRecipe(config, StageOptions(force=force))))

    first = evaluate()
    assert sorted(driven) == ["CLEAR", "IL", "expert"] and first["reused_rows"] == {}
    second = evaluate(f"policies.CLEAR={inputs['control']}")
    assert driven == ["CLEAR"]  # IL and the expert were not driven again
    assert set(second["reused_rows"]) == {"IL", "expert"}
    assert second["reused_rows"]["IL"]["bench2drive"]["evaluate_run_id"] == first["run_id"]
    for label in ("IL", "expert"):
        assert second["closed_loop"][label] == first["closed_loop"][label], label
    table = Path(second["artifacts"]["closed_loop_md"]).read_text()
    assert "Reused rows" in table and "IL on bench2drive" in table and "CLEAR on" not in table
    episodes = {(r.policy, r.route_id, r.seed) for r in read_csv(second["artifacts"]["results"])}
    assert len(episodes) == 3 * 2 and {p for p, _, _ in episodes} == {"IL", "CLEAR", "expert"}

    assert evaluate(f"policies.CLEAR={inputs['control']}", force=True)["reused_rows"] == {}  # --force: all driven
    assert sorted(driven) == ["CLEAR", "IL", "expert"]
    rows = tmp_path / "runs" / ROWS_FOLDER
    il_row = next(path for path in rows.iterdir() if '"kind": "il"' in path.read_text())
    il_row.write_text(il_row.read_text()[:100])  # a damaged row file is driven again, and replaced
    third = evaluate("baseline=null")  # another evaluate identity, the first run's rows
    assert driven == ["IL"] and set(third["reused_rows"]) == {"CLEAR", "expert"}
    assert third["closed_loop"]["IL"] == first["closed_loop"]["IL"]  # the same episodes, driven again
    # The held-out log has a line per drive, forced and damaged ones included, and none for a reused row.
    every_drive.extend(driven)
    assert [line["policy"] for line in heldout_log.read(tmp_path / "heldout_log.jsonl")] == every_drive


def test_expert_row_on_sim_tagged_ray_actors(ray_cluster, inputs, tmp_path):
    """The default backend: the episodes run on the simulator-tagged node; a table without a baseline."""
    overrides = _overrides(
        inputs,
        tmp_path,
        "policies.IL=null",
        "policies.CLEAR=null",
        "baseline=null",
        "video.routes=[]",
        "open_loop.enabled=false",
        "suites=[bench2drive,longest6]",
        "route_limit=1",
        "seeds=1",
        "simulators.envs_per_actor=2",
        "simulators.groups_per_actor=1",
    )
    recipe = EvaluateRecipe(load_config(EvaluateConfig, DEFAULT_CONFIG, overrides))
    summary = read_summary(run_stage(recipe))
    run = MlflowClient(tracking_uri=recipe.tracker.uri).get_run(recipe.tracker.run_id)
    assert run.data.tags["simulator_node_ids"] == ray_cluster.sim_node_id
    assert set(summary["closed_loop"]["expert"]) == {"bench2drive", "longest6"}
    assert summary["differences"] == [] and summary["open_loop"] == {}
    assert {"differences_md", "open_loop_md"}.isdisjoint(summary["artifacts"])
    assert summary["closed_loop"]["expert"]["longest6"]["episodes"] == 1


def test_command_line_prints_the_closed_loop_table(inputs, tmp_path, capsys):
    expert_only = ["policies.IL=null", "policies.CLEAR=null", "baseline=null", "video.routes=[]"]
    quick = ["suites=[bench2drive]", "route_limit=1", "seeds=1", "simulators.backend=local"]
    summary = main(_overrides(inputs, tmp_path, *expert_only, *quick))
    out = capsys.readouterr().out
    assert out.startswith("## bench2drive") and "| expert | privileged |" in out
    assert out.strip() == Path(summary["artifacts"]["closed_loop_md"]).read_text().strip()
