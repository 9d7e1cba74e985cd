"""CARLA server supervision (clear/cluster/carla_servers/) and the infra/carla/ templates, with no CARLA.

The servers are a fake: a small Python script (written into tmp_path, run through its shebang as the real
CarlaUE4.sh would be) that reads ``-carla-rpc-port=P``, records its argv / CUDA_VISIBLE_DEVICES / pid,
starts a child process in its group (as CarlaUE4.sh starts the Shipping binary) and listens on
127.0.0.1:P. A command file tells one server to exit or to stop answering; environment variables make
every server exit after a delay, listen late, or ignore SIGTERM. Timeouts are short so the file runs in
seconds; the waits are generous because the machine may be loaded.
"""

from __future__ import annotations

import configparser
import json
import logging
import os
import random
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from clear.cluster.carla_servers.cli import main
from clear.cluster.carla_servers.config import PORTS_PER_SERVER, CarlaServersConfig, server_specs
from clear.cluster.carla_servers.processes import REAP_AFTER_KILL_S, PortInUseError, port_in_use
from clear.cluster.carla_servers.supervisor import CarlaServerSupervisor
from clear.config import ConfigError
from clear.sim_link import backoff_delay, server_alive

ROOT = Path(__file__).resolve().parents[1]
CARLA_INFRA = ROOT / "infra" / "carla"
LOGGER = "clear.cluster.carla_servers"

FAKE_SERVER = """\
import json, os, signal, socket, subprocess, sys, time

port = int(next(a.split("=", 1)[1] for a in sys.argv[1:] if a.startswith("-carla-rpc-port=")))
state = os.environ["FAKE_CARLA_DIR"]
if os.environ.get("FAKE_IGNORE_TERM"):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
# Like CarlaUE4.sh, which runs CarlaUE4-Linux-Shipping as its child: a second process in the group.
child = subprocess.Popen(["sleep", "600"])
record = {"argv": sys.argv[1:], "cuda": os.environ.get("CUDA_VISIBLE_DEVICES"), "pid": os.getpid(),
          "pgid": os.getpgid(0), "sid": os.getsid(0), "child": child.pid, "time": time.time()}
with open(os.path.join(state, "start-%d-%d.json" % (port, os.getpid())), "w") as f:
    json.dump(record, f)
time.sleep(float(os.environ.get("FAKE_LISTEN_DELAY", "0")))
listener = socket.socket()
listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
listener.bind(("127.0.0.1", port))
listener.listen(16)
listener.settimeout(0.02)
exit_after = float(os.environ.get("FAKE_EXIT_AFTER", "inf"))
started = time.monotonic()
command = os.path.join(state, "cmd-%d" % port)
while True:
    if listener is not None:
        try:
            listener.accept()[0].close()
        except socket.timeout:
            pass
    else:
        time.sleep(0.02)
    if os.path.exists(command):
        with open(command) as f:
            words = f.read().split()
        os.remove(command)
        if words[0] == "exit":
            os._exit(int(words[1]))  # at once; the child stays behind, as a crashed shell would leave the binary
        if words[0] == "close":
            listener.close()
            listener = None
    if time.monotonic() - started > exit_after:
        os._exit(3)
"""

FAST = dict(
    check_interval_s=0.05,
    health_timeout_s=0.5,
    startup_timeout_s=20.0,
    unhealthy_checks=2,
    backoff_base_s=0.05,
    backoff_cap_s=0.2,
    healthy_reset_s=60.0,
    stop_grace_s=2.0,
    max_restarts=20,
    restart_window_s=60.0,
)


def wait_for(predicate, timeout_s: float = 15.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def free_port_block(count: int, stride: int) -> int:
    """A base port whose whole layout (count servers x stride) is free on this host.

    From 20000-32000: below Linux's ephemeral range (32768-60999, where outgoing connections take their
    local ports) and above the ports Ray gives its workers (10002-19999 by default).
    """
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 32000 - count * stride)
        if not any(port_in_use(base + k) for k in range(count * stride)):
            return base
    raise RuntimeError("no free port block")


@pytest.fixture
def fake_carla(tmp_path, monkeypatch):
    """The fake CarlaUE4.sh (an executable script) and its state folder (start records, command files)."""
    state = tmp_path / "state"
    state.mkdir()
    script = tmp_path / "CarlaUE4.sh"
    script.write_text(f"#!{sys.executable} -S\n{FAKE_SERVER}")  # -S: no site import, a faster start
    script.chmod(0o755)
    monkeypatch.setenv("FAKE_CARLA_DIR", str(state))
    return script, state


def starts(state: Path, port: int | None = None) -> list[dict]:
    """Start records of the fake servers (of one rpc port), oldest first."""
    pattern = f"start-{port}-*.json" if port is not None else "start-*.json"
    records = [json.loads(path.read_text()) for path in state.glob(pattern)]
    return sorted(records, key=lambda record: record["time"])


def command(state: Path, port: int, text: str) -> None:
    path = state / f"cmd-{port}"
    path.with_suffix(".tmp").write_text(text)
    path.with_suffix(".tmp").rename(path)  # atomic: the fake never reads half a command


def alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def group_members(pgids: set[int]) -> list[psutil.Process]:
    members = []
    for proc in psutil.process_iter(["pid"]):
        try:
            if os.getpgid(proc.pid) in pgids and proc.status() != psutil.STATUS_ZOMBIE:
                members.append(proc)
        except (ProcessLookupError, psutil.NoSuchProcess):
            continue
    return members


@pytest.fixture
def supervise(fake_carla, tmp_path):
    """Build (not start) supervisors over the fake; every one is stopped at teardown."""
    script, _ = fake_carla
    made: list[CarlaServerSupervisor] = []

    def build(gpus=(0,), servers_per_gpu=1, **overrides) -> CarlaServerSupervisor:
        stride = overrides.pop("port_stride", 4)
        base = overrides.pop("base_port", None) or free_port_block(len(gpus) * servers_per_gpu, stride)
        settings = {**FAST, **overrides}
        config = CarlaServersConfig(
            executable=str(script),
            gpus=list(gpus),
            servers_per_gpu=servers_per_gpu,
            base_port=base,
            port_stride=stride,
            log_dir=str(tmp_path / "logs"),
            **settings,
        )
        supervisor = CarlaServerSupervisor(config)
        made.append(supervisor)
        return supervisor

    yield build
    for supervisor in made:
        supervisor.stop()


# -- layout ---------------------------------------------------------------------------------------


def test_layout_gives_every_server_its_own_ports_and_gpu():
    config = CarlaServersConfig(gpus=[0, 1], servers_per_gpu=2, base_port=2000, port_stride=4)
    specs = server_specs(config)
    assert [s.index for s in specs] == [0, 1, 2, 3]
    assert [s.gpu for s in specs] == [0, 0, 1, 1]
    assert [s.rpc_port for s in specs] == [2000, 2004, 2008, 2012]
    for spec in specs:
        assert dict(spec.env) == {"CUDA_VISIBLE_DEVICES": str(spec.gpu)}
        assert spec.argv[0] == "/opt/carla/CarlaUE4.sh"
        assert "-RenderOffScreen" in spec.argv and "-nosound" in spec.argv
        assert f"-carla-rpc-port={spec.rpc_port}" in spec.argv
        assert f"-carla-streaming-port={spec.rpc_port + 1}" in spec.argv
        assert f"-carla-secondary-port={spec.rpc_port + 2}" in spec.argv
        assert f"-graphicsadapter={spec.gpu}" in spec.argv
        assert config.rpc_port(spec.index) == spec.rpc_port
    # No two servers share any of the three ports CARLA binds, even at the tightest stride.
    for stride in (3, 4, 10):
        tight = server_specs(CarlaServersConfig(gpus=[0, 1, 2, 3], servers_per_gpu=2, port_stride=stride))
        ports = [port for spec in tight for port in spec.ports]
        assert len(ports) == len(set(ports)) == 8 * PORTS_PER_SERVER


def test_extra_and_gpu_args_are_placed_and_formatted():
    config = CarlaServersConfig(
        gpus=[3],
        gpu_args=["-ini:[/Script/Engine.RendererSettings]:r.GraphicsAdapter={gpu}"],
        extra_args=["-quality-level=Low"],
    )
    argv = server_specs(config)[0].argv
    assert "-ini:[/Script/Engine.RendererSettings]:r.GraphicsAdapter=3" in argv
    assert argv[-1] == "-quality-level=Low"
    assert not any(arg.startswith("-graphicsadapter") for arg in argv)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("gpus", []),
        ("gpus", [0, 0]),
        ("gpus", [-1]),
        ("servers_per_gpu", 0),
        ("port_stride", 2),
        ("base_port", 80),
        ("base_port", 65530),
        ("extra_args", ["-carla-rpc-port=3000"]),
        ("server_args", ["-carla-streaming-port=0"]),
        ("gpu_args", ["-graphicsadapter={device}"]),
        ("executable", " "),
        ("health_timeout_s", 0),
        ("check_interval_s", -1.0),
        ("startup_timeout_s", 0),
        ("backoff_base_s", 0),
        ("backoff_cap_s", 1.0),  # below backoff_base_s = 5
        ("unhealthy_checks", 0),
        ("max_restarts", -2),
        ("restart_window_s", 0),
        ("stop_grace_s", -1.0),
        ("health_host", ""),
    ],
)
def test_bad_config_values_name_the_key(key, value):
    config = CarlaServersConfig(**{key: value})
    with pytest.raises(ConfigError, match=rf"config key '{key}'"):
        config.validate()
    with pytest.raises(ConfigError, match=rf"config key '{key}'"):
        CarlaServerSupervisor(config)


def test_backoff_doubles_and_is_capped():
    assert [backoff_delay(n, 5.0, 300.0) for n in range(1, 9)] == [5, 10, 20, 40, 80, 160, 300, 300]
    assert backoff_delay(10_000, 5.0, 300.0) == 300.0  # a long crash loop does not overflow
    with pytest.raises(ValueError):
        backoff_delay(0, 5.0, 300.0)


# -- supervision of fake servers ------------------------------------------------------------------


def test_all_servers_come_up_healthy_on_their_ports_and_gpus(supervise, fake_carla):
    _, state = fake_carla
    supervisor = supervise(gpus=(0, 1), servers_per_gpu=2)
    supervisor.start()
    assert supervisor.wait_healthy(20.0), supervisor.status()
    specs = supervisor.specs
    for spec in specs:
        (record,) = starts(state, spec.rpc_port)
        assert record["cuda"] == str(spec.gpu)
        assert record["argv"] == list(spec.argv[1:])
        # Own session and process group, apart from the test's.
        assert record["pgid"] == record["pid"] == record["sid"] != os.getpgid(0)
        with socket.create_connection(("127.0.0.1", spec.rpc_port), timeout=1.0):
            pass
    assert sorted(s.rpc_port for s in supervisor.status()) == sorted(s.rpc_port for s in specs)
    assert len({s.rpc_port for s in specs}) == 4


def test_a_killed_server_is_restarted_with_backoff_and_logged(supervise, fake_carla, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    _, state = fake_carla
    supervisor = supervise(gpus=(0,), servers_per_gpu=2)
    supervisor.start()
    assert supervisor.wait_healthy(20.0)
    victim = supervisor.specs[1]
    (first,) = starts(state, victim.rpc_port)
    (other,) = starts(state, supervisor.specs[0].rpc_port)
    killed = time.time()  # the fake's start records use the wall clock too
    os.kill(first["pid"], signal.SIGKILL)

    wait_for(lambda: len(starts(state, victim.rpc_port)) == 2, what="the restart")
    assert supervisor.wait_healthy(20.0)
    second = starts(state, victim.rpc_port)[1]
    assert second["pid"] != first["pid"]
    assert second["time"] - killed >= FAST["backoff_base_s"]  # it waited its back-off after the crash
    # The dead leader's child was stopped with its group, not left running beside the new server.
    wait_for(lambda: not alive(first["child"]), timeout_s=5.0, what="the old child to go")
    # The other server was left alone.
    assert starts(state, supervisor.specs[0].rpc_port) == [other] and alive(other["pid"])

    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == LOGGER]
    (message,) = [m for m in warnings if "exited" in m]
    expected = f"CARLA server 1 (port {victim.rpc_port}, GPU 0) exited (exit code -9); restart attempt 1 in 0.05 s"
    assert message == expected
    assert any(f"restarted CARLA server 1 (port {victim.rpc_port}" in r.getMessage() for r in caplog.records)
    (status,) = [s for s in supervisor.status() if s.index == 1]
    assert status.restarts == 1 and status.last_exit_code == -9 and status.healthy


def test_backoff_grows_is_capped_and_the_supervisor_gives_up(supervise, fake_carla, caplog, monkeypatch):
    caplog.set_level(logging.INFO, logger=LOGGER)
    _, state = fake_carla
    monkeypatch.setenv("FAKE_EXIT_AFTER", "0.05")  # every incarnation crashes (exit code 3) soon after it listens
    supervisor = supervise(max_restarts=5)
    supervisor.start()
    wait_for(supervisor.gave_up, timeout_s=30.0, what="the supervisor to give up")

    port = supervisor.specs[0].rpc_port
    messages = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    scheduled = [m for m in messages if "restart attempt" in m]
    assert all(m.startswith(f"CARLA server 0 (port {port}, GPU 0) exited (exit code 3);") for m in scheduled)
    attempts = [int(re.search(r"restart attempt (\d+)", m).group(1)) for m in scheduled]
    delays = [float(re.search(r"in ([0-9.]+) s", m).group(1)) for m in scheduled]
    assert attempts == [1, 2, 3, 4, 5]
    assert delays == [0.05, 0.1, 0.2, 0.2, 0.2]  # base 0.05 doubling, capped at 0.2
    (gave_up,) = [r for r in caplog.records if r.levelno == logging.ERROR and r.name == LOGGER]
    assert f"CARLA server 0 (port {port}, GPU 0)" in gave_up.getMessage()
    assert "giving up: 5 restarts" in gave_up.getMessage()
    # The restarts really waited their back-off: each start at least its delay after the previous one.
    times = [record["time"] for record in starts(state, port)]
    assert len(times) == 6
    gaps = [later - earlier for earlier, later in zip(times, times[1:], strict=False)]
    for gap, delay in zip(gaps, delays, strict=True):
        assert gap >= delay
    # Nothing is left running once it gave up on the only server.
    (status,) = supervisor.status()
    assert status.gave_up and status.pid is None and status.restarts == 5
    for record in starts(state, port):
        assert not alive(record["pid"])
        wait_for(lambda record=record: not alive(record["child"]), timeout_s=5.0, what="children to go")


def test_a_server_that_stops_answering_is_stopped_and_restarted(supervise, fake_carla, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    _, state = fake_carla
    supervisor = supervise()
    supervisor.start()
    assert supervisor.wait_healthy(20.0)
    port = supervisor.specs[0].rpc_port
    (first,) = starts(state, port)
    command(state, port, "close")  # alive, but the rpc port no longer answers

    wait_for(lambda: len(starts(state, port)) == 2, what="the restart")
    assert supervisor.wait_healthy(20.0)
    assert not alive(first["pid"]) and not alive(first["child"])
    (message,) = [r.getMessage() for r in caplog.records if "stopped answering" in r.getMessage()]
    assert f"CARLA server 0 (port {port}, GPU 0) stopped answering on port {port} (2 failed checks)" in message
    assert message.endswith("; stopped it (exit code -15); restart attempt 1 in 0.05 s")


def test_backoff_resets_once_a_server_stayed_healthy(supervise, fake_carla, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    _, state = fake_carla
    supervisor = supervise(healthy_reset_s=0.3)
    supervisor.start()
    assert supervisor.wait_healthy(20.0)
    port = supervisor.specs[0].rpc_port
    for round_ in (1, 2):
        command(state, port, "exit 7")
        wait_for(lambda round_=round_: len(starts(state, port)) == round_ + 1, what="the restart")
        assert supervisor.wait_healthy(20.0)
        wait_for(lambda: supervisor.status()[0].attempt == 0, timeout_s=10.0, what="the back-off reset")
    scheduled = [r.getMessage() for r in caplog.records if "restart attempt" in r.getMessage()]
    assert len(scheduled) == 2
    assert all(m.endswith("exited (exit code 7); restart attempt 1 in 0.05 s") for m in scheduled)


def test_a_restart_that_cannot_start_is_a_failed_attempt_and_retried(supervise, fake_carla, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    script, state = fake_carla
    # Unlimited restarts: however long this thread takes to chmod back, the supervisor must not give up.
    supervisor = supervise(max_restarts=-1)
    supervisor.start()
    assert supervisor.wait_healthy(20.0)
    port = supervisor.specs[0].rpc_port
    script.chmod(0o644)  # the launcher cannot run for a while
    command(state, port, "exit 5")
    wait_for(lambda: any("cannot start" in r.getMessage() for r in caplog.records), what="a failed start")
    script.chmod(0o755)
    wait_for(lambda: len(starts(state, port)) == 2, what="the restart once it can run again")
    assert supervisor.wait_healthy(20.0)
    scheduled = [r.getMessage() for r in caplog.records if "restart attempt" in r.getMessage()]
    assert scheduled[0].endswith("exited (exit code 5); restart attempt 1 in 0.05 s")
    assert "cannot start: [Errno 13] Permission denied" in scheduled[1]
    assert "restart attempt 2 in 0.10 s" in scheduled[1]


def test_a_server_that_never_answers_times_out_at_startup(supervise, fake_carla, caplog, monkeypatch):
    caplog.set_level(logging.INFO, logger=LOGGER)
    _, state = fake_carla
    monkeypatch.setenv("FAKE_LISTEN_DELAY", "600")
    supervisor = supervise(startup_timeout_s=0.5, max_restarts=0)
    supervisor.start()
    wait_for(supervisor.gave_up, timeout_s=20.0, what="the startup timeout")
    port = supervisor.specs[0].rpc_port
    (message,) = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert f"did not answer on port {port} within startup_timeout_s=0.5" in message
    (record,) = starts(state, port)
    assert not alive(record["pid"])
    wait_for(lambda: not alive(record["child"]), timeout_s=5.0, what="the child to go")


def test_stop_leaves_no_process_alive(supervise, fake_carla):
    _, state = fake_carla
    supervisor = supervise(gpus=(0, 1), servers_per_gpu=2)
    supervisor.start()
    assert supervisor.wait_healthy(20.0)
    records = starts(state)
    assert len(records) == 4
    pgids = {record["pgid"] for record in records}
    assert len(group_members(pgids)) == 8  # 4 leaders + their children
    supervisor.stop()
    assert group_members(pgids) == []  # stop() returns once every group is gone, not just its leader
    assert all(status.pid is None and not status.healthy for status in supervisor.status())
    assert not any(port_in_use(spec.rpc_port) for spec in supervisor.specs)


def test_stop_kills_a_server_that_ignores_sigterm(supervise, fake_carla, caplog, monkeypatch):
    caplog.set_level(logging.INFO, logger=LOGGER)
    _, state = fake_carla
    monkeypatch.setenv("FAKE_IGNORE_TERM", "1")
    supervisor = supervise(stop_grace_s=0.3)
    supervisor.start()
    assert supervisor.wait_healthy(20.0)
    (record,) = starts(state)
    began = time.monotonic()
    supervisor.stop()
    assert time.monotonic() - began >= 0.3
    assert group_members({record["pgid"]}) == []
    assert any("SIGKILL" in r.getMessage() for r in caplog.records)


def test_start_refuses_a_port_that_another_process_holds(supervise, fake_carla):
    _, state = fake_carla
    supervisor = supervise(gpus=(0,), servers_per_gpu=2)
    squatted = supervisor.specs[1].streaming_port
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", squatted))
        squatter.listen(1)
        with pytest.raises(PortInUseError, match=rf"port {squatted} of CARLA server 1 "):
            supervisor.start()
    assert starts(state) == []  # nothing was started


def test_start_refuses_a_missing_executable(tmp_path):
    config = CarlaServersConfig(executable=str(tmp_path / "nowhere" / "CarlaUE4.sh"), **FAST)
    with pytest.raises(ConfigError, match="config key 'executable'"):
        CarlaServerSupervisor(config).start()


# -- command line ---------------------------------------------------------------------------------


def test_cli_takes_a_path_flag_as_written(capsys):
    odd = "/opt/carla,0.9.15=x/${odd}/CarlaUE4.sh"  # nothing in it is OmegaConf syntax once set on the dataclass
    assert main(["--executable", odd, "--dry-run"]) == 0
    assert all(shlex.split(line)[1] == odd for line in capsys.readouterr().out.splitlines())


def test_cli_reports_a_config_error_from_start_in_one_line(tmp_path, capsys):
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:  # main installs its own SIGTERM / SIGINT handlers before it starts the servers
        code = main(["--executable", str(tmp_path / "nowhere" / "CarlaUE4.sh"), "--gpus", "0"])
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    assert code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("python -m clear.cluster.carla_servers: config error: config key 'executable'")


def test_cli_dry_run_prints_every_command_line(capsys):
    code = main(["--gpus", "0,1", "--servers-per-gpu", "2", "--executable", "/opt/carla/CarlaUE4.sh", "--dry-run"])
    assert code == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4
    for index, line in enumerate(lines):
        words = shlex.split(line)
        gpu = index // 2
        assert words[0] == f"CUDA_VISIBLE_DEVICES={gpu}" and words[1] == "/opt/carla/CarlaUE4.sh"
        assert f"-carla-rpc-port={2000 + 4 * index}" in words and f"-graphicsadapter={gpu}" in words


@pytest.mark.parametrize(
    ("argv", "key"),
    [
        (["port_stride=2"], "port_stride"),
        (["--servers-per-gpu", "0"], "servers_per_gpu"),
        (["backof_cap_s=3"], "backof_cap_s"),  # a typo fails with the key's name
    ],
)
def test_cli_config_errors_exit_2_naming_the_key(argv, key, capsys):
    assert main([*argv, "--dry-run"]) == 2
    assert f"config key '{key}'" in capsys.readouterr().err


def test_cli_runs_until_sigterm_and_stops_every_server(fake_carla, tmp_path):
    script, state = fake_carla
    base = free_port_block(2, 4)
    proc = subprocess.Popen(
        [sys.executable, "-m", "clear.cluster.carla_servers", "--gpus", "0,1", "--servers-per-gpu", "1"]
        + ["--executable", str(script), "--base-port", str(base), "--log-dir", str(tmp_path / "logs")]
        + ["check_interval_s=0.05", "stop_grace_s=2"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        for port in (base, base + 4):
            wait_for(lambda port=port: server_alive("127.0.0.1", port, 0.5), timeout_s=60.0, what=f"port {port}")
        records = starts(state)
        gpu_of_port = {int(a.split("=")[1]): r["cuda"] for r in records for a in r["argv"] if "rpc-port" in a}
        assert gpu_of_port == {base: "0", base + 4: "1"}
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    assert "received SIGTERM: stopping" in output
    assert group_members({r["pgid"] for r in records}) == []
    logs = sorted(p.name for p in (tmp_path / "logs").iterdir())
    assert logs == [f"carla-0-port{base}.log", f"carla-1-port{base + 4}.log"]


# -- infra/carla templates ------------------------------------------------------------------------


def read_unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=True, comment_prefixes=("#", ";"))
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string((CARLA_INFRA / name).read_text())
    return parser


def test_systemd_unit_runs_the_cli_as_a_non_root_user_with_restart_on_failure(capsys):
    unit = read_unit("carla-servers.service")
    service = unit["Service"]
    assert service["User"] and service["User"] not in ("root", "0")
    assert service["Restart"] == "on-failure"
    command_line = shlex.split(service["ExecStart"])
    assert command_line[0].startswith("/")  # systemd wants an absolute path
    at = command_line.index("-m")
    assert command_line[at + 1] == "clear.cluster.carla_servers"
    # The unit's arguments are a valid command line for the CLI (parsed and validated by it).
    assert main([*command_line[at + 2 :], "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 16  # 8 GPUs x 2 servers, as on the paper's V100 nodes
    # systemd waits longer than two full stops (one the monitor may be in, then stop()), each a SIGTERM
    # grace and a reap after SIGKILL, before it SIGKILLs the whole cgroup.
    assert service["KillMode"] == "mixed"
    assert float(service["TimeoutStopSec"]) > 2 * (CarlaServersConfig().stop_grace_s + REAP_AFTER_KILL_S)
    assert unit["Install"]["WantedBy"] == "multi-user.target"


def tunnel_command(env: dict[str, str]) -> list[str]:
    out = subprocess.run(
        ["bash", str(CARLA_INFRA / "carla-tunnel.sh"), "--dry-run", "carla-host-1"],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return shlex.split(out)


def test_tunnel_forwards_every_rpc_and_streaming_port_on_loopback_only():
    layout = CarlaServersConfig(gpus=list(range(8)), servers_per_gpu=2, base_port=2000, port_stride=4)
    words = tunnel_command({"CARLA_BASE_PORT": "2000", "CARLA_SERVERS": "16", "CARLA_PORT_STRIDE": "4"})
    assert words[0] == "autossh" and words[-1] == "carla-host-1"
    assert "-N" in words
    assert words[words.index("-M") + 1] == "0"
    options = {words[i + 1] for i, word in enumerate(words) if word == "-o"}
    assert {"ServerAliveInterval=10", "ServerAliveCountMax=3", "ExitOnForwardFailure=yes"} <= options
    assert {"BatchMode=yes", "PasswordAuthentication=no", "GatewayPorts=no"} <= options
    forwards = [words[i + 1] for i, word in enumerate(words) if word == "-L"]
    assert words.count("-R") == 0 and words.count("-D") == 0
    forwarded = set()
    for spec in forwards:
        bind, local, host, remote = spec.split(":")
        assert bind == "127.0.0.1" and host == "127.0.0.1"  # loopback on both ends
        assert local == remote  # CARLA's streaming token carries the server's port number
        forwarded.add(int(local))
    expected = {port for spec in server_specs(layout) for port in (spec.rpc_port, spec.streaming_port)}
    assert forwarded == expected and len(forwards) == 32


def test_tunnel_refuses_a_layout_that_would_collide():
    result = subprocess.run(
        ["bash", str(CARLA_INFRA / "carla-tunnel.sh"), "--dry-run", "carla-host-1"],
        env={**os.environ, "CARLA_PORT_STRIDE": "2"},
        capture_output=True,
        text=True,
    )
    assert result.returncode != 0 and "CARLA_PORT_STRIDE" in result.stderr


def test_tunnel_unit_runs_the_script_as_a_non_root_user():
    unit = read_unit("carla-tunnel@.service")
    service = unit["Service"]
    assert service["User"] and service["User"] not in ("root", "0")
    command_line = shlex.split(service["ExecStart"])
    assert command_line[0].endswith("/infra/carla/carla-tunnel.sh") and command_line[-1] == "%i"
    assert service["Restart"] == "always"
