"""CARLA server supervision on a simulator node: N servers per GPU on distinct ports, kept alive.

Why: at the paper's scale every V100 runs two CARLA servers, and the simulator actor on that GPU drives
its envs through them. A CARLA server crashes (Unreal segfaults, GPU resets, OOM kills) or stops
answering; the simulator pool then loses the episodes in flight (``clear.rollout.sim_recovery``) and
needs a fresh server on the same port to reset onto. ``CarlaServerSupervisor`` is that node-local
guarantee: it starts ``servers_per_gpu`` servers on every GPU listed, each on its own port block,
health-checks them, restarts a dead or unresponsive one with capped exponential back-off, and gives up
(so that systemd or whoever runs it notices) once one restarts too often. ``python -m
clear.cluster.carla_servers`` runs it in the foreground until SIGTERM (``infra/carla/``: a systemd
unit, and the autossh tunnel for CARLA hosts outside the Ray cluster).

Port layout. Server ``i`` (GPU-major: the servers of ``gpus[0]`` first) gets the rpc port
``base_port + i * port_stride``. A CARLA server binds three TCP ports: the rpc port N, the streaming
port N+1 and the secondary (multi-GPU) port N+2. Sources: the CARLA docs, "Quickstart extras" /
command-line options (carla.readthedocs.io/en/latest/ext_quickstart/: "-carla-rpc-port=N - Listen for
client connections at port N. Streaming port is set to N+1 by default."), the multi-GPU page
(carla.readthedocs.io/en/0.9.15/adv_multigpu/: the primary listens for secondaries on 2002 by default),
and ``UCarlaSettings::LoadSettings`` in CARLA's ``Carla/Settings/CarlaSettings.cpp``
(``RPCPort = Value; StreamingPort = Value + 1u; SecondaryPort = Value + 2u;``). So ``port_stride`` must
be at least 3. The supervisor passes all three ports explicitly (``ServerSpec``'s port properties), so
the layout does not depend on a CARLA version's defaults, and it never uses ``-carla-streaming-port=0``
(a random port): the tunnel in ``infra/carla/`` must know the streaming port in advance.

Traffic Manager port. CARLA's Traffic Manager is not part of the server: it runs in the client process
and binds its own port on the *client's* host (CARLA's default 8000), so two clients on one host need two
TM ports. With the default ``port_stride`` 4, rpc+3 is bound by no server and forwarded by no tunnel:
it is the natural TM port of the client driving that server (``CarlaConnectionConfig.traffic_manager_port``
carries it; nothing uses it yet).

GPU selection. Each server runs with ``CUDA_VISIBLE_DEVICES=<gpu>`` and ``gpu_args`` (default
``-graphicsadapter=<gpu>``, the Unreal flag CARLA users pass to pick the Vulkan adapter; the multi-GPU
docs use the equivalent ``-ini:[/Script/Engine.RendererSettings]:r.GraphicsAdapter=<gpu>``). Vulkan
numbers adapters in its own order, which need not match ``nvidia-smi``'s: check with ``nvidia-smi``
that each server landed on its GPU (``infra/carla/README.md``). Not verified here (no GPU, no CARLA).

Health. A server is healthy when a TCP connect to its rpc port succeeds within ``health_timeout_s``
(``clear.sim_link.server_alive``: a plain socket, no ``carla`` import). A new server has
``startup_timeout_s`` to start answering (CARLA takes tens of seconds to load a map); after it answered
once, ``unhealthy_checks`` failed checks in a row count as a hang. What this cannot see: a process that
is frozen while its listening socket stays open still passes (the kernel completes the TCP handshake);
the simulator pool's ``step_timeout_s`` catches that case on the client side.

Restarts. A server that exited, or failed its health checks (then it is stopped first), is started again
after ``backoff_delay(attempt, backoff_base_s, backoff_cap_s)`` = ``backoff_base_s * 2**(attempt-1)``
capped at ``backoff_cap_s`` (the CARLA client's back-off function, ``clear.envs.carla.connection``),
where ``attempt`` counts the failures since the server last stayed healthy for ``healthy_reset_s``.
Every failure is logged with the server's index, rpc port, GPU, exit code and attempt number. More than
``max_restarts`` restarts within ``restart_window_s`` and the supervisor gives up on that server:
``gave_up()`` turns true and the command line exits with status 1 after stopping the rest, so a systemd
``Restart=on-failure`` starts everything afresh after its own delay.

Processes. Each server starts in its own session and process group (``CarlaUE4.sh`` runs the
``CarlaUE4-Linux-Shipping`` binary as a child; signalling the shell alone would orphan it). Stopping a
server signals its whole group: SIGTERM, then SIGKILL after ``stop_grace_s``, then waits up to
``REAP_AFTER_KILL_S`` for every member of the group to be gone. A server whose leader
exited has the rest of its group stopped the same way before it is started again. The monitor checks
the servers one after another, so a stop that takes the whole grace delays the others' checks as long.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from clear.config import ConfigError, check, error_line, load_config
from clear.sim_link import backoff_delay, server_alive

log = logging.getLogger(__name__)

# TCP ports one CARLA server binds, from its rpc port N: N (rpc), N+1 (streaming), N+2 (secondary).
PORTS_PER_SERVER = 3
# Flags that set a server's ports; the supervisor sets them itself, so user arguments must not.
PORT_FLAGS = (
    "-carla-rpc-port",
    "-carla-streaming-port",
    "-carla-secondary-port",
    "-carla-port",
    "-world-port",
    "-carla-world-port",
)
# Longest wait, after SIGKILL, for every member of a killed process group to be gone.
REAP_AFTER_KILL_S = 2.0
# Pause between checks while waiting for a signalled process group to empty.
_GROUP_POLL_S = 0.02


def _default_server_args() -> list[str]:
    return ["-RenderOffScreen", "-nosound"]


def _default_gpu_args() -> list[str]:
    return ["-graphicsadapter={gpu}"]


@dataclass
class CarlaServersConfig:
    """Which CARLA servers run on this node, on which GPUs and ports, and how they are kept alive."""

    # The CARLA launcher (CarlaUE4.sh of a packaged release), run directly: it must be executable.
    executable: str = "/opt/carla/CarlaUE4.sh"
    # GPU indices to run servers on (CUDA_VISIBLE_DEVICES and the {gpu} of gpu_args).
    gpus: list[int] = field(default_factory=lambda: [0])
    # CARLA servers per GPU (the paper: 2 per V100).
    servers_per_gpu: int = 2
    # rpc port of server 0; server i listens on base_port + i * port_stride (and +1, +2, see the module doc;
    # +3 is left for the Traffic Manager of the client driving that server).
    base_port: int = 2000
    # Distance between consecutive servers' rpc ports; >= 3 (rpc, streaming, secondary).
    port_stride: int = 4
    # Arguments every server gets before its ports: headless rendering, no audio device.
    server_args: list[str] = field(default_factory=_default_server_args)
    # Per-GPU arguments, "{gpu}" replaced by the server's GPU index (empty: CUDA_VISIBLE_DEVICES only).
    gpu_args: list[str] = field(default_factory=_default_gpu_args)
    # Further arguments for every server, last on its command line (e.g. -quality-level=Low).
    extra_args: list[str] = field(default_factory=list)
    # Address the health check connects to (the servers run on this host).
    health_host: str = "127.0.0.1"
    # Longest wait for one health-check TCP connect.
    health_timeout_s: float = 2.0
    # Seconds between health checks (and exit checks) of every server.
    check_interval_s: float = 5.0
    # Time a freshly started server has to start answering on its rpc port (CARLA loads a map first).
    startup_timeout_s: float = 180.0
    # Failed health checks in a row, after a server answered once, that count as a hang (then restart).
    unhealthy_checks: int = 3
    # Back-off before the first restart of a failing server; doubles with every further failure.
    backoff_base_s: float = 5.0
    # Longest back-off between restarts.
    backoff_cap_s: float = 300.0
    # A server healthy this long has recovered: its back-off starts again from backoff_base_s.
    healthy_reset_s: float = 600.0
    # Restarts of one server allowed within restart_window_s; one more and the supervisor gives up (-1: never).
    max_restarts: int = 10
    # Sliding window for max_restarts.
    restart_window_s: float = 3600.0
    # Time a stopped server's process group gets between SIGTERM and SIGKILL.
    stop_grace_s: float = 20.0
    # Folder for one log file per server (carla-<index>-port<port>.log, appended); None: this process's output.
    log_dir: str | None = None

    def validate(self) -> None:
        """Raise ``ConfigError`` naming the first bad key (relative to this config; see ``validate_section``)."""
        if not str(self.executable).strip():
            raise ConfigError(
                f"config key 'executable': must be a non-empty path to CarlaUE4.sh, got {self.executable!r}"
            )
        if not self.gpus:
            raise ConfigError(f"config key 'gpus': must list at least one GPU index, got {list(self.gpus)}")
        if any(int(gpu) != gpu or gpu < 0 for gpu in self.gpus):
            raise ConfigError(f"config key 'gpus': GPU indices must be integers >= 0, got {list(self.gpus)}")
        if len(set(self.gpus)) != len(self.gpus):
            raise ConfigError(f"config key 'gpus': must list each GPU once, got {list(self.gpus)}")
        check(self, "servers_per_gpu", ge=1)
        check(
            self,
            "port_stride",
            ge=PORTS_PER_SERVER,
            why="a CARLA server binds its rpc port N, N+1 for streaming and N+2 as secondary; closer servers collide",
        )
        check(self, "base_port", ge=1024, why="servers run as a non-root user")
        last = self.base_port + (self.num_servers - 1) * self.port_stride + PORTS_PER_SERVER - 1
        if last > 65535:
            raise ConfigError(
                f"config key 'base_port': must leave ports up to 65535 for {self.num_servers} servers with stride "
                f"{self.port_stride} (they need up to {last}), got {self.base_port}"
            )
        for name in ("server_args", "gpu_args", "extra_args"):
            for arg in getattr(self, name):
                flag = str(arg).split("=", 1)[0].lower()
                if flag in PORT_FLAGS:
                    raise ConfigError(
                        f"config key '{name}': must not set a port (the supervisor sets every server's ports "
                        f"itself: base_port, port_stride), got {arg!r}"
                    )
        for arg in self.gpu_args:
            try:
                str(arg).format(gpu=0)
            except (KeyError, IndexError, ValueError) as error:
                raise ConfigError(
                    f"config key 'gpu_args': must be templates with only {{gpu}} in them ({error!r}), got {arg!r}"
                ) from None
        if not str(self.health_host).strip():
            raise ConfigError(
                f"config key 'health_host': must be a non-empty host name or address, got {self.health_host!r}"
            )
        check(
            self,
            "health_timeout_s",
            "check_interval_s",
            "startup_timeout_s",
            "backoff_base_s",
            "backoff_cap_s",
            "restart_window_s",
            gt=0,
        )
        check(self, "healthy_reset_s", "stop_grace_s", ge=0)
        check(self, "backoff_cap_s", ge=self.backoff_base_s, why="backoff_base_s")
        check(self, "unhealthy_checks", ge=1)
        check(self, "max_restarts", ge=-1, why="-1 = unlimited")
        if self.log_dir is not None and not str(self.log_dir).strip():
            raise ConfigError(
                f"config key 'log_dir': must be None (this process's output) or a folder path, got {self.log_dir!r}"
            )

    @property
    def num_servers(self) -> int:
        return len(self.gpus) * self.servers_per_gpu

    def rpc_port(self, index: int) -> int:
        """The rpc port of server ``index`` (GPU-major order); the client connects there."""
        if not 0 <= index < self.num_servers:
            raise IndexError(f"server index {index} outside 0..{self.num_servers - 1}")
        return self.base_port + index * self.port_stride


@dataclass(frozen=True)
class ServerSpec:
    """One CARLA server: where it listens, on which GPU, and the command line that starts it."""

    index: int
    gpu: int
    rpc_port: int
    leading_args: tuple[str, ...]  # the executable and the arguments before the port flags
    trailing_args: tuple[str, ...]  # the arguments after the port flags (GPU selection, extra_args)
    env: tuple[tuple[str, str], ...]  # variables set on top of the supervisor's environment

    @property
    def streaming_port(self) -> int:
        return self.rpc_port + 1

    @property
    def secondary_port(self) -> int:
        return self.rpc_port + 2

    @property
    def ports(self) -> tuple[int, int, int]:
        """Every port the server binds (``PORTS_PER_SERVER`` of them)."""
        return (self.rpc_port, self.streaming_port, self.secondary_port)

    @property
    def argv(self) -> tuple[str, ...]:
        """The server's command line, its ports set from the properties above."""
        return (
            *self.leading_args,
            f"-carla-rpc-port={self.rpc_port}",
            f"-carla-streaming-port={self.streaming_port}",
            f"-carla-secondary-port={self.secondary_port}",
            *self.trailing_args,
        )

    def describe(self) -> str:
        return f"CARLA server {self.index} (port {self.rpc_port}, GPU {self.gpu})"


def server_specs(config: CarlaServersConfig) -> list[ServerSpec]:
    """Every server of ``config``: GPU-major (the ``servers_per_gpu`` servers of ``gpus[0]`` first)."""
    config.validate()
    specs = []
    for gpu_pos, gpu in enumerate(config.gpus):
        for slot in range(config.servers_per_gpu):
            index = gpu_pos * config.servers_per_gpu + slot
            specs.append(
                ServerSpec(
                    index=index,
                    gpu=int(gpu),
                    rpc_port=config.rpc_port(index),
                    leading_args=(str(config.executable), *map(str, config.server_args)),
                    trailing_args=(
                        *(str(arg).format(gpu=gpu) for arg in config.gpu_args),
                        *map(str, config.extra_args),
                    ),
                    env=(("CUDA_VISIBLE_DEVICES", str(gpu)),),
                )
            )
    return specs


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


@dataclass
class _Server:
    """Supervision state of one server."""

    spec: ServerSpec
    proc: subprocess.Popen | None = None
    log_file: IO[bytes] | None = None
    started_at: float = 0.0  # monotonic time of the current process's start
    answered: bool = False  # the current process has answered a health check
    healthy_since: float | None = None  # start of the current run of passed checks
    failed_checks: int = 0  # failed health checks in a row since the process last answered
    attempt: int = 0  # failures since the server last stayed healthy for healthy_reset_s
    restarts: int = 0  # restarts over the supervisor's lifetime
    restart_times: deque[float] = field(default_factory=deque)  # within restart_window_s
    restart_at: float | None = None  # when a stopped server is due to start again
    last_exit_code: int | None = None
    gave_up: bool = False


@dataclass(frozen=True)
class ServerStatus:
    """A snapshot of one server, for logs, tests and whoever watches the supervisor."""

    index: int
    gpu: int
    rpc_port: int
    pid: int | None
    healthy: bool
    restarts: int
    attempt: int
    last_exit_code: int | None
    gave_up: bool


class CarlaServerSupervisor:
    """Starts the servers of a ``CarlaServersConfig`` and keeps them alive from a background thread.

    ``start()`` checks the layout's ports are free and starts every server; the monitor thread then
    checks each one every ``check_interval_s`` and restarts failed ones (module doc: health, back-off,
    giving up). ``stop()`` ends the monitor and stops every server's process group. Usable as a context
    manager.
    """

    def __init__(self, config: CarlaServersConfig):
        self.config = config
        self.specs = server_specs(config)  # validates
        self._servers = [_Server(spec) for spec in self.specs]
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle -------------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("the supervisor was started already")
        executable = Path(self.config.executable)
        if not executable.is_file() or not os.access(executable, os.X_OK):
            raise ConfigError(f"config key 'executable': must be an executable file, got '{executable}'")
        for spec in self.specs:
            for port in spec.ports:
                if port_in_use(port):
                    raise PortInUseError(
                        f"port {port} of {spec.describe()} is in use by another process; stop it or choose "
                        "another base_port"
                    )
        if self.config.log_dir is not None:
            Path(self.config.log_dir).mkdir(parents=True, exist_ok=True)
        with self._lock:
            try:
                for server in self._servers:
                    self._spawn(server)
            except BaseException:
                self._stop_running()  # leave nothing running that no monitor would ever stop
                raise
        log.info(
            "started %d CARLA servers: %s",
            len(self._servers),
            ", ".join(f"{s.spec.index}: port {s.spec.rpc_port} GPU {s.spec.gpu}" for s in self._servers),
        )
        self._thread = threading.Thread(target=self._monitor, name="carla-supervisor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop monitoring and every server's process group (SIGTERM, SIGKILL after ``stop_grace_s``)."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            stopped = self._stop_running()
        log.info("stopped %d CARLA servers", stopped)

    def __enter__(self) -> CarlaServerSupervisor:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # -- queries ---------------------------------------------------------------------------------

    def status(self) -> list[ServerStatus]:
        with self._lock:
            return [
                ServerStatus(
                    index=s.spec.index,
                    gpu=s.spec.gpu,
                    rpc_port=s.spec.rpc_port,
                    pid=s.proc.pid if s.proc is not None else None,
                    healthy=s.proc is not None and s.healthy_since is not None,
                    restarts=s.restarts,
                    attempt=s.attempt,
                    last_exit_code=s.last_exit_code,
                    gave_up=s.gave_up,
                )
                for s in self._servers
            ]

    def gave_up(self) -> bool:
        """Whether some server restarted more than ``max_restarts`` times within ``restart_window_s``."""
        with self._lock:
            return any(server.gave_up for server in self._servers)

    def wait_healthy(self, timeout_s: float) -> bool:
        """Block until every server passed its latest health check, at most ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            if all(status.healthy for status in self.status()):
                return True
            if time.monotonic() >= deadline or self._stopping.is_set():
                return False
            time.sleep(min(0.05, self.config.check_interval_s))

    # -- supervision -----------------------------------------------------------------------------

    def _monitor(self) -> None:
        while not self._stopping.is_set():
            wait = self.config.check_interval_s
            try:
                with self._lock:
                    self._check_all(time.monotonic())
                    wait = self._next_wait(time.monotonic())
            except Exception:  # a bug here must not leave the servers unsupervised for good
                log.exception("CARLA supervisor check failed; trying again in %.1f s", wait)
            self._stopping.wait(wait)

    def _next_wait(self, now: float) -> float:
        due = [s.restart_at - now for s in self._servers if s.restart_at is not None and not s.gave_up]
        return max(0.0, min([self.config.check_interval_s, *due]))

    def _check_all(self, now: float) -> None:
        for server in self._servers:
            if self._stopping.is_set():
                return
            if server.gave_up:
                continue
            if server.proc is None:
                if server.restart_at is not None and now >= server.restart_at:
                    self._restart(server)
                continue
            self._check(server, time.monotonic())

    def _check(self, server: _Server, now: float) -> None:
        assert server.proc is not None
        spec, config = server.spec, self.config
        code = server.proc.poll()
        if code is not None:
            # The leader is gone; stop what is left of its group (the CARLA binary under the shell).
            stop_process_groups([server.proc], config.stop_grace_s)
            self._failed(server, "exited", code, now)
            return
        if server_alive(config.health_host, spec.rpc_port, config.health_timeout_s):
            server.failed_checks = 0
            if not server.answered:
                up_after = now - server.started_at
                log.info("%s is up (pid %d, %.1f s after start)", spec.describe(), server.proc.pid, up_after)
            server.answered = True
            if server.healthy_since is None:
                server.healthy_since = now
            elif server.attempt and now - server.healthy_since >= config.healthy_reset_s:
                log.info("%s healthy for %.0f s: back-off reset", spec.describe(), now - server.healthy_since)
                server.attempt = 0
            return
        server.healthy_since = None
        if not server.answered:
            if now - server.started_at < config.startup_timeout_s:
                return  # still starting up
            reason = f"did not answer on port {spec.rpc_port} within startup_timeout_s={config.startup_timeout_s:g}"
        else:
            server.failed_checks += 1
            if server.failed_checks < config.unhealthy_checks:
                return
            reason = f"stopped answering on port {spec.rpc_port} ({server.failed_checks} failed checks)"
        stop_process_groups([server.proc], config.stop_grace_s)
        self._failed(server, f"{reason}; stopped it", server.proc.returncode, now)

    def _failed(self, server: _Server, reason: str, code: int | None, now: float) -> None:
        """Record a failure of ``server`` (its process already stopped) and schedule its restart, or give up."""
        config = self.config
        self._forget_process(server)
        server.last_exit_code = code
        server.attempt += 1
        while server.restart_times and now - server.restart_times[0] > config.restart_window_s:
            server.restart_times.popleft()
        if config.max_restarts >= 0 and len(server.restart_times) >= config.max_restarts:
            server.gave_up = True
            log.error(
                "%s %s (exit code %s); giving up: %d restarts within restart_window_s=%g (max_restarts=%d)",
                server.spec.describe(),
                reason,
                code,
                len(server.restart_times),
                config.restart_window_s,
                config.max_restarts,
            )
            return
        delay = backoff_delay(server.attempt, config.backoff_base_s, config.backoff_cap_s)
        server.restart_times.append(now)
        server.restart_at = now + delay
        log.warning(
            "%s %s (exit code %s); restart attempt %d in %.2f s",
            server.spec.describe(),
            reason,
            code,
            server.attempt,
            delay,
        )

    def _restart(self, server: _Server) -> None:
        spec = server.spec
        held = [port for port in spec.ports if port_in_use(port)]
        if held:
            # Something else took the port while the server was down: a health check would talk to it.
            self._failed(server, f"cannot start: port {held[0]} is in use by another process", None, time.monotonic())
            return
        try:
            self._spawn(server)
        except OSError as error:  # the executable vanished or cannot run: a failed attempt, backed off
            self._failed(server, f"cannot start: {error}", None, time.monotonic())
            return
        server.restarts += 1
        assert server.proc is not None
        log.info("restarted %s, attempt %d (pid %d)", spec.describe(), server.attempt, server.proc.pid)

    def _spawn(self, server: _Server) -> None:
        spec = server.spec
        env = dict(os.environ)
        env.update(spec.env)
        output: IO[bytes] | None = None
        if self.config.log_dir is not None:
            path = Path(self.config.log_dir) / f"carla-{spec.index}-port{spec.rpc_port}.log"
            output = path.open("ab")
            output.write(f"\n=== {time.strftime('%Y-%m-%dT%H:%M:%S%z')} start: {' '.join(spec.argv)}\n".encode())
            output.flush()
        try:
            # start_new_session: own session and process group (pgid = pid), detached from our terminal.
            server.proc = subprocess.Popen(
                spec.argv,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=output,
                stderr=subprocess.STDOUT if output is not None else None,
                start_new_session=True,
            )
        except BaseException:
            if output is not None:
                output.close()
            raise
        server.log_file = output
        server.started_at = time.monotonic()
        server.answered = False
        server.healthy_since = None
        server.failed_checks = 0
        server.restart_at = None

    def _stop_running(self) -> int:
        """Stop the process group of every server that has a process, then forget them; how many (lock held)."""
        running = [server for server in self._servers if server.proc is not None]
        stop_process_groups([server.proc for server in running if server.proc is not None], self.config.stop_grace_s)
        for server in running:
            self._forget_process(server)
        return len(running)

    def _forget_process(self, server: _Server) -> None:
        server.proc = None
        server.answered = False
        server.healthy_since = None
        server.failed_checks = 0
        if server.log_file is not None:
            server.log_file.close()
            server.log_file = None


# -- command line ----------------------------------------------------------------------------------


def _parse_gpus(text: str) -> list[int]:
    try:
        gpus = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated GPU indices such as 0,1, got {text!r}") from None
    if not gpus:
        raise argparse.ArgumentTypeError("expected at least one GPU index")
    return gpus


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m clear.cluster.carla_servers",
        description="Run N CARLA servers per GPU on distinct ports and keep them alive until SIGTERM.",
    )
    parser.add_argument("--config", default=None, help="YAML file with CarlaServersConfig keys")
    parser.add_argument("--gpus", type=_parse_gpus, default=None, help="GPU indices, e.g. 0,1 (config key gpus)")
    parser.add_argument("--servers-per-gpu", type=int, default=None, help="config key servers_per_gpu")
    parser.add_argument("--executable", default=None, help="path to CarlaUE4.sh (config key executable)")
    parser.add_argument("--base-port", type=int, default=None, help="rpc port of server 0 (config key base_port)")
    parser.add_argument("--log-dir", default=None, help="one log file per server here (config key log_dir)")
    parser.add_argument("--dry-run", action="store_true", help="print every server's command line and exit")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. backoff_cap_s=120")
    return parser


def load_cli_config(args: argparse.Namespace) -> CarlaServersConfig:
    """Defaults <- ``--config`` YAML <- ``key=value`` overrides <- the flags, validated.

    The flags are set on the loaded dataclass, not passed through OmegaConf's dotlist, so a path is taken
    as written (a ``,``, ``=`` or ``${`` in it means nothing).
    """
    config = load_config(CarlaServersConfig, args.config, args.overrides)
    flags = {
        "gpus": args.gpus,
        "servers_per_gpu": args.servers_per_gpu,
        "executable": args.executable,
        "base_port": args.base_port,
        "log_dir": args.log_dir,
    }
    config = dataclasses.replace(config, **{key: value for key, value in flags.items() if value is not None})
    config.validate()
    return config


def _error_exit(prog: str, error: ConfigError | PortInUseError) -> int:
    """Print the one line a user mistake gets (``error_line`` for config errors) and return status 2."""
    text = error_line(error, prog) if isinstance(error, ConfigError) else f"{prog}: {' '.join(str(error).split())}"
    print(text, file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        config = load_cli_config(args)
        supervisor = CarlaServerSupervisor(config)
    except ConfigError as error:
        return _error_exit(parser.prog, error)
    if args.dry_run:
        for spec in supervisor.specs:
            env = " ".join(f"{key}={value}" for key, value in spec.env)
            print(f"{env} {' '.join(spec.argv)}")
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()

    def request_stop(signum: int, _frame: Any) -> None:
        log.info("received %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    try:
        supervisor.start()
    except (ConfigError, PortInUseError) as error:
        return _error_exit(parser.prog, error)
    try:
        while not stop.wait(0.5):
            if supervisor.gave_up():
                break
    finally:
        supervisor.stop()
    if supervisor.gave_up():
        log.error("a CARLA server restarted too often; exiting with status 1")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
