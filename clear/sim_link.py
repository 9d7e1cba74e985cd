"""Reaching a simulator server: capped back-off, a reachability probe, and the exception for a lost server.

Why a module of its own, with no imports beyond the standard library: the CARLA adapter
(``clear.envs.carla.connection``), the server supervisor (``clear.cluster.carla_servers``) and the simulator
pool's recovery (``clear.rollout.sim_recovery``) all need these, and neither ``clear.rollout`` (Ray) nor
``clear.envs`` (gymnasium, highway-env) should load the other's dependencies to get them.
"""

from __future__ import annotations

import socket


class SimulatorLost(RuntimeError):
    """The CARLA server stopped answering and did not come back: the episodes on it are gone."""

    def __init__(self, address: str, attempts: int, reason: str):
        super().__init__(f"CARLA server {address} lost after {attempts} attempt(s): {reason}")
        self.address = address
        self.attempts = attempts
        self.reason = reason

    def __reduce__(self):  # picklable across Ray despite the three-argument constructor
        return (type(self), (self.address, self.attempts, self.reason))


def backoff_delay(attempt: int, base_s: float, cap_s: float, factor: float = 2.0) -> float:
    """Seconds before retry ``attempt`` (1 = the first): ``base_s * factor**(attempt - 1)``, capped at ``cap_s``.

    The one back-off of the CARLA code: client reconnects here and ``clear.cluster.carla_servers``' restarts.
    """
    if attempt < 1:
        raise ValueError(f"attempt counts from 1, got {attempt}")
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    try:
        return min(cap_s, base_s * factor ** (attempt - 1))
    except OverflowError:  # a long crash loop or retry budget: factor**n outgrew a float long past the cap
        return cap_s


def server_alive(host: str, port: int, timeout_s: float) -> bool:
    """Does something accept TCP connections at host:port within ``timeout_s``? Never blocks longer.

    A plain TCP connect, closed at once: True means the port is open (a CARLA server, or the local end
    of a tunnel, is listening); False means refused, unreachable, or no handshake within ``timeout_s``
    (e.g. a listener whose accept queue is full). It cannot tell a healthy CARLA from a hung one whose
    kernel still completes handshakes: that is what ``CarlaConnection``'s call time-outs catch. A host
    name is resolved first, which the timeout does not bound: pass an address where that matters.
    """
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:  # refused, unreachable, timed out (socket.timeout is an OSError)
        return False
