"""chaos_finetune's read-back: the run's per-update metrics from MLflow, which kills each update absorbed,
the checkpoints written, and the report with its verdicts.
"""

from __future__ import annotations

import subprocess
from dataclasses import asdict
from pathlib import Path
from typing import Any

from _chaos_kills import Chaos, Kill

ROOT = Path(__file__).resolve().parents[1]  # the repository, whose git state the report records
HISTORY_KEYS = (
    "update",
    "samples",
    "env_steps",
    "dropped_steps",
    "lost_episodes",
    "rollout_seconds",
    "update_seconds",
    "elapsed_seconds",
    "ppo/minibatch_steps",
)
FINAL_KEYS = ("samples", "env_steps", "dropped_steps", "lost_episodes", "update")


# -- reading the run back -----------------------------------------------------------------------------------
def update_rows(client: Any, run_id: str) -> tuple[list[dict[str, float]], dict[str, int]]:
    """Per logged update (by step, the sample counter): the history keys, and each key's point count."""
    rows: dict[int, dict[str, float]] = {}
    counts: dict[str, int] = {}
    for key in HISTORY_KEYS:
        history = client.get_metric_history(run_id, key)
        counts[key] = len(history)
        for point in history:
            row = rows.setdefault(int(point.step), {"step": int(point.step), "logged_unix_s": float("nan")})
            row[key] = float(point.value)
            if key == "update":
                row["logged_unix_s"] = point.timestamp / 1000.0  # MetricBuffer.add: the update's end
    ordered = [rows[s] for s in sorted(rows)]
    for row in ordered:  # the update's rollout began before its PPO update and rollout (a lower bound)
        spent = row.get("update_seconds", float("nan")) + row.get("rollout_seconds", float("nan"))
        row["rollout_start_unix_s"] = row["logged_unix_s"] - spent
    return ordered, counts


def classify_kills(kills: list[Kill], rows: list[dict[str, float]], learner_kill: float | None, margin: float) -> None:
    """Set each sim kill's verdict: "counted" when its loss surely lands in a counted update."""
    incarnations = [
        [r for r in rows if learner_kill is None or r["logged_unix_s"] < learner_kill],
        [r for r in rows if learner_kill is not None and r["logged_unix_s"] >= learner_kill],
    ]
    windows = [
        (inc[0]["rollout_start_unix_s"] + margin, inc[-1]["rollout_start_unix_s"]) for inc in incarnations if inc
    ]
    for kill in kills:
        if kill.kind != "sim":
            continue
        if any(start <= kill.unix_s < end for start, end in windows):
            kill.verdict = "counted"
        elif learner_kill is not None and kill.unix_s < learner_kill and incarnations[0]:
            if kill.unix_s >= incarnations[0][-1]["rollout_start_unix_s"]:
                kill.verdict = "uncertain: after the start of the restored checkpoint's update (rolled back?)"
            else:
                kill.verdict = "uncertain: before or at the first rollout's start (pool start or reset)"
        elif rows and kill.unix_s >= rows[-1]["rollout_start_unix_s"]:
            kill.verdict = "uncertain: in the last update (the loss may never be noticed)"
        else:
            kill.verdict = "uncertain: before or at the restarted learner's first rollout (pool start or reset)"


def checkpoints(root: Path) -> list[dict[str, Any]]:
    """Every Ray Train checkpoint of the run: its counters, Adam step count and write time."""
    import torch

    from clear.rl.learner import TRAIN_STATE_FILE

    found = []
    # Each once: runs/finetune/latest links to the identity folder the glob also finds.
    paths = {p.resolve() for p in root.glob(f"runs/finetune/*/ray_train/*/checkpoint_*/{TRAIN_STATE_FILE}")}
    for path in sorted(paths):
        state = torch.load(path, map_location="cpu", weights_only=True)
        adam = state["optimizer"]["state"]
        found.append(
            {
                "dir": path.parent.name,
                "written_unix_s": path.stat().st_mtime,
                "counters": {k: int(v) for k, v in state["counters"].items()},
                "adam_steps": int(adam[0]["step"]) if adam else 0,
            }
        )
    return sorted(found, key=lambda c: c["counters"]["update"])


def git_state() -> dict[str, Any]:
    """The commit and the uncommitted platform files this run used (the tree is edited concurrently)."""

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {
        "commit": git("rev-parse", "HEAD"),
        "modified": git("status", "--porcelain", "clear", "pipelines").split("\n"),
    }


def finish_report(
    chaos: Chaos,
    client: Any,
    run_id: str | None,
    root: Path,
    config: Any,
    ray_train_metrics: dict,
    final: Path | None,
    margin: float,
) -> dict[str, Any]:
    sim = [k for k in chaos.kills if k.kind == "sim"]
    learner = [k for k in chaos.kills if k.kind == "learner"]
    learner_kill = learner[0].unix_s if learner else None
    report: dict[str, Any] = {"window_opened_unix_s": chaos.opened, "thread_errors": chaos.errors[-5:]}
    if run_id is None:
        report["summary"] = {"mlflow": None, "checks": {"mlflow_run_exists": False}, "ok": False}
        return report
    run = client.get_run(run_id)
    rows, counts = update_rows(client, run_id)
    classify_kills(chaos.kills, rows, learner_kill, margin)
    final_metrics = {k: run.data.metrics.get(k) for k in FINAL_KEYS}
    samples, env, dropped, lost, update = (final_metrics[k] or 0.0 for k in FINAL_KEYS)
    counted = sum(k.verdict == "counted" for k in sim)

    checks: dict[str, bool] = {
        "sim_kills_done": len(sim) == len(chaos.plan) - 1,
        "learner_killed_once": len(learner) == 1,
        "mlflow_run_finished": run.info.status == "FINISHED",
        "samples_reached_budget": samples >= config.total_samples,
        "env_steps_eq_samples_plus_dropped": env == samples + dropped,
    }
    # MLflow holds updates 1..N once each, in sample-counter order, every key at every update.
    updates = [int(r.get("update", -1)) for r in rows]
    checks["updates_logged_once_each"] = (
        bool(rows) and updates == list(range(1, len(rows) + 1)) and all(n == len(rows) for n in counts.values())
    )
    previous = dict.fromkeys(("samples", "env_steps", "dropped_steps"), 0.0)
    per_update_exact, batch_sized = True, True
    for row in rows:
        delta = {k: row.get(k, 0.0) - previous[k] for k in previous}
        per_update_exact &= delta["env_steps"] == delta["samples"] + delta["dropped_steps"]
        batch_sized &= delta["env_steps"] == config.ppo.total_batch
        previous = {k: row.get(k, 0.0) for k in previous}
    checks["every_update_env_steps_eq_samples_plus_dropped"] = per_update_exact
    if config.num_learners == 1:  # one learner is never preempted: every rollout is one total batch
        checks["every_update_env_steps_eq_total_batch"] = batch_sized
        checks["env_steps_eq_total_batch_x_updates"] = env == config.ppo.total_batch * update
    checks["no_splice_dropped_ge_lost"] = dropped >= lost
    checks["lost_episodes_ge_counted_sim_kills"] = lost >= counted
    checks["lost_episodes_le_envs_of_killed_actors"] = lost <= config.simulators.envs_per_actor * len(sim)

    saved = checkpoints(root)
    last = saved[-1] if saved else None
    minibatch_steps = sum(r.get("ppo/minibatch_steps", 0.0) for r in rows)
    checks["optimizer_restored_adam_steps_eq_logged"] = last is not None and last["adam_steps"] == minibatch_steps
    checks["final_checkpoint_counters_eq_mlflow"] = last is not None and all(
        last["counters"].get(k) == final_metrics[k] for k in FINAL_KEYS
    )
    exported = None
    if final is not None:  # the stage's output policy carries the counters it was trained through
        from clear.models.policy_checkpoint import load_policy_checkpoint

        exported = int(load_policy_checkpoint(final)[1]["extra"]["samples"])
    checks["finetuned_pt_samples_eq_mlflow"] = exported == samples

    restart: dict[str, Any] = {"learner_killed": bool(learner)}
    if learner_kill is not None:
        before = [r for r in rows if r["logged_unix_s"] < learner_kill]
        after = [r for r in rows if r["logged_unix_s"] >= learner_kill]
        restored = before[-1] if before else None
        restored_ckpt = [c for c in saved if restored and c["counters"]["update"] == int(restored["update"])]
        restart.update(
            {
                "new_worker_seen_after_kill_s": (
                    round(chaos.new_learner_seen_s - learner_kill, 1) if chaos.new_learner_seen_s else None
                ),
                "restored_update": int(restored["update"]) if restored else None,
                "restored_checkpoint": restored_ckpt[0]["dir"] if restored_ckpt else None,
                "first_update_after_restart": int(after[0]["update"]) if after else None,
                # Training time since the restored checkpoint's update ended: thrown away and redone.
                "seconds_redone": round(learner_kill - restored["logged_unix_s"], 1) if restored else None,
                "elapsed_seconds_before_after": (
                    [round(restored["elapsed_seconds"], 1), round(after[0]["elapsed_seconds"], 1)]
                    if restored and after
                    else None
                ),
            }
        )
        restart["resumed_from_checkpoint"] = bool(
            chaos.new_learner_seen_s
            and restored
            and after
            and restored_ckpt
            and restored_ckpt[0]["written_unix_s"] < learner_kill
            and int(after[0]["update"]) == int(restored["update"]) + 1
            and after[0]["elapsed_seconds"] < restored["elapsed_seconds"]  # a new process ran it
        )
    checks["learner_restarted_from_checkpoint"] = bool(restart.get("resumed_from_checkpoint"))

    report.update(
        {
            "ray_train_last_report": {k: ray_train_metrics.get(k) for k in FINAL_KEYS},
            "checkpoints": [{"dir": c["dir"], **c["counters"], "adam_steps": c["adam_steps"]} for c in saved],
            "logged_minibatch_steps": minibatch_steps,
            "updates": [
                {k: round(r.get(k, float("nan")), 2) for k in ("update", "env_steps", "dropped_steps", "lost_episodes")}
                | {"logged_s": round(r["logged_unix_s"] - (chaos.opened or 0.0), 1)}
                for r in rows
            ],
        }
    )
    report["summary"] = {
        "kills": {
            "sim": [asdict(k) for k in sim],
            "learner": [asdict(k) for k in learner],
            "sim_count": len(sim),
            "learner_count": len(learner),
            "sim_counted_for_sure": counted,
        },
        "mlflow": {"run_id": run_id, "status": run.info.status, "final_metrics": final_metrics},
        "accounting": {
            "env_steps": env,
            "samples_plus_dropped": samples + dropped,
            "lost_episodes": lost,
            "lost_bounds": [counted, config.simulators.envs_per_actor * len(sim)],
        },
        "learner_restart": restart,
        "checks": checks,
        "ok": all(checks.values()),
    }
    return report
