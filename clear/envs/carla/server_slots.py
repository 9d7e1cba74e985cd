"""Which CARLA server of its host an env talks to: a claim on the host, not a global env index.

Why: every simulator host runs ``servers_per_host`` CARLA servers on ports ``port + k * port_stride``
(``clear.cluster.carla_servers``), one env per server. Ray places simulator actors wherever the ``sim``
resource allows, so the global env index does not say which servers of a host are free: with 8 servers
per host and 2 envs per actor, actors 0 and 4 on one host would both map env index i to server i % 8.
So each env claims a free slot of its own host: an exclusive, non-blocking ``flock`` on one lock file per
server port in a host-local folder (``slot_lock_dir``). The kernel drops the lock when the process dies, so
a crashed or restarted simulator actor frees its servers with nothing to clean up; ``flock`` locks belong
to an open file, so two envs of one process never share a slot either. An env asks first for slot
``index % servers_per_host``, so the one-actor-per-host layout keeps the ports it always had.
"""

from __future__ import annotations

import fcntl
import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from clear.config import ConfigError
from clear.envs.carla.connection import CarlaConnectionConfig

if TYPE_CHECKING:
    from clear.envs.carla.config import CarlaBackendConfig


@dataclass
class ServerSlot:
    """A claimed server of this host: its connection settings and the lock that holds it."""

    index: int
    connection: CarlaConnectionConfig
    lock_path: Path
    _fd: int | None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Free the slot for another env of this host. Safe to call twice."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)


def claim_server_slot(backend: CarlaBackendConfig, preferred: int) -> ServerSlot:
    """Claim a free server of this host, trying slot ``preferred % servers_per_host`` first."""
    n = backend.servers_per_host
    folder = Path(backend.slot_lock_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"config key 'slot_lock_dir': cannot create {folder}: {error}") from error
    for k in [(preferred + j) % n for j in range(n)]:
        connection = backend.connection_for(k)
        lock_path = folder / f"{connection.host}-{connection.port}.lock"
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise ConfigError(f"config key 'slot_lock_dir': cannot open {lock_path}: {error}") from error
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        except OSError as error:
            os.close(fd)
            raise ConfigError(f"config key 'slot_lock_dir': cannot lock {lock_path}: {error}") from error
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())  # who holds it, for a person looking at the folder
        except OSError:
            pass  # the lock is what counts; the pid is a courtesy
        return ServerSlot(k, connection, lock_path, fd)
    raise ConfigError(
        f"config key 'servers_per_host': all {n} CARLA server slots of host {socket.gethostname()} are taken "
        f"(locks in {folder}): more envs run on this host than it has servers; place fewer simulator envs per "
        "node (simulators.envs_per_actor, the node's 'sim' resource) or start more servers and raise servers_per_host"
    )
