"""One env's link to a CARLA server: connect with back-off, synchronous fixed-step mode, clean close.

Why: CARLA servers start slowly (tens of seconds), are restarted by ``infra/``'s supervisor when they
crash, and sit behind tunnels, so a connection must wait for a server with exponential back-off, and give
up with one exception that the simulator pool knows how to turn into lost episodes. Training and the
leaderboard need a deterministic clock, so the world runs in synchronous mode with a fixed physics step
(20 Hz, 0.05 s, as the leaderboard); the policy acts every ``ticks_per_step`` ticks (5 Hz policy: 4 ticks,
``DriveEnvConfig.policy_frequency``). ``close`` gives the server back in the settings it had before
(asynchronous by default): a server left in synchronous mode with nobody ticking freezes for every
other client.

Timeouts. A CARLA call that gets no answer within ``timeout_s`` raises ``RuntimeError("time-out of
...ms while waiting for the simulator ...")`` (checked against the carla 0.9.16 client: refused ports
read the same); ``is_timeout`` recognises it and the OS-level ``TimeoutError`` / ``ConnectionError``.
Any other error (a wrong map name, a bad blueprint) is a bug, not a lost server, and propagates; so does
a ``SimulatorLost`` from a nested call, which is never retried again. ``connect``, ``load_world`` and
``call`` (idempotent operations) retry through a fresh client with back-off ``backoff_delay`` (``backoff_s``
growing by ``backoff_factor`` per retry, capped at ``backoff_max_s``), logging every retry, and raise
``SimulatorLost`` after ``retries`` retries. ``tick`` never retries: a tick that timed out may or may not
have advanced the world, so the episode in flight is gone and ``SimulatorLost`` is raised at once.

``SimulatorLost`` reaches the simulator pool as a crashed actor: ``clear.rollout.sim_recovery`` reports
that actor's episodes lost, kills it so that Ray restarts it (its envs connect again with back-off), and
raises ``SimulatorUnavailable`` if the restarted actor's server is still gone.

Traffic Manager. CARLA's Traffic Manager runs inside the client process and binds its own TCP port on the
client host (CARLA's default 8000), so every client process on one host needs its own
``traffic_manager_port``; with ``clear.cluster.carla_servers``' default ``port_stride`` 4 each server's
rpc+3 port is free for that. This module only carries and validates the setting.

``server_alive`` is a cheap reachability probe (a plain TCP connect), not a health check: see its doc.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from clear.config import ConfigError, check
from clear.sim_link import SimulatorLost, backoff_delay

log = logging.getLogger(__name__)

T = TypeVar("T")

ClientFactory = Callable[[str, int, float], Any]
"""(host, port, timeout_s) -> a client with ``get_world()`` (``carla.Client``; a fake in tests)."""

MAX_FIXED_DELTA_S = 0.1  # CARLA's physics substepping limit with default settings: 10 substeps x 0.01 s


def is_timeout(error: BaseException) -> bool:
    """Is this a server that did not answer (CARLA's time-out, a dropped or refused socket)?

    Never for a ``SimulatorLost``: its message reads like a time-out, but it is a verdict already given
    (a lost tick, retries spent), and retrying it would splice a lost episode back in.
    """
    if isinstance(error, SimulatorLost):
        return False
    if isinstance(error, (TimeoutError, ConnectionError)):
        return True
    return isinstance(error, RuntimeError) and "time-out" in str(error)


def carla_client(host: str, port: int, timeout_s: float) -> Any:
    """A real ``carla.Client`` (imported here, so this module loads without the carla package)."""
    import carla

    client = carla.Client(host, port)
    client.set_timeout(timeout_s)
    return client


@dataclass
class CarlaConnectionConfig:
    """Where the CARLA server is and how to wait for it."""

    host: str = "127.0.0.1"  # CARLA server (or the local end of its tunnel)
    port: int = 2000  # its RPC port (the streaming port is port + 1)
    # Traffic Manager port, bound on this (the client's) host; one per client process on a host. Not used
    # yet beyond this config; with carla_servers' port_stride 4, port + 3 is the natural choice.
    traffic_manager_port: int = 8000
    timeout_s: float = 10.0  # longest wait for one CARLA call, the world tick included [s]
    fixed_delta_seconds: float = 0.05  # physics step in synchronous mode (20 Hz, as the leaderboard) [s]
    retries: int = 5  # reconnection attempts after the first before SimulatorLost
    backoff_s: float = 1.0  # wait before the first retry [s]
    backoff_factor: float = 2.0  # each further retry waits this much longer
    backoff_max_s: float = 30.0  # cap on one wait [s]

    def validate(self) -> None:
        check(self, "port", "traffic_manager_port", gt=0, lt=65536, why="a TCP port")
        if self.traffic_manager_port in (self.port, self.port + 1):
            raise ConfigError(
                f"config key 'traffic_manager_port': must not be the server's rpc or streaming port "
                f"(port={self.port}), which a local server or tunnel already binds, got {self.traffic_manager_port}"
            )
        check(self, "fixed_delta_seconds", gt=0, le=MAX_FIXED_DELTA_S, why="CARLA's physics substepping limit")
        check(self, "timeout_s", "backoff_s", "backoff_max_s", gt=0)
        check(self, "retries", ge=0)
        check(self, "backoff_factor", ge=1)

    def ticks_per_step(self, policy_frequency: int) -> int:
        """World ticks per policy step; the policy period must be a whole number of physics steps."""
        ratio = 1.0 / (self.fixed_delta_seconds * policy_frequency)
        ticks = round(ratio)
        if ticks < 1 or not math.isclose(ratio, ticks, rel_tol=1e-9, abs_tol=1e-9):
            raise ConfigError(
                f"config key 'fixed_delta_seconds': {self.fixed_delta_seconds} s does not divide the policy "
                f"period 1/{policy_frequency} s into whole ticks"
            )
        return ticks

    def backoff(self, retry: int) -> float:
        """Seconds to wait before retry number ``retry`` (0-based): ``backoff_delay`` with this config's values."""
        return backoff_delay(retry + 1, self.backoff_s, self.backoff_max_s, self.backoff_factor)


class CarlaConnection:
    """A client and world in synchronous fixed-step mode; restores the server's settings on ``close``."""

    def __init__(
        self,
        config: CarlaConnectionConfig,
        client_factory: ClientFactory = carla_client,
        sleep: Callable[[float], None] = time.sleep,
    ):
        config.validate()
        self.config = config
        self._factory = client_factory
        self._sleep = sleep
        self._client: Any = None
        self._world: Any = None
        self._previous_settings: Any = None  # the server's settings before our first connect

    @property
    def address(self) -> str:
        return f"{self.config.host}:{self.config.port}"

    @property
    def connected(self) -> bool:
        return self._world is not None

    @property
    def client(self) -> Any:
        self._require_connected()
        return self._client

    @property
    def world(self) -> Any:
        self._require_connected()
        return self._world

    def connect(self) -> Any:
        """The world, connecting first if not connected (synchronous mode set); retries with back-off."""
        return self._retrying("connect", lambda world: world)

    def load_world(self, town: str) -> Any:
        """Load map ``town`` and return its new world, synchronous as before; retries with back-off.

        ``client.load_world(town, reset_settings=False)``: CARLA's default ``reset_settings=True`` would put
        the server back to asynchronous mode with a variable step. The settings are applied again where the
        new world does not have them.
        """

        def load(_old_world: Any) -> Any:
            world = self._client.load_world(town, reset_settings=False)
            self._world = world  # the old world object refers to the unloaded map
            self._make_synchronous(world)
            return world

        return self._retrying(f"load_world({town!r})", load)

    def call(self, operation: Callable[[Any], T], what: str = "call") -> T:
        """``operation(world)``, retried through a fresh connection on time-outs: idempotent work only
        (e.g. reading the map); a new map goes through ``load_world``, which replaces the world."""
        return self._retrying(what, operation)

    def tick(self) -> int:
        """Advance the world one fixed step; returns its frame. A time-out raises ``SimulatorLost`` at once."""
        world = self.world
        try:
            return int(world.tick(self.config.timeout_s))
        except Exception as error:
            if not is_timeout(error):
                raise
            self._drop()
            log.warning("CARLA %s: world.tick() timed out (%s); the episode on it is lost", self.address, error)
            raise SimulatorLost(self.address, 1, f"world.tick() timed out: {error}") from error

    def close(self) -> None:
        """Give the server back in its previous settings; a server that no longer answers is left as it is.

        The connection is closed afterwards whatever happened, an error other than a time-out included.
        """
        try:
            if self._world is not None and self._previous_settings is not None:
                try:
                    self._world.apply_settings(self._previous_settings)
                except Exception as error:
                    if not is_timeout(error):
                        raise
                    log.warning("CARLA %s: could not restore its settings on close (%s)", self.address, error)
        finally:
            self._drop()
            self._previous_settings = None

    def __enter__(self) -> CarlaConnection:
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- helpers -----------------------------------------------------------------------------------

    def _retrying(self, what: str, operation: Callable[[Any], T]) -> T:
        retries = self.config.retries
        for attempt in range(retries + 1):
            try:
                if self._world is None:
                    self._open()
                return operation(self._world)
            except Exception as error:
                if not is_timeout(error):
                    raise
                self._drop()  # the old client may hold a dead socket: the next attempt builds a new one
                if attempt == retries:
                    raise SimulatorLost(self.address, attempt + 1, f"{what} timed out: {error}") from error
                delay = self.config.backoff(attempt)  # attempt is 0-based: the first retry waits backoff_s
                log.warning(
                    "CARLA %s: %s timed out (%s); retry %d/%d in %.1f s",
                    self.address,
                    what,
                    error,
                    attempt + 1,
                    retries,
                    delay,
                )
                self._sleep(delay)
        raise AssertionError("unreachable: the last attempt returns or raises")

    def _open(self) -> None:
        client = self._factory(self.config.host, self.config.port, self.config.timeout_s)
        world = client.get_world()
        if self._previous_settings is None:  # a reconnect finds our own settings: keep the first ones
            self._previous_settings = world.get_settings()  # a copy: it changes nothing until applied
        self._make_synchronous(world, force=True)
        self._client, self._world = client, world
        log.info("CARLA %s: connected, synchronous at %.3f s per tick", self.address, self.config.fixed_delta_seconds)

    def _make_synchronous(self, world: Any, force: bool = False) -> None:
        """Synchronous mode at ``fixed_delta_seconds`` on ``world``; applied only where missing unless ``force``."""
        settings = world.get_settings()  # a copy: changing it changes nothing until apply_settings
        delta = self.config.fixed_delta_seconds
        if not force and settings.synchronous_mode and settings.fixed_delta_seconds is not None:
            if math.isclose(settings.fixed_delta_seconds, delta, rel_tol=1e-9, abs_tol=1e-12):
                return
        settings.synchronous_mode = True
        settings.fixed_delta_seconds = delta
        world.apply_settings(settings)

    def _drop(self) -> None:
        self._client = self._world = None

    def _require_connected(self) -> None:
        if self._world is None:
            raise RuntimeError(f"not connected to CARLA {self.address}: call connect() first")
