"""pipelines/ablate.py's arms (clear/eval/ablation_arms.py) and config checks, and the ablation tables and
report (clear/eval/ablation.py, ablation_report.py).

The whole ablation, run as a Ray job against an MLflow server, is tests/test_services.py's one job."""

from __future__ import annotations

import json
import math
import re
import subprocess
from dataclasses import replace

import pytest

from clear.config import ConfigError, load_config, to_dict
from clear.eval.ablation import ArmRun, ablation_markdown, arm_differences, arm_rows, pooled
from clear.eval.ablation_arms import arms_of, baseline_arm, check_reproduce, ladder_and_control, run_order
from clear.eval.ablation_report import reference_arm_runs, report_reproduction
from clear.eval.aggregate import summarize
from clear.eval.verdict import VERDICTS
from clear.rollout.episode_result import EpisodeResult
from clear.runs.provenance import git_commit
from pipelines.ablate import DEFAULT_CONFIG, AblateConfig, arm_finetune_config, command_provenance, main


def _config(*overrides: str) -> AblateConfig:
    return load_config(AblateConfig, DEFAULT_CONFIG, list(overrides))


def test_action_space_arms_share_one_budget_and_differ_only_in_the_action_space():
    config = _config("finetune.total_samples=1000", "ablation.scale=2.0")
    arms = arms_of("action_space", config)
    assert [a.name for a in arms] == ["waypoint", "control"] and baseline_arm("action_space", arms) == "control"
    assert {a.finetune["total_samples"] for a in arms} == {2000}
    finetune = arm_finetune_config(config, arms[1], seed=1, pretrain_checkpoint="/x/vla.pt")
    assert finetune.policy.action_space == "control" and finetune.env.action_space == "control"
    assert finetune.seed == 1 and finetune.total_samples == 2000
    assert config.finetune.policy.action_space == "waypoint"  # the shared config is not changed


def test_scaling_ladder_keeps_the_papers_ratio_and_states_updates():
    config = _config("ablation.scale=0.5")
    arms = arms_of("scaling", config)
    samples = [a.columns["samples"] for a in arms]
    assert samples == [1024, 4096, 10240] and samples[1] / samples[0] == 4 and samples[2] / samples[0] == 10
    assert [a.columns["updates"] for a in arms] == [4, 8, 20]  # batches 256 / 512 / 512
    assert arms[2].finetune["ppo.total_batch"] == 512 and baseline_arm("scaling", arms) == "10M"


def test_reproduce_runs_the_scaling_ladder_configs_plus_control_at_the_top_budget():
    # The shared runs are literally the same finetune configs, so the stage cache (by identity) makes
    # reproduce and scaling spend the budget once; control differs from the top point in the action space only.
    config = _config("ablation.scale=0.5")
    arms = arms_of("reproduce", config)
    ladder, control = ladder_and_control(arms)
    assert [a.name for a in arms] == ["10M", "40M", "100M", "control"] and [a.name for a in ladder] == [
        "10M",
        "40M",
        "100M",
    ]
    # The top budget's two arms run first (findings 1 and 2), then the smaller points, largest first.
    assert [a.name for a in run_order("reproduce", arms)] == ["100M", "control", "40M", "10M"]
    assert run_order("scaling", arms_of("scaling", config)) == arms_of("scaling", config)
    for mine, theirs in zip(ladder, arms_of("scaling", config), strict=True):
        assert mine.name == theirs.name and mine.columns == theirs.columns
        ours = arm_finetune_config(config, mine, 2, "/x/vla.pt")
        assert to_dict(ours) == to_dict(arm_finetune_config(config, theirs, 2, "/x/vla.pt"))
    top = arm_finetune_config(config, ladder[-1], 0, "/x/vla.pt")
    other = arm_finetune_config(config, control, 0, "/x/vla.pt")
    assert other.policy.action_space == other.env.action_space == "control" and top.policy.action_space == "waypoint"
    assert (other.total_samples, other.ppo.total_batch, other.ppo.minibatch) == (10240, 512, 128)
    assert control.columns == {"samples": 10240, "batch": "512/128", "updates": 20}
    check_reproduce(config, arms)  # the default config is a valid reproduction


@pytest.mark.parametrize(
    "override, key",
    [
        ("ablation.references=false", "ablation.references"),
        ("evaluate.suites=[longest6]", "evaluate.suites"),
        ("ablation.ladder=[{name: control},{name: b, total_samples: 9000}]", "ablation.ladder"),
        ("ablation.ladder=[{name: a},{name: b}]", "ablation.ladder"),  # the same budget twice: no top point
    ],
)
def test_what_reproduce_needs_is_refused_naming_the_key(override, key):
    config = _config(override)
    with pytest.raises(ConfigError, match=f"config key '{key}'"):
        check_reproduce(config, arms_of("reproduce", config))


def test_reproduce_refuses_a_relative_results_folder_in_a_ray_job_only(monkeypatch):
    config = _config()
    arms = arms_of("reproduce", config)
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", '{"metadata": {"job_submission_id": "x"}}')
    with pytest.raises(ConfigError, match="config key 'reproduction.out_dir': relative path 'results' in a Ray job"):
        check_reproduce(config, arms)


def test_reproduce_refuses_a_config_before_any_work(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", "evaluate.suites=[longest6]", f"runs_root={tmp_path / 'runs'}"])
    assert exit_info.value.code == 2 and "config key 'evaluate.suites'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_reference_rows_come_from_the_reference_evaluations_episodes_and_git_is_optional(tmp_path):
    episodes = _episodes("IL", {0: 10.0}) + _episodes("expert", {0: 90.0})
    runs = reference_arm_runs(episodes, ("IL", "expert"))
    assert {r.policy for r in runs["IL"].results} == {"IL"} and len(runs["expert"].results) == 2
    with pytest.raises(ValueError, match="no episodes of \\['CLEAR'\\]"):
        reference_arm_runs(episodes, ("IL", "CLEAR"))
    assert git_commit(tmp_path).startswith("unknown")  # not a checkout: recorded, not fatal


def test_the_commit_is_dirty_for_a_changed_file_but_not_for_the_held_out_log_runs_append_to(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "results").mkdir()
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "results" / "heldout_log.jsonl").write_text("")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    head = git_commit(tmp_path)
    assert re.fullmatch(r"[0-9a-f]{40}", head)
    (tmp_path / "results" / "heldout_log.jsonl").write_text('{"suite": "longest6"}\n')
    assert git_commit(tmp_path) == head + "-dirty"
    assert git_commit(tmp_path, ignore=["results/heldout_log.jsonl"]) == head
    (tmp_path / "code.py").write_text("x = 2\n")
    assert git_commit(tmp_path, ignore=["results/heldout_log.jsonl"]) == head + "-dirty"


@pytest.mark.parametrize(
    "override, key",
    [
        ("reproduction.out_dir=' '", "reproduction.out_dir"),
        ("ablation.ladder=[{name: 'a b'},{name: b}]", "ablation.ladder.0.name"),
        ("ablation.seeds=0", "ablation.seeds"),
        ("ablation.scale=0", "ablation.scale"),
        ("ablation.action_spaces=[waypoint]", "ablation.action_spaces"),
        ("ablation.action_spaces=[waypoint,steer]", "ablation.action_spaces"),
        ("ablation.ladder=[{name: a}]", "ablation.ladder"),
        ("ablation.ladder=[{name: a},{name: b, total_batch: 0}]", "ablation.ladder.1.total_batch"),
    ],
)
def test_bad_ablation_config_names_the_key(override, key):
    with pytest.raises(ConfigError, match=f"config key '{key}"):
        _config(override)


def test_an_arm_the_finetune_stage_refuses_is_an_error_before_any_work(tmp_path, capsys):
    # A ladder batch of 30 does not split over the 4 envs: the arm is refused before any stage starts.
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "scaling",
                "ablation.ladder=[{name: 10M, total_batch: 30, minibatch: 10},{name: 40M}]",
                f"runs_root={tmp_path / 'runs'}",
            ]
        )
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ablation arm '10M'" in err[0] and "ppo.total_batch" in err[0]
    assert not (tmp_path / "runs").exists()


def test_unknown_ablation_is_refused(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["dropout"])
    assert exit_info.value.code == 2 and "invalid choice: 'dropout'" in capsys.readouterr().err


def _episodes(policy: str, ds_by_route: dict[int, float], seeds=(7, 8)) -> tuple[EpisodeResult, ...]:
    out = []
    for route, ds in ds_by_route.items():
        for seed in seeds:
            metrics = {
                "driving_score": ds + seed - 7.5,  # the two evaluation seeds average to ds
                "success": ds > 50,
                "route_completion": min(100.0, ds + 10),
                "driving_score_extended": ds,
                "efficiency": 50.0,
                "comfort": 50.0,
                "distance": 400.0,
                "infractions": {"collision_vehicle": 0},
            }
            out.append(EpisodeResult("bench2drive", route, "merging", seed, policy, metrics))
    return tuple(out)


def _runs() -> list[ArmRun]:
    return [
        ArmRun("waypoint", 0, _episodes("waypoint", {0: 60.0, 1: 40.0}), {"samples": 100}),
        ArmRun("waypoint", 1, _episodes("waypoint", {0: 70.0, 1: 50.0}), {"samples": 100}),
        ArmRun("control", 0, _episodes("control", {0: 30.0, 1: 20.0}), {"samples": 100}),
        ArmRun("control", 1, _episodes("control", {0: 40.0, 1: 30.0}), {"samples": 100}),
    ]


def test_arm_rows_report_training_seeds_as_spread_and_references_beside():
    reference = summarize(_episodes("IL", {0: 10.0, 1: 20.0}))
    rows = arm_rows(_runs(), ["bench2drive"], {"IL": {"bench2drive": reference}})
    waypoint, control, il = rows
    assert waypoint["row"] == "waypoint" and waypoint["training_seeds"] == 2 and waypoint["samples"] == 100
    assert waypoint["driving_score_mean"] == pytest.approx(55.0)  # seed means 50 and 60
    assert waypoint["driving_score_std"] == pytest.approx(math.sqrt(50.0))  # sample std of (50, 60)
    assert (waypoint["driving_score_min"], waypoint["driving_score_max"]) == (50.0, 60.0)
    assert control["driving_score_mean"] == pytest.approx(30.0)
    assert il["row"] == "IL" and il["training_seeds"] == 0 and il["driving_score_mean"] == pytest.approx(15.0)
    assert math.isnan(il["driving_score_std"])
    table = ablation_markdown("RL action space", rows, [], ["samples"])
    assert "| waypoint | 100 | 2 | 55.0 ± 7.1" in table and "| IL |  | - | 15.0" in table


def test_arm_difference_is_paired_over_routes_with_every_training_seed_pooled():
    runs = _runs()
    differences = arm_differences(runs, "control", ["bench2drive"])
    ds = next(d for d in differences if d["metric"] == "driving_score")
    # Route 0: waypoint (60+70)/2 - control (30+40)/2 = 30; route 1: 45 - 25 = 20; mean 25.
    assert ds["arm"] == "waypoint" and ds["difference"] == pytest.approx(25.0) and ds["routes"] == 2
    assert 20.0 <= ds["ci_low"] <= ds["ci_high"] <= 30.0
    pooled_results = pooled([r for r in runs if r.arm == "waypoint"], "bench2drive")
    assert len({(r.route_id, r.seed) for r in pooled_results}) == 8  # 2 training x 2 eval seeds x 2 routes
    with pytest.raises(ValueError, match="baseline arm 'random'"):
        arm_differences(runs, "random", ["bench2drive"])


def test_reproduce_report_writes_the_verdicts_to_out_dir_and_the_parent_folder(tmp_path):
    # The glue from (arm, seed) runs to the three findings, on synthetic episodes: no stage runs.
    log = tmp_path / "heldout_log.jsonl"
    config = _config("ablation.seeds=2", f"reproduction.out_dir={tmp_path / 'results'}", f"evaluate.heldout_log={log}")
    log.write_text("".join(f'{{"suite": "longest6", "n": {n}}}\n' for n in range(3)))
    arms = arms_of("reproduce", config)
    ds = {"10M": 30.0, "40M": 40.0, "100M": 60.0, "control": 50.0, "IL": 20.0, "expert": 90.0}

    def episodes(label: str) -> tuple[EpisodeResult, ...]:
        return tuple(
            replace(r, suite=suite)
            for suite in ("longest6", "bench2drive")
            for r in _episodes(label, {0: ds[label], 1: ds[label] + 10.0})
        )

    runs = [ArmRun(a.name, s, episodes(a.name), dict(a.columns)) for a in arms for s in range(2)]
    references = reference_arm_runs(episodes("IL") + episodes("expert"), ("IL", "expert"))
    provenance = command_provenance(["reproduce", "ablation.seeds=2"]) | {"heldout_log_lines_before": 1}
    files, metrics, report = report_reproduction(config, arms, runs, references, provenance, tmp_path / "parent")
    record = json.loads((tmp_path / "results" / "reproduction.json").read_text())
    assert (tmp_path / "results" / "reproduction.md").read_text() == files["reproduction_md"].read_text()
    assert record["command"] == "python pipelines/ablate.py reproduce ablation.seeds=2" and record["wall_time_s"] >= 0
    assert record["evaluate"]["suites"] == ["longest6", "bench2drive"] and record["training_seeds"] == [0, 1]
    assert record["arms"]["control"]["finetune"]["policy.action_space"] == "control"
    # DS 65 vs IL's 25 (2.6x), waypoint 65 vs control 55, ladder 35 < 45 < 65 at 1 : 4 : 10; every route
    # differs by the same amount, so each CI is one point, above zero.
    keys = ("clear_vs_il", "action_space", "scaling")
    assert report["verdicts"] == record["verdicts"] == {k: "holds" for k in keys}
    assert metrics == {f"reproduction/{k}/{state}": float(state == "holds") for k in keys for state in VERDICTS}
    assert record["protocol_checks"]["training_seeds_per_arm"]["passed"] is False  # 2 < 5 seeds, said so
    # The held-out log's lines since the run started are the ones it drove; the count before is the looks.
    assert record["heldout_log"]["drives_before"] == 1 and record["heldout_log"]["lines"] == [2, 3]
    assert "heldout_log_lines_before" not in record


def test_every_run_carries_its_source_commit_and_command(tmp_path):
    from mlflow.tracking import MlflowClient

    from clear.runs.provenance import source_tags
    from clear.runs.tracking import Tracker, TrackingConfig

    tracker = Tracker(TrackingConfig(f"sqlite:///{tmp_path / 'mlflow.db'}", artifact_root=str(tmp_path / "art")))
    run_id = tracker.start("a run", {"x": 1}, {"stage": "prep"})
    tags = MlflowClient(tracker.uri).get_run(run_id).data.tags
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert tags["mlflow.source.git.commit"] == head and tags["clear.source.dirty"] in ("true", "false")
    assert tags["clear.source.commit"].startswith(head) and tags["mlflow.source.type"] == "LOCAL"
    assert tags["mlflow.source.name"] == source_tags()["mlflow.source.name"] and tags["stage"] == "prep"
