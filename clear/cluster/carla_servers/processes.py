"""Ports and process groups on this host: whether a port is taken, and stopping a server's whole group.

A CARLA server runs in its own session and process group (``CarlaUE4.sh`` runs the shipping binary as a
child), so stopping one signals the group: SIGTERM, SIGKILL after the grace, then a wait for it to empty.
"""

from __future__ import annotations

import errno
import logging
import os
import signal
import socket
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__package__)  # one logger for the package: "clear.cluster.carla_servers", as before

# Longest wait, after SIGKILL, for every member of a killed process group to be gone.
REAP_AFTER_KILL_S = 2.0
# Pause between checks while waiting for a signalled process group to empty.
_GROUP_POLL_S = 0.02


def port_in_use(port: int) -> bool:
    """Whether some socket on this host holds ``port`` (a bind on all interfaces fails).

    SO_REUSEADDR, as servers set it, so a port left in TIME_WAIT by a stopped server counts as free.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("", port))
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                return True
            raise
    return False


class PortInUseError(RuntimeError):
    """A port of the layout is held by a process the supervisor did not start."""


def _group_alive(pgid: int) -> bool:
    """Whether a process other than a zombie is in process group ``pgid``.

    Zombies do not count: an orphaned member is reparented to PID 1, and a PID 1 that is slow to reap
    (some container inits) would otherwise keep a stopped group "alive" for the whole grace period.
    Reads /proc where it exists (Linux); elsewhere asks the kernel, zombies included.
    """
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # a member changed user; it still exists
        return True
    proc = Path("/proc")
    if not proc.is_dir():
        return True
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # exited meanwhile
            continue
        # "pid (comm) state ppid pgrp ...": comm may hold spaces and parentheses, so split after the last ")".
        fields = stat[stat.rfind(")") + 2 :].split()
        if len(fields) >= 3 and int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        pass


def _wait_groups_gone(procs: Sequence[subprocess.Popen], deadline: float) -> list[subprocess.Popen]:
    """Poll until no group led by ``procs`` has a live member, or ``deadline``; the groups still alive."""
    remaining = list(procs)
    while remaining:
        for proc in remaining:
            proc.poll()  # reap the leader, or its zombie keeps the group alive
        remaining = [proc for proc in remaining if _group_alive(proc.pid)]
        if not remaining or time.monotonic() >= deadline:
            break
        time.sleep(_GROUP_POLL_S)
    return remaining


def stop_process_groups(procs: Sequence[subprocess.Popen], grace_s: float) -> None:
    """Stop every process group led by ``procs``: SIGTERM to all, SIGKILL to what is left after ``grace_s``.

    The groups are signalled together, so stopping N servers takes one grace period, not N. After a
    SIGKILL it waits up to ``REAP_AFTER_KILL_S`` for every member of the killed groups to be gone (the real
    CARLA binary under ``CarlaUE4.sh`` included), then reaps the leaders, so the longest stop is
    ``grace_s + 2 * REAP_AFTER_KILL_S``.
    """
    for proc in procs:
        _signal_group(proc.pid, signal.SIGTERM)
    remaining = _wait_groups_gone(procs, time.monotonic() + grace_s)
    for proc in remaining:
        log.warning("process group %d still alive %.1f s after SIGTERM: SIGKILL", proc.pid, grace_s)
        _signal_group(proc.pid, signal.SIGKILL)
    if remaining:
        for proc in _wait_groups_gone(remaining, time.monotonic() + REAP_AFTER_KILL_S):
            log.error("process group %d still alive %.1f s after SIGKILL", proc.pid, REAP_AFTER_KILL_S)
    for proc in procs:
        try:
            proc.wait(timeout=REAP_AFTER_KILL_S)
        except subprocess.TimeoutExpired:
            log.error("process %d did not exit after SIGKILL", proc.pid)
