"""The supervisor's settings (``CarlaServersConfig``) and each server's port block and argv (``ServerSpec``).

See the package docstring (``clear.cluster.carla_servers``) for the port layout and the GPU selection.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from clear.config import ConfigError, check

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
