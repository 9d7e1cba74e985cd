"""``SimPoolConfig``: how many simulator actors, what each asks Ray for, and how crashes are handled.

Its own module: the pool (``sim_pool``) and its crash recovery (``sim_recovery``) both read it, and
neither imports the other for it.
"""

from __future__ import annotations

from dataclasses import dataclass

from clear.config import ConfigError, check

BACKENDS = ("ray", "local")  # sim-tagged Ray actors | envs in this process


@dataclass
class SimPoolConfig:
    """How many simulator actors to run, what each needs, and how crashes are handled."""

    # Number of simulator actors (processes).
    num_actors: int = 1
    # Envs hosted by each actor.
    envs_per_actor: int = 2
    # Contiguous groups an actor's envs are split into, each stepped by its own remote call, so that one
    # group steps while the driver handles the other's reply (1: one call steps all of an actor's envs).
    groups_per_actor: int = 2
    # Amount of the simulator resource tag each actor requires (pins actors to simulator nodes).
    simulator_resource_per_actor: float = 1.0
    # CPUs reserved per actor.
    num_cpus_per_actor: float = 1.0
    # GPUs reserved per actor (CARLA renders on a GPU; 0.5 packs two simulators per GPU, as in the paper).
    num_gpus_per_actor: float = 0.0
    # How often Ray restarts a crashed actor (-1: forever); past that the pool raises SimulatorUnavailable.
    max_restarts: int = 3
    # Longest wait for one batched step; a slower actor is treated as hung, killed and restarted.
    step_timeout_s: float = 120.0
    # Longest wait for an actor to be (re)started and reset (simulator start-up, e.g. CARLA, is slow).
    restart_timeout_s: float = 300.0
    # Where the simulators run: "ray" (sim-tagged actors, crash recovery; stages use it) or "local" (in this
    # process, no Ray: unit tests and a laptop evaluation; the resource and restart keys do not apply).
    backend: str = "ray"
    # Reset an env as soon as its episode ends (same-step); off, the env waits for reset_envs (episode runner).
    autoreset: bool = True
    # Step an actor's envs concurrently: its groups' calls run in parallel (a threaded Ray actor,
    # max_concurrency = groups_per_actor) and the envs of one call in threads. For envs that wait on a
    # simulator server (CARLA: two servers per actor, one group each, so neither waits for the other's
    # step); highway-env steps in Python under the GIL and gains nothing from it.
    parallel_envs: bool = False

    def validate(self) -> None:
        """Raise ``ConfigError`` (a ``ValueError``) naming the first bad field."""
        check(self, "num_actors", "envs_per_actor", "groups_per_actor", ge=1)
        if self.groups_per_actor > self.envs_per_actor or self.envs_per_actor % self.groups_per_actor:
            raise ConfigError(
                f"config key 'groups_per_actor': must divide envs_per_actor={self.envs_per_actor} (at most one "
                "group per env; groups_per_actor=1 for one call per actor), got "
                f"{self.groups_per_actor}"
            )
        for name in ("simulator_resource_per_actor", "num_cpus_per_actor", "num_gpus_per_actor"):
            check(self, name, ge=0)
            value = getattr(self, name)
            if value > 1 and value != int(value):
                # Ray only accepts fractional resource requests below 1.
                raise ConfigError(f"config key '{name}': must be a whole number above 1, got {value}")
        check(self, "max_restarts", ge=-1, why="-1 = unlimited")
        check(self, "step_timeout_s", "restart_timeout_s", gt=0)
        if self.backend not in BACKENDS:
            raise ConfigError(f"config key 'backend': must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
