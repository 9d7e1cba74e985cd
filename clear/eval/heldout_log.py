"""The held-out log: one JSON line per drive of a held-out suite, appended and never rewritten.

Held-out suites are for verdicts, not tuning. A verdict is only as trustworthy as the count of looks
behind it, so every time ``evaluate`` (and through it ``ablate`` and ``full``) drives a policy on
longest6 or bench2drive, it appends what was driven, by which code, and what came out, to
``results/heldout_log.jsonl`` (committed). A reproduction record cites the lines it used and counts the
drives before them. Rows reused from an earlier drive (``clear.eval.row_cache``) were not driven again
and add no line; ``--force`` drives them again and does.

The file is appended under an exclusive ``flock``, one ``write`` per line, so two evaluations finishing at
once cannot interleave their lines; a line is written whole or (a crash mid-write) the reader names the
bad line instead of guessing.

Lines without ``route_limits`` (the first six, commit fc664e7) predate LB2.0's rules: their episodes
ended by the short limits and their ``driving_score`` is what is now ``driving_score_extended`` (with the
speeding factor); their ``driving_score_lb20`` is what is now ``driving_score``.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from clear.runs.provenance import HELDOUT_LOG

DEFAULT_PATH = HELDOUT_LOG  # relative to the directory the stage runs in (the checkout)
RESULT_KEYS = ("driving_score", "driving_score_extended", "success_rate", "route_completion")


@dataclass(frozen=True)
class HeldoutDrive:
    """One policy driven on one held-out suite by one stage run."""

    time: str  # UTC, ISO 8601, when the drive finished
    commit: str  # the code that drove (clear.runs.provenance.git_commit)
    stage: str  # "evaluate"
    identity: str  # the evaluate stage's identity (its folder under <runs_root>/evaluate/)
    mlflow_run_id: str | None
    suite: str
    policy: str  # the table label
    kind: str  # il | finetuned | expert
    checkpoint_sha256: str  # "expert" for the privileged expert
    compared: list[str]  # every label of that evaluation, baseline first when there is one
    baseline: str | None
    routes: list[int]
    evaluation_seeds: int
    episodes: int
    route_limits: str  # the rule set that ended unfinished routes (DriveEnvConfig.route_limits)
    result: dict[str, float]  # RESULT_KEYS over routes (route means of the episodes)


def drive_entry(
    *,
    commit: str,
    identity: str,
    run_id: str | None,
    suite: str,
    policy: str,
    kind: str,
    checkpoint: str,
    labels: Sequence[str],
    baseline: str | None,
    routes: Sequence[int],
    seeds: int,
    route_limits: str,
    summary: Mapping[str, Any],
) -> HeldoutDrive:
    """The log line of one (policy, suite) drive; ``summary``: ``clear.eval.aggregate.summarize`` of it."""
    compared = ([baseline] if baseline else []) + [label for label in labels if label != baseline]
    return HeldoutDrive(
        time=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        commit=commit,
        stage="evaluate",
        identity=identity,
        mlflow_run_id=run_id,
        suite=suite,
        policy=policy,
        kind=kind,
        checkpoint_sha256=checkpoint,
        compared=compared,
        baseline=baseline,
        routes=[int(r) for r in routes],
        evaluation_seeds=int(seeds),
        episodes=int(summary["episodes"]),
        route_limits=route_limits,
        result={key: float(summary[key]) for key in RESULT_KEYS if key in summary},
    )


def append(path: str | Path, drive: HeldoutDrive) -> None:
    """Append ``drive`` as one line of ``path`` (created with its folder if missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(asdict(drive), sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)  # closing releases the flock


def read(path: str | Path) -> list[dict[str, Any]]:
    """Every line of the log, in order ([] when there is none yet); a damaged line is an error naming it."""
    path = Path(path)
    if not path.exists():
        return []
    drives = []
    for number, text in enumerate(path.read_text().splitlines(), start=1):
        try:
            drive = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}:{number}: not a JSON line of the held-out log ({error.msg})") from None
        if not isinstance(drive, dict) or "suite" not in drive:
            raise ValueError(f"{path}:{number}: not a held-out drive (no 'suite'): {text[:80]!r}")
        drives.append(drive)
    return drives
