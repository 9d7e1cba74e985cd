"""``CarlaServerSupervisor``: starts a node's CARLA servers, health-checks them and restarts the dead ones.

Health checks, back-off and giving up are described in the package docstring (``clear.cluster.carla_servers``).
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from clear.cluster.carla_servers.config import CarlaServersConfig, ServerSpec, server_specs
from clear.cluster.carla_servers.processes import PortInUseError, port_in_use, stop_process_groups
from clear.config import ConfigError
from clear.sim_link import backoff_delay, server_alive

log = logging.getLogger(__package__)  # one logger for the package: "clear.cluster.carla_servers", as before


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
