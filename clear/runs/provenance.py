"""Which code made a result: the checkout's commit, "-dirty" when its tracked files differ from it."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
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
