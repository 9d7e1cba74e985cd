"""Which code made a result: the checkout's commit, "-dirty" when its tracked files differ from it."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def git_commit(root: Path = REPO_ROOT, ignore: Sequence[str] = ()) -> str:
    """``git rev-parse HEAD`` plus "-dirty" when ``git status --porcelain`` lists anything but the paths in
    ``ignore`` (relative to ``root``: a log the runs themselves append to must not make the next run
    "dirty"); "unknown (...)" without git or outside a checkout (a Ray job's working-dir copy has no .git)."""
    excludes = [f":(exclude){path}" for path in ignore]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()
        changes = subprocess.run(
            ["git", "status", "--porcelain", "--", ".", *excludes],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError) as error:
        return f"unknown ({type(error).__name__})"
    return head + ("-dirty" if changes else "")


HELDOUT_LOG = "results/heldout_log.jsonl"  # clear.eval.heldout_log.DEFAULT_PATH: appended by runs, not code


@lru_cache(maxsize=1)
def source_tags() -> dict[str, str]:
    """MLflow's source tags for a run this process starts (taken once per process, at its first run):
    the commit (the UI's Source column links it), whether the tree was dirty, and the command's script."""
    commit = git_commit(ignore=[HELDOUT_LOG])
    script = Path(sys.argv[0]).resolve() if sys.argv and sys.argv[0] else None
    try:
        name = str(script.relative_to(REPO_ROOT)) if script else "python"
    except ValueError:
        name = str(script)
    tags = {"mlflow.source.type": "LOCAL", "mlflow.source.name": name, "clear.source.commit": commit}
    if not commit.startswith("unknown"):
        tags["mlflow.source.git.commit"] = commit.removesuffix("-dirty")
        tags["clear.source.dirty"] = str(commit.endswith("-dirty")).lower()
    return tags
