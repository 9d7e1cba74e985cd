"""The lock on a stage folder: one run of an identity at a time, and a refused second run says who holds it.

``<folder>/.lock`` is ``fcntl.flock``'d (exclusive, non-blocking) by the run in progress; it holds that
run's pid, host, start time, command line and MLflow run id, which a refused second run prints. flock
works on local file systems, and on NFS on Linux (where it is emulated by fcntl locks). A process
killed with SIGKILL releases it with its file descriptors.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from clear.config import StageInputError
from clear.runs.store import scrub

LOCK_FILE = ".lock"
LOCK_TRIES = 5  # a peer closing orphans holds a sibling's lock for milliseconds: retry briefly first
LOCK_RETRY_S = 0.1


class StageBusyError(StageInputError):
    """Another process runs the same stage identity (it holds the folder's lock)."""


def try_flock(fd: int, mode: int) -> bool:
    """``flock(fd, mode)`` without waiting: False if another process holds a conflicting lock."""
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


class FolderLock:
    """The exclusive lock of one stage folder (``name``: what a refusal calls the run, e.g. "prep abc123")."""

    def __init__(self, folder: Path, name: str):
        self.folder, self.name = folder, name
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock (the folder is made if missing), or raise ``StageBusyError`` naming its holder."""
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        for attempt in range(LOCK_TRIES):
            if try_flock(fd, fcntl.LOCK_EX):
                break
            if attempt == LOCK_TRIES - 1:
                holder = self._holder(fd)
                os.close(fd)
                raise StageBusyError(
                    f"{self.name} is already running in {self.folder}: {holder}. Wait "
                    "for it to finish or stop it; this run changed nothing"
                )
            time.sleep(LOCK_RETRY_S)
        self._fd = fd

    def _holder(self, fd: int) -> str:
        try:
            info = json.loads(os.pread(fd, 1 << 16, 0).decode())
            started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(info["started_unix"])))
            return (
                f"pid {info['pid']} on {info['host']} since {started} "
                f"(MLflow run {info.get('mlflow_run_id') or 'not started yet'}; command: {info.get('argv', '?')})"
            )
        except (OSError, ValueError, KeyError, TypeError):
            return f"another process holds its lock {self.folder / LOCK_FILE}"

    def write_holder(self, mlflow_run_id: str | None) -> None:
        """Record this process (and its MLflow run, once started) in the lock file, for a refused peer."""
        assert self._fd is not None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started_unix": time.time(),
            "argv": scrub(" ".join(sys.argv)),
            "mlflow_run_id": mlflow_run_id,
        }
        # Written in place: the lock belongs to this file's inode, which a rename would replace.
        data = json.dumps(info).encode()
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, data, 0)

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
