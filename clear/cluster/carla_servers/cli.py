"""The command line ``python -m clear.cluster.carla_servers``: parse, validate, supervise until SIGTERM."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from clear.cluster.carla_servers.config import CarlaServersConfig
from clear.cluster.carla_servers.processes import PortInUseError
from clear.cluster.carla_servers.supervisor import CarlaServerSupervisor
from clear.config import ConfigError, error_line, load_config

log = logging.getLogger(__package__)  # one logger for the package: "clear.cluster.carla_servers", as before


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
