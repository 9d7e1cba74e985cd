"""An ablation's report: the arms' table and their differences from the baseline arm (``action_space``,
``scaling``), or ``reproduce``'s three findings with verdicts (``clear.eval.reproduction``), written into
the ablation's parent folder (and ``reproduction.out_dir``).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from mlflow.exceptions import MlflowException

from clear.atomic import write_json_atomic, write_text_atomic
from clear.config import to_dict
from clear.eval import heldout_log, reproduction, reproduction_report
from clear.eval.ablation import ArmRun, ablation_markdown, arm_differences
from clear.eval.ablation_arms import REPRODUCE_CONTROL, REPRODUCE_WAYPOINT, Arm, baseline_arm, ladder_and_control
from clear.eval.tables import write_csv_rows
from clear.eval.verdict import VERDICTS
from clear.rollout.episode_result import EpisodeResult
from clear.runs.tracking import Tracker

TITLES = {"action_space": "RL action space", "scaling": "Effect of scaling", "reproduce": "Reproduction"}


def report_ablation(
    ablation: str,
    config: Any,
    arms: Sequence[Arm],
    runs: Sequence[ArmRun],
    rows: Sequence[Mapping[str, Any]],
    folder: Path,
) -> tuple[dict[str, Path], dict[str, float], list[dict[str, Any]]]:
    """``action_space`` / ``scaling``: the arms' table and their differences from the baseline arm."""
    differences = arm_differences(runs, baseline_arm(ablation, list(arms)), list(config.evaluate.suites))
    title = f"{TITLES[ablation]} ({config.ablation.seeds} training seeds per arm)"
    columns = list(arms[0].columns)
    files = {
        "table_md": write_text_atomic(
            folder / "tables" / "ablation.md", ablation_markdown(title, rows, differences, columns)
        ),
        "table_csv": write_csv_rows(folder / "tables" / "ablation.csv", rows),
        "differences_csv": write_csv_rows(folder / "tables" / "ablation_differences.csv", differences),
    }
    return files, {}, differences


def report_reproduction(
    config: Any,
    arms: Sequence[Arm],
    runs: Sequence[ArmRun],
    references: Mapping[str, ArmRun],
    provenance: dict[str, Any],
    folder: Path,
) -> tuple[dict[str, Path], dict[str, float], dict[str, Any]]:
    """``reproduce``: the three findings from the shared runs, written to the parent's folder and out_dir."""
    suites = list(config.evaluate.suites)
    ladder, control = ladder_and_control(arms)
    top = ladder[-1]

    def group(arm: Arm, label: str) -> tuple[str, list[ArmRun]]:
        return label, [r for r in runs if r.arm == arm.name]

    il, expert = references["IL"], references["expert"]
    findings = [
        reproduction.clear_vs_il(group(top, f"CLEAR-{top.name}"), il, expert, suites),
        reproduction.action_space(
            group(top, f"{REPRODUCE_WAYPOINT}-{top.name}"),
            group(control, f"{REPRODUCE_CONTROL}-{top.name}"),
            expert,
            suites,
        ),
        reproduction.scaling([group(a, f"{REPRODUCE_WAYPOINT}-{a.name}") for a in ladder], il, expert, suites),
    ]
    finished = time.time()
    provenance.update(
        finished=utc_timestamp(finished),
        wall_time_s=round(finished - provenance.pop("started_unix"), 1),
        training_seeds=list(range(config.ablation.seeds)),
        evaluate={key: to_dict(config.evaluate)[key] for key in ("suites", "route_limit", "seeds", "seed", "protocol")},
        arms={a.name: {"finetune": dict(a.finetune), **a.columns} for a in arms},
        protocol_checks=reproduction_report.protocol_checks(
            config.ablation.seeds, suites, config.evaluate.seeds, config.evaluate.route_limit
        ),
        heldout_log=heldout_drives(config.evaluate.heldout_log, provenance.pop("heldout_log_lines_before", None)),
    )
    record = reproduction_report.reproduction_record(findings, provenance)
    markdown = reproduction_report.reproduction_markdown(record)
    files = {
        "reproduction_md": write_text_atomic(folder / "tables" / "reproduction.md", markdown),
        "reproduction_json": write_json_atomic(folder / "tables" / "reproduction.json", record),
    }
    out = Path(config.reproduction.out_dir).resolve()  # outside the parent's folder: not in its complete marker
    write_text_atomic(out / "reproduction.md", markdown)
    write_json_atomic(out / "reproduction.json", record)
    # An MLflow metric per finding and state (1 for the finding's verdict), so a search can filter on it.
    metrics = {f"reproduction/{f.key}/{state}": float(f.verdict == state) for f in findings for state in VERDICTS}
    report = {
        "verdicts": {f.key: f.verdict for f in findings},
        "out_md": str(out / "reproduction.md"),
        "out_json": str(out / "reproduction.json"),
    }
    return files, metrics, report


def heldout_drives(log_path: str, lines_before: int | None) -> dict[str, Any]:
    """The held-out log lines this reproduction drove (those appended since it started) and the count of
    every drive before them. Rows it reused (``clear.eval.row_cache``) were driven by earlier lines."""
    total = len(heldout_log.read(log_path))
    before = total if lines_before is None else lines_before
    return {
        "path": log_path,
        "drives_before": before,
        "lines": list(range(before + 1, total + 1)),  # 1-based line numbers of this run's drives
        "note": "rows reused from an earlier run were driven by lines before these; every line is one "
        "(policy, held-out suite) drive",
    }


def reference_arm_runs(results: Sequence[EpisodeResult], labels: Sequence[str]) -> dict[str, ArmRun]:
    """The reference evaluation's episodes as one ``ArmRun`` per row (no training seed: seed 0 stands in)."""
    runs = {label: ArmRun(label, 0, tuple(r for r in results if r.policy == label)) for label in labels}
    empty = [label for label, run in runs.items() if not run.results]
    if empty:
        raise ValueError(f"the reference evaluation's results hold no episodes of {empty}")
    return runs


def pretrain_validation(tracker: Tracker, pretrain_run_id: str, ref_summary: Mapping[str, Any]) -> dict[str, Any]:
    """The pretrained VLA's open-loop numbers where they can be read: the pretrain run's last ``val_l2_*``
    / ``val_collision_rate*`` metrics on MLflow, and the reference evaluate's open-loop IL row."""
    found: dict[str, Any] = {}
    try:
        logged = tracker.client.get_run(pretrain_run_id).data.metrics
        found["pretrain_run"] = {
            k: v for k, v in sorted(logged.items()) if k.startswith(("val_l2", "val_collision_rate"))
        }
    except MlflowException as error:  # a store that lost the run: the record says so instead of failing
        found["pretrain_run"] = f"not reachable ({type(error).__name__})"
    if ref_summary.get("open_loop", {}).get("IL"):
        found["evaluate_open_loop_IL"] = ref_summary["open_loop"]["IL"]
    return found


def utc_timestamp(unix: float) -> str:
    return datetime.fromtimestamp(unix, tz=timezone.utc).isoformat(timespec="seconds")
