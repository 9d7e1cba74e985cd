"""The main jobs run end to end on the embedded local default (as their own processes, like a user)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from clear.eval import heldout_log

ROOT = Path(__file__).resolve().parents[1]


def test_sim_demo_runs_and_writes_its_outputs(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [
            sys.executable,
            "pipelines/sim_demo.py",
            "episodes=3",
            f"output_dir={out}",
            "pool.num_actors=1",
            "record_route_id=20",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**__import__("os").environ, "RAY_AUTH_MODE": "disabled", "SDL_VIDEODRIVER": "dummy"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 3
    assert 0.0 <= summary["expert"]["driving_score"] <= 100.0
    assert (out / "episode.gif").stat().st_size > 0


def test_sim_demo_rejects_a_bad_key_before_starting_ray(tmp_path):
    proc = subprocess.run(
        [sys.executable, "pipelines/sim_demo.py", "pool.num_actorz=1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "config key 'pool.num_actorz'" in proc.stderr
    assert "Started a local Ray instance" not in proc.stderr


@pytest.mark.timeout(900)  # the session's tiny pipeline (conftest) runs in this test's setup when it is first
@pytest.mark.slow
def test_full_pipeline_runs_prep_then_pretrain_then_finetune(tiny_pipeline):
    # conftest's tiny_pipeline ran pipelines/full.py as its own process with the relative default runs
    # folder and MLflow store (as in `make run`): Ray tasks and Ray Train workers run elsewhere, so this
    # checks they all land under the job's working directory.
    summary, root = tiny_pipeline.summary, tiny_pipeline.root
    stages, runs = summary["stages"], root / "runs"
    for name, output in (("prep", ""), ("pretrain", "vla.pt"), ("finetune", "finetuned.pt")):
        folder = runs / name / stages[name]["identity"]
        assert Path(stages[name]["folder"]) == folder and (folder / "complete.json").is_file()
        assert (runs / name / "latest").resolve() == folder  # the documented pointer to the last run
        assert stages[name]["reused_from"] is None  # a first run makes everything
        if output:
            assert Path(next(iter(stages[name]["outputs"].values()))) == folder / output
            assert (folder / output).is_file()
    assert (runs / "prep" / "latest" / "manifest.json").is_file() and (root / "mlflow.db").is_file()
    assert stages["prep"]["metrics"]["train_samples"] > 0 and stages["prep"]["metrics"]["val_samples"] > 0
    assert stages["finetune"]["metrics"]["samples"] == 128
    # evaluate: the IL row from pretrain's checkpoint, CLEAR from finetune's, the learning curve from its run
    evaluate = json.loads((runs / "evaluate" / "latest" / "summary.json").read_text())
    assert set(evaluate["closed_loop"]) == {"IL", "CLEAR", "expert"}
    assert evaluate["modes"]["IL"] != evaluate["modes"]["CLEAR"]
    assert Path(evaluate["artifacts"]["learning_curve_png"]).is_file()
    # Run in its working directory as `make run` is, it logged each row's held-out drive to results/ there.
    drives = heldout_log.read(root / "results" / "heldout_log.jsonl")
    assert [(d["policy"], d["suite"]) for d in drives] == [(p, "bench2drive") for p in ("IL", "CLEAR", "expert")]
    assert {d["identity"] for d in drives} == {stages["evaluate"]["identity"]}
    stdout = tiny_pipeline.stdout
    assert "| IL" in stdout and "| CLEAR" in stdout and "mlflow ui --backend-store-uri" in stdout
    # Under the table: whether CLEAR beat IL at this budget, with its interval, and where the findings are.
    assert "bench2drive: CLEAR - IL DS " in stdout and "one training seed at 128 samples" in stdout
    assert "results/reproduction.md" in stdout
    # A quiet console: Ray Train's report dicts and checkpoint paths stay out (cluster.train_log_level WARNING).
    console = (root / "stderr.txt").read_text()
    assert "Reporting training result" not in console and "Checkpoint successfully created" not in console
    # One line as each stage starts and ends; the evaluation's episodes on one progress bar, not in lines.
    for name in ("prep 2 routes", "pretrain tiny 1 ep", "finetune waypoint 128 seed 0", "evaluate IL/CLEAR/expert"):
        assert f"{name}: started (identity " in console and f"{name}: done in " in console, name
    assert "evaluate: 100%" in console and "routes x seeds" not in console
    assert "Creating initial MLflow database tables" not in console and "Ray already initialised" not in console
    # The parent run carries the headline numbers, so two pipelines compare without opening children.
    from mlflow.tracking import MlflowClient

    # Run names say what each run is; the identity is a tag (and names the Ray Train run, which resumes by it).
    client = MlflowClient(f"sqlite:///{root / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("clear").experiment_id])
    names = {run.data.tags.get("stage", ""): run.info.run_name for run in runs}
    assert names == {
        "full": "pipeline",
        "prep": "prep 2 routes",
        "pretrain": "pretrain tiny 1 ep",
        "finetune": "finetune waypoint 128 seed 0",
        "evaluate": "evaluate IL/CLEAR/expert",
    }, names
    assert {run.data.tags["stage_identity"] for run in runs if run.data.tags["stage"] == "evaluate"} == {
        stages["evaluate"]["identity"]
    }

    parent = MlflowClient(f"sqlite:///{root / 'mlflow.db'}").get_run(summary["parent_run_id"]).data.metrics
    assert parent["bench2drive/CLEAR/driving_score"] == pytest.approx(
        evaluate["closed_loop"]["CLEAR"]["bench2drive"]["driving_score"]
    )
    assert {"bench2drive/CLEAR_minus_IL/driving_score_ci_low", "bench2drive/expert/success_rate"} <= set(parent)


def test_full_pipeline_validates_every_stage_before_work(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "pipelines/full.py"), "pretrain.model.preset=huge"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "config key 'pretrain.model.preset'" in proc.stderr  # the full dotted key
    assert not (tmp_path / "runs").exists()  # nothing was written
    proc = subprocess.run(
        [sys.executable, str(ROOT / "pipelines/full.py"), "finetune.simulators.envs_per_actor=6"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "'finetune.ppo.total_batch'" in proc.stderr
    assert not (tmp_path / "runs").exists()
