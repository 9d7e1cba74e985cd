"""Per-step call cost of a simulator actor: ordinary Ray actor calls vs Ray Compiled Graphs, zero-copy, crashes.

A stand-in simulator actor (``StepActor``: ``step(action) -> {"image": uint8, "speed": float32}``, a fresh
array each call, no sleep, so only the call machinery is measured) answers at two observation sizes:
``tiny`` (64x128x3 uint8, 24 KiB) and ``paper`` (2x448x448x3 uint8, 1.2 MB, the paper's two cameras).
Actors are created as the simulator pool creates them (``max_restarts``, ``max_task_retries=0``,
0.1 CPU each so the twelve of the 4-actor setup fit a 2-core laptop cluster). Prints ONE JSON object to stdout:

1. ``calls``: per-step round trip, per size, for
   - ``ordinary``: ``ray.get(actor.step.remote(a))``;
   - ``compiled``: a Ray Compiled Graph (``InputNode`` -> ``actor.step.bind`` -> ``experimental_compile``,
     CPU shared-memory channels), ``ray.get(compiled.execute(a))``;
   sequentially on one actor (``sequential``) and with 4 actors in flight at once (``concurrent_4``:
   ordinary = 4 ``.remote`` then one ``ray.get``; compiled as one ``MultiOutputNode`` graph over the 4
   actors (``compiled_multi``) and as 4 single-actor graphs executed together (``compiled_per_actor``)).
   Each: latency median / p90 (per call sequentially, per round of 4 concurrently), calls/s, and CPU
   microseconds per call of the driver (``time.process_time``), of the actors and of the raylet (both
   from /proc). The modes run in alternating blocks on their own actors, so drifting load on a shared
   machine hits all alike; a graph is compiled at the start of its block and torn down at its end,
   because compiled actors busy-poll their channels while idle (measured: ``idle_actor_cpu_fraction``).
2. the channel buffer (``calls.paper.compiled_default_buffer``): ``experimental_compile(_buffer_size_bytes=)``
   sets a channel's initial size (default ``RAY_CGRAPH_buffer_size_bytes`` / ``DAGContext.buffer_size_bytes``,
   1 MB); a larger reply makes the writer allocate a bigger channel once and tell the readers. The benchmark
   sizes the buffer to the serialized reply and also runs the paper size with the default buffer, so both
   the resize and the explicit size are measured.
3. ``zero_copy``: how the image arrives: ``flags.writeable``, the memory mapping that backs it (a
   ``/dev/shm/plasma*`` file is the object store, ``[anonymous]`` is process memory), the time of
   ``ray.get`` on a reply that is already local, and the same for a pickled copy (the actor returns
   ``pickle.dumps(obs)``, the driver unpickles: a private, writeable array) next to the driver's own
   ``np.copy`` of the image. For the compiled graph, the same flags plus how many replies the driver
   can hold before the channel's ring of buffers stalls (held arrays alias the channel's memory).
4. ``crash``: the actor process is SIGKILLed between submit and get. Ordinary: the exception, time until
   calls work again on the restarted actor. Compiled (one actor; 4-actor multi-output graph; 4
   per-actor graphs): the exceptions, whether the graph still runs, teardown, the actor's restart,
   recompiling, and the time from the kill to the first good step. Every wait has a timeout.
5. ``verdict``: computed from the above: the compiled graph's saving per call in each setup, whether it
   survived the crash, whether idle compiled actors busy-poll, and which one to keep: compiled only if,
   in every setup, a layout of it is faster, its idle actors do not spin a core, and a crash needs no
   graph teardown and recompile (the pool's restart-and-report must stay the recovery).

    .venv/bin/python benchmarks/ray_channels.py [--calls 2000] [--blocks 4] [--quick]
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import os  # noqa: E402
import pickle  # noqa: E402
import signal  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import ray  # noqa: E402
from ray.dag import InputNode, MultiOutputNode  # noqa: E402
from ray.dag.context import DAGContext  # noqa: E402

from clear.benchmarking import emit, json_stdout, machine_info, progress  # noqa: E402

NAME = "ray_channels"
OBS_SHAPES = {"tiny": (64, 128, 3), "paper": (2, 448, 448, 3)}
CONCURRENT = 4
GET_TIMEOUT_S = 30.0  # any single reply; a healthy one takes milliseconds
RECOVERY_DEADLINE_S = 90.0  # a crash test gives up (and says so) after this long
HOLD_PROBE_TIMEOUT_S = 2.0  # how long a stalled compiled read may wait in the held-replies probe
# Restarts as the simulator pool sets them; 0.1 CPU so the 12 actors of the concurrent setup (3 modes x 4) fit
# the 2-CPU embedded cluster at once (the stand-in step does no work worth a core).
ACTOR_OPTIONS = {"num_cpus": 0.1, "max_restarts": 3, "max_task_retries": 0}
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


class StepActor:
    """A simulator's step with the env taken out: a fresh observation per call, the action echoed as speed."""

    def __init__(self, shape: tuple[int, ...]):
        self.shape = tuple(shape)
        self.steps = 0

    def pid(self) -> int:
        return os.getpid()

    def step(self, action: float) -> dict[str, np.ndarray]:
        self.steps += 1
        return {
            "image": np.full(self.shape, self.steps % 256, dtype=np.uint8),
            "speed": np.array([action], dtype=np.float32),
        }

    def step_pickled(self, action: float) -> bytes:
        # protocol 4 keeps the array in-band: the driver's pickle.loads builds a private copy
        return pickle.dumps(self.step(action), protocol=4)


RemoteStepActor = ray.remote(StepActor)


# ---------------------------------------------------------------- measuring helpers


def _proc_cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of another process (Linux /proc), None where it cannot be read."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS
    except (OSError, IndexError, ValueError):
        return None


def _raylet_pid() -> int | None:
    try:  # private API: the embedded node's process table; only used to attribute CPU
        return ray._private.worker._global_node.all_processes["raylet"][0].process.pid
    except Exception:
        return None


class CpuMeter:
    """Driver, actor and raylet CPU seconds over a block of calls."""

    def __init__(self, actor_pids: list[int]):
        self.actor_pids = actor_pids
        self.raylet = _raylet_pid()

    def read(self) -> dict[str, float | None]:
        actors = [_proc_cpu_s(pid) for pid in self.actor_pids]
        return {
            "driver": time.process_time(),
            "actors": None if any(value is None for value in actors) else sum(actors),
            "raylet": _proc_cpu_s(self.raylet),
        }


def _delta(after: dict, before: dict) -> dict[str, float | None]:
    return {k: None if after[k] is None or before[k] is None else after[k] - before[k] for k in after}


class Series:
    """Latencies and CPU accumulated over alternating blocks of one mode."""

    def __init__(self, calls_per_round: int):
        self.calls_per_round = calls_per_round
        self.latencies: list[float] = []
        self.wall = 0.0
        self.cpu: dict[str, float | None] = {"driver": 0.0, "actors": 0.0, "raylet": 0.0}

    def run_block(self, one_round: Callable[[int], None], rounds: int, meter: CpuMeter, start: int) -> None:
        before, began = meter.read(), time.perf_counter()
        for i in range(rounds):
            t0 = time.perf_counter()
            one_round(start + i)
            self.latencies.append(time.perf_counter() - t0)
        self.wall += time.perf_counter() - began
        for key, value in _delta(meter.read(), before).items():
            self.cpu[key] = None if value is None or self.cpu[key] is None else self.cpu[key] + value

    def summary(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies) * 1e6
        calls = len(self.latencies) * self.calls_per_round
        per_call = {k: None if v is None else round(v / calls * 1e6, 2) for k, v in self.cpu.items()}
        return {
            "calls": calls,
            "latency_us_median": round(float(np.median(lat)), 1),
            "latency_us_p90": round(float(np.percentile(lat, 90)), 1),
            "latency_us_mean": round(float(lat.mean()), 1),
            "latency_is_per": "call" if self.calls_per_round == 1 else f"round of {self.calls_per_round} calls",
            "calls_per_s": round(calls / self.wall, 1),
            "us_per_call": round(self.wall / calls * 1e6, 1),
            "driver_cpu_us_per_call": per_call["driver"],
            "actors_cpu_us_per_call": per_call["actors"],
            "raylet_cpu_us_per_call": per_call["raylet"],
        }


def _action(i: int) -> float:
    return float(i % 1000) * 0.01


def _check(obs: dict, action: float, shape: tuple[int, ...]) -> None:
    """Every reply is the one asked for (the action comes back as speed) and has the right image."""
    image, speed = obs["image"], obs["speed"]
    if image.shape != shape or image.dtype != np.uint8 or speed[0] != np.float32(action):
        raise AssertionError(f"wrong reply: image {image.shape} {image.dtype}, speed {speed} for action {action}")


def _error(exc: BaseException) -> dict[str, Any]:
    return {
        "type": type(exc).__name__,
        "mro": [cls.__name__ for cls in type(exc).__mro__[1:4]],
        "message": " ".join(str(exc).split())[:300],
    }


def _make_actors(shape: tuple[int, ...], count: int) -> tuple[list, list[int]]:
    actors = [RemoteStepActor.options(**ACTOR_OPTIONS).remote(shape) for _ in range(count)]
    pids = ray.get([actor.pid.remote() for actor in actors], timeout=120)
    return actors, pids


def _serialized_bytes(shape: tuple[int, ...]) -> int:
    """The reply's size in a channel: serialized data plus metadata (what the channel checks on write)."""
    context = ray._private.worker.global_worker.get_serialization_context()
    serialized = context.serialize(StepActor(shape).step(0.0))
    return int(serialized.total_bytes + len(serialized.metadata))


def _compile(node, buffer_bytes: int | None) -> tuple[Any, float]:
    began = time.perf_counter()
    compiled = node.experimental_compile(_buffer_size_bytes=buffer_bytes)
    return compiled, time.perf_counter() - began


def _single_graph(actor):
    with InputNode() as inp:
        node = actor.step.bind(inp)
    return node


def _multi_graph(actors):
    with InputNode() as inp:
        node = MultiOutputNode([actor.step.bind(inp[k]) for k, actor in enumerate(actors)])
    return node


def _teardown(compiled) -> float | dict:
    began = time.perf_counter()
    try:
        compiled.teardown()
    except Exception as exc:  # a graph a crash already shut down may complain; the time still counts
        return {"error": _error(exc), "s": round(time.perf_counter() - began, 3)}
    return round(time.perf_counter() - began, 3)


def _idle_cpu_fraction(pids: list[int], seconds: float) -> float | None:
    """CPU seconds the actors burn per wall second while nobody calls them (a polling channel would show)."""
    before = [_proc_cpu_s(pid) for pid in pids]
    time.sleep(seconds)
    after = [_proc_cpu_s(pid) for pid in pids]
    if any(v is None for v in before + after):
        return None
    return round((sum(after) - sum(before)) / seconds, 4)


# ---------------------------------------------------------------- 1 + 2: call cost


def _open_ordinary(actors: list, shape: tuple[int, ...], buffer_bytes: int) -> tuple[Callable[[int], None], list]:
    """Plain actor calls: submit to every actor, then one ``ray.get`` (one actor: ``ray.get(ref)``)."""
    if len(actors) == 1:
        (actor,) = actors

        def one_call(i: int) -> None:
            a = _action(i)
            _check(ray.get(actor.step.remote(a), timeout=GET_TIMEOUT_S), a, shape)

        return one_call, []

    def one_round(i: int) -> None:
        acts = [_action(i + k) for k in range(len(actors))]
        refs = [actor.step.remote(a) for actor, a in zip(actors, acts, strict=True)]
        for obs, a in zip(ray.get(refs, timeout=GET_TIMEOUT_S), acts, strict=True):
            _check(obs, a, shape)

    return one_round, []


def _open_compiled(actors: list, shape: tuple[int, ...], buffer_bytes: int) -> tuple[Callable[[int], None], list]:
    """One compiled graph over all the actors (a ``MultiOutputNode`` when there are several)."""
    if len(actors) == 1:
        graph = _compile(_single_graph(actors[0]), buffer_bytes)[0]

        def one_call(i: int) -> None:
            a = _action(i)
            obs = ray.get(graph.execute(a), timeout=GET_TIMEOUT_S)
            _check(obs, a, shape)
            del obs  # the reply aliases the channel's buffer: let it go before the ring comes round

        return one_call, [graph]

    graph = _compile(_multi_graph(actors), buffer_bytes)[0]

    def one_round(i: int) -> None:
        acts = [_action(i + k) for k in range(len(actors))]
        outs = ray.get(graph.execute(*acts), timeout=GET_TIMEOUT_S)
        for obs, a in zip(outs, acts, strict=True):
            _check(obs, a, shape)
        del outs

    return one_round, [graph]


def _open_compiled_per_actor(
    actors: list, shape: tuple[int, ...], buffer_bytes: int
) -> tuple[Callable[[int], None], list]:
    """One single-actor graph per actor, all executed before any is read (a crash stays in one graph)."""
    graphs = [_compile(_single_graph(actor), buffer_bytes)[0] for actor in actors]

    def one_round(i: int) -> None:
        acts = [_action(i + k) for k in range(len(actors))]
        refs = [graph.execute(a) for graph, a in zip(graphs, acts, strict=True)]
        for ref, a in zip(refs, acts, strict=True):
            obs = ray.get(ref, timeout=GET_TIMEOUT_S)
            _check(obs, a, shape)
            del obs

    return one_round, graphs


def measure_setup(shape: tuple[int, ...], count: int, openers: dict, rounds: int, blocks: int, warmup: int) -> dict:
    """Alternating blocks of each mode, each on its own ``count`` actors.

    A compiled graph is compiled at the start of its block and torn down at its end: its actors' execution
    loops poll their channels while idle (``idle_actor_cpu_fraction``), which would otherwise take CPU
    from the other modes' blocks on a 2-core machine.
    """
    buffer_bytes = _serialized_bytes(shape) + 4096  # the reply plus room, so no write has to resize
    actors, pids = {}, {}
    for mode in openers:
        actors[mode], pids[mode] = _make_actors(shape, count)
    series = {mode: Series(count) for mode in openers}
    meters = {mode: CpuMeter(pids[mode]) for mode in openers}
    open_s: dict[str, list[float]] = {mode: [] for mode in openers}
    idle: dict[str, float | None] = {}
    try:
        for block in range(blocks):
            for mode, opener in openers.items():
                began = time.perf_counter()
                one_round, graphs = opener(actors[mode], shape, buffer_bytes)
                open_s[mode].append(time.perf_counter() - began)
                try:
                    for i in range(warmup):
                        one_round(i)
                    if block == 0:
                        idle[mode] = _idle_cpu_fraction(pids[mode], 1.0)
                    series[mode].run_block(one_round, rounds, meters[mode], block * rounds)
                finally:
                    for graph in graphs:
                        _teardown(graph)
    finally:
        for mode in openers:
            for actor in actors[mode]:
                ray.kill(actor)
    out: dict[str, Any] = {}
    for mode in openers:
        out[mode] = series[mode].summary()
        if mode != "ordinary":
            out[mode]["compile_s_median"] = round(float(np.median(open_s[mode])), 3)
    out["idle_actor_cpu_fraction"] = idle
    return out


def measure_calls(size: str, shape: tuple[int, ...], calls: int, blocks: int, warmup: int) -> dict:
    result: dict[str, Any] = {"shape": list(shape), "reply_bytes": _serialized_bytes(shape)}
    rounds_seq = max(calls // blocks, 1)
    rounds_con = max(calls // CONCURRENT // blocks, 1)
    progress(NAME, f"{size}: sequential, ordinary vs compiled ({rounds_seq * blocks} calls each)")
    try:
        result["sequential"] = measure_setup(
            shape, 1, {"ordinary": _open_ordinary, "compiled": _open_compiled}, rounds_seq, blocks, warmup
        )
    except Exception as exc:
        result["sequential"] = {"error": _error(exc)}
        progress(NAME, f"  sequential failed: {type(exc).__name__}: {exc}")
    if size == "paper":
        result["compiled_default_buffer"] = measure_default_buffer(shape, max(rounds_seq * blocks // 4, 20), warmup)
    progress(NAME, f"{size}: {CONCURRENT} actors in flight ({rounds_con * blocks} rounds per mode)")
    openers = {
        "ordinary": _open_ordinary,
        "compiled_multi": _open_compiled,
        "compiled_per_actor": _open_compiled_per_actor,
    }
    try:
        result["concurrent_4"] = measure_setup(shape, CONCURRENT, openers, rounds_con, blocks, warmup)
    except Exception as exc:
        result["concurrent_4"] = {"error": _error(exc)}
        progress(NAME, f"  concurrent failed: {type(exc).__name__}: {exc}")
    return result


def measure_default_buffer(shape: tuple[int, ...], calls: int, warmup: int) -> dict:
    """The paper reply through a channel left at the default size: the first write resizes it."""
    default = DAGContext.get_current().buffer_size_bytes
    (actor,), pids = _make_actors(shape, 1)
    compiled = None
    try:
        compiled, compile_s = _compile(_single_graph(actor), None)
        began = time.perf_counter()
        obs = ray.get(compiled.execute(0.0), timeout=GET_TIMEOUT_S)  # the resizing write
        first_s = time.perf_counter() - began
        _check(obs, 0.0, shape)
        del obs

        def call(i: int) -> None:
            a = _action(i)
            reply = ray.get(compiled.execute(a), timeout=GET_TIMEOUT_S)
            _check(reply, a, shape)
            del reply

        for i in range(warmup):
            call(i)
        series = Series(1)
        series.run_block(call, calls, CpuMeter(pids), 0)
        return {
            "default_buffer_size_bytes": default,
            "reply_bytes": _serialized_bytes(shape),
            "first_call_s": round(first_s, 4),
            "compile_s": round(compile_s, 3),
            **series.summary(),
        }
    except Exception as exc:
        return {"default_buffer_size_bytes": default, "error": _error(exc)}
    finally:
        if compiled is not None:
            _teardown(compiled)
        ray.kill(actor)


# ---------------------------------------------------------------- 3: zero-copy


def _backing(array: np.ndarray) -> str:
    """The mapping of this process that holds the array's first byte (/proc/self/maps)."""
    address = array.ctypes.data
    try:
        with open("/proc/self/maps") as handle:
            for line in handle:
                fields = line.split()
                low, high = (int(x, 16) for x in fields[0].split("-"))
                if low <= address < high:
                    return fields[5] if len(fields) > 5 else "[anonymous]"
    except OSError:
        return "unknown (no /proc)"
    return "unmapped?"


def _base_chain(array: np.ndarray) -> list[str]:
    chain, node = [], array
    while node is not None and len(chain) < 6:
        chain.append(f"{type(node).__module__}.{type(node).__name__}")
        node = node.base if isinstance(node, np.ndarray) else getattr(node, "obj", None)
    return chain


def _in_object_store(mapping: str) -> bool:
    return "plasma" in os.path.basename(mapping)


def measure_zero_copy(shape: tuple[int, ...], calls: int) -> dict:
    (actor,), _ = _make_actors(shape, 1)
    result: dict[str, Any] = {}
    try:
        get_s, pickled_s, cpu, pickled_cpu = [], [], 0.0, 0.0
        for i in range(calls):
            a = _action(i)
            ref = actor.step.remote(a)
            ray.wait([ref], timeout=GET_TIMEOUT_S, fetch_local=True)  # reply local: time the get alone
            c0, t0 = time.process_time(), time.perf_counter()
            obs = ray.get(ref, timeout=GET_TIMEOUT_S)
            get_s.append(time.perf_counter() - t0)
            cpu += time.process_time() - c0
            _check(obs, a, shape)
            ref = actor.step_pickled.remote(a)
            ray.wait([ref], timeout=GET_TIMEOUT_S, fetch_local=True)
            c0, t0 = time.process_time(), time.perf_counter()
            copied = pickle.loads(ray.get(ref, timeout=GET_TIMEOUT_S))
            pickled_s.append(time.perf_counter() - t0)
            pickled_cpu += time.process_time() - c0
            _check(copied, a, shape)
        copy_s = []
        for _ in range(calls):
            t0 = time.perf_counter()
            np.copy(obs["image"])
            copy_s.append(time.perf_counter() - t0)
        mapping = _backing(obs["image"])
        result["ordinary"] = {
            "writeable": bool(obs["image"].flags.writeable),
            "backing": mapping,
            "in_object_store": _in_object_store(mapping),
            "base_chain": _base_chain(obs["image"]),
            "get_after_ready_us_median": round(float(np.median(get_s)) * 1e6, 1),
            "get_driver_cpu_us": round(cpu / calls * 1e6, 1),
        }
        result["pickled_copy"] = {
            "writeable": bool(copied["image"].flags.writeable),
            "backing": _backing(copied["image"]),
            "get_and_unpickle_us_median": round(float(np.median(pickled_s)) * 1e6, 1),
            "get_and_unpickle_driver_cpu_us": round(pickled_cpu / calls * 1e6, 1),
        }
        result["driver_np_copy_us_median"] = round(float(np.median(copy_s)) * 1e6, 1)
        del obs, copied
    except Exception as exc:
        result["ordinary_error"] = _error(exc)
    finally:
        ray.kill(actor)
    result["compiled"] = measure_compiled_aliasing(shape)
    return result


def measure_compiled_aliasing(shape: tuple[int, ...]) -> dict:
    """Flags of a compiled reply, and how many replies can be kept before the channel's buffers run out."""
    (actor,), _ = _make_actors(shape, 1)
    compiled = None
    out: dict[str, Any] = {"max_inflight_executions": DAGContext.get_current().max_inflight_executions}
    try:
        compiled, _ = _compile(_single_graph(actor), _serialized_bytes(shape) + 4096)
        obs = ray.get(compiled.execute(0.0), timeout=GET_TIMEOUT_S)
        mapping = _backing(obs["image"])
        out.update(
            writeable=bool(obs["image"].flags.writeable),
            backing=mapping,
            in_object_store=_in_object_store(mapping),
            base_chain=_base_chain(obs["image"]),
        )
        held = [obs["image"]]
        first_values = [int(obs["image"].flat[0])]
        del obs
        stalled = None
        for i in range(1, 4 * out["max_inflight_executions"]):
            began = time.perf_counter()
            try:
                reply = ray.get(compiled.execute(_action(i)), timeout=HOLD_PROBE_TIMEOUT_S)
            except Exception as exc:
                stalled = {"after_holding": len(held), "error": _error(exc), "s": round(time.perf_counter() - began, 2)}
                break
            held.append(reply["image"])
            first_values.append(int(reply["image"].flat[0]))
            del reply
        # did the replies we kept stay as they were written (i.e. the ring did not overwrite them)?
        out["held_replies_unchanged"] = [int(h.flat[0]) for h in held] == first_values
        out["holding_stalls_channel"] = stalled
        held.clear()
        try:
            reply = ray.get(compiled.execute(0.5), timeout=GET_TIMEOUT_S)
            _check(reply, 0.5, shape)
            del reply
            out["usable_after_release"] = True
        except Exception as exc:
            out["usable_after_release"] = False
            out["after_release_error"] = _error(exc)
    except Exception as exc:
        out["error"] = _error(exc)
    finally:
        if compiled is not None:
            _teardown(compiled)
        ray.kill(actor)
    return out


# ---------------------------------------------------------------- 4: crash


def _until(fn: Callable[[], Any], deadline: float) -> tuple[Any, list[dict]]:
    """Call ``fn`` until it returns (or the deadline passes); the errors met on the way."""
    errors: list[dict] = []
    while time.perf_counter() < deadline:
        try:
            return fn(), errors
        except Exception as exc:
            errors.append(_error(exc))
            time.sleep(0.02)
    raise TimeoutError(f"no success before the deadline; errors: {errors[-3:]}")


def _summarise_errors(errors: list[dict]) -> dict:
    counts: dict[str, int] = {}
    for err in errors:
        counts[err["type"]] = counts.get(err["type"], 0) + 1
    return {"counts": counts, "first": errors[0] if errors else None}


def crash_ordinary(shape: tuple[int, ...]) -> dict:
    (actor,), (pid,) = _make_actors(shape, 1)
    out: dict[str, Any] = {}
    try:
        for i in range(20):
            ray.get(actor.step.remote(_action(i)), timeout=GET_TIMEOUT_S)
        ref = actor.step.remote(1.0)
        killed = time.perf_counter()
        os.kill(pid, signal.SIGKILL)
        deadline = killed + RECOVERY_DEADLINE_S
        try:
            _check(ray.get(ref, timeout=GET_TIMEOUT_S), 1.0, shape)
            out["in_flight_call"] = "returned (it ran before the kill)"
        except Exception as exc:
            out["in_flight_call"] = _error(exc)
            out["in_flight_error_after_s"] = round(time.perf_counter() - killed, 3)
        _, errors = _until(lambda: _check(ray.get(actor.step.remote(2.0), timeout=GET_TIMEOUT_S), 2.0, shape), deadline)
        out["recovery_s"] = round(time.perf_counter() - killed, 3)
        out["errors_while_restarting"] = _summarise_errors(errors)
        out["restarted_pid_differs"] = ray.get(actor.pid.remote(), timeout=GET_TIMEOUT_S) != pid
        for i in range(20):
            _check(ray.get(actor.step.remote(_action(i)), timeout=GET_TIMEOUT_S), _action(i), shape)
        out["works_after"] = True
    except Exception as exc:
        out["error"] = _error(exc)
        out["works_after"] = False
    finally:
        ray.kill(actor)
    out["survived"] = bool(out.get("works_after"))
    return out


def _compiled_steps(graphs: list, shape: tuple[int, ...], steps: int) -> None:
    for i in range(steps):
        a = _action(i)
        for graph in graphs:
            reply = ray.get(graph.execute(a), timeout=GET_TIMEOUT_S)
            for obs in reply if isinstance(reply, list) else [reply]:
                _check(obs, a, shape)
            del reply


def _multi_steps(graph, shape: tuple[int, ...], steps: int) -> None:
    for i in range(steps):
        acts = [_action(i + k) for k in range(CONCURRENT)]
        outs = ray.get(graph.execute(*acts), timeout=GET_TIMEOUT_S)
        for obs, a in zip(outs, acts, strict=True):
            _check(obs, a, shape)
        del outs


def crash_compiled(shape: tuple[int, ...], layout: str) -> dict:
    """Kill actor 0 between execute and get; follow the graph(s) until a good step after recompiling.

    ``layout``: ``single`` (one actor, one graph), ``multi`` (one MultiOutputNode graph over 4 actors) or
    ``per_actor`` (4 single-actor graphs; do the other 3 keep running?).
    """
    count = 1 if layout == "single" else CONCURRENT
    actors, pids = _make_actors(shape, count)
    buffer_bytes = _serialized_bytes(shape) + 4096
    graphs: list = []
    out: dict[str, Any] = {"layout": layout, "actors": count}
    try:
        if layout == "multi":
            graphs = [_compile(_multi_graph(actors), buffer_bytes)[0]]
            _multi_steps(graphs[0], shape, 20)
            victim_graph = graphs[0]
        else:
            graphs = [_compile(_single_graph(actor), buffer_bytes)[0] for actor in actors]
            _compiled_steps(graphs, shape, 20)
            victim_graph = graphs[0]

        def execute_victim():
            if layout == "multi":
                return victim_graph.execute(*[0.5] * CONCURRENT)
            return victim_graph.execute(0.5)

        ref = execute_victim()
        killed = time.perf_counter()
        os.kill(pids[0], signal.SIGKILL)
        deadline = killed + RECOVERY_DEADLINE_S
        timeline: dict[str, float] = {}
        out["timeline_s_after_kill"] = timeline

        def mark(event: str) -> None:
            timeline[event] = round(time.perf_counter() - killed, 3)

        try:
            ray.get(ref, timeout=GET_TIMEOUT_S)
            out["in_flight_step"] = "returned (it ran before the kill)"
            # the kill has not surfaced yet: the next step must see it
            ref = execute_victim()
            ray.get(ref, timeout=GET_TIMEOUT_S)
            out["next_step"] = "returned"
        except Exception as exc:
            out["first_error"] = _error(exc)
        mark("first_error")
        try:  # is the graph still usable after the error, without recompiling?
            ray.get(execute_victim(), timeout=GET_TIMEOUT_S)
            out["graph_usable_after_error"] = True
        except Exception as exc:
            out["graph_usable_after_error"] = False
            out["error_on_reuse"] = _error(exc)
        mark("reuse_tried")
        if layout == "per_actor":
            try:
                _compiled_steps(graphs[1:], shape, 20)
                out["other_graphs_unaffected"] = True
            except Exception as exc:
                out["other_graphs_unaffected"] = False
                out["other_graphs_error"] = _error(exc)
            mark("other_graphs_stepped")
        if layout == "multi":
            alive = []
            for actor, pid in zip(actors[1:], pids[1:], strict=True):
                try:
                    alive.append(ray.get(actor.pid.remote(), timeout=GET_TIMEOUT_S) == pid)
                except Exception:
                    alive.append(False)
            out["other_actors_alive_same_process"] = alive
        out["teardown_s"] = _teardown(victim_graph)
        mark("torn_down")
        new_pid, errors = _until(lambda: ray.get(actors[0].pid.remote(), timeout=GET_TIMEOUT_S), deadline)
        mark("actor_back")
        out["errors_while_restarting"] = _summarise_errors(errors)
        out["restarted_pid_differs"] = new_pid != pids[0]
        if layout == "multi":
            recompiled, out["recompile_s"] = _compile(_multi_graph(actors), buffer_bytes)
            graphs = [recompiled]
            _multi_steps(recompiled, shape, 1)
        else:
            recompiled, out["recompile_s"] = _compile(_single_graph(actors[0]), buffer_bytes)
            graphs[0] = recompiled
            _compiled_steps([recompiled], shape, 1)
        out["recompile_s"] = round(out["recompile_s"], 3)
        mark("first_good_step")
        out["recovery_s"] = timeline["first_good_step"]
        if layout == "multi":
            _multi_steps(recompiled, shape, 20)
        else:
            _compiled_steps(graphs, shape, 20)
        out["works_after"] = True
    except Exception as exc:
        out["error"] = _error(exc)
        out["works_after"] = False
    finally:
        for graph in graphs:
            _teardown(graph)
        for actor in actors:
            ray.kill(actor)
    out["survived"] = bool(out.get("works_after"))
    out["needs_recompile"] = out.get("graph_usable_after_error") is False
    return out


# ---------------------------------------------------------------- 5: verdict


IDLE_SPIN_THRESHOLD_CORES = 0.1  # idle CPU per actor above which we call it busy-polling (ordinary: ~0.01)
CRASH_TEST_OF = {"compiled": "compiled_single", "compiled_multi": "compiled_multi"}  # others: same name
SETUPS = (("sequential", 1, ["compiled"]), ("concurrent_4", CONCURRENT, ["compiled_multi", "compiled_per_actor"]))


def _saving_text(entry: dict) -> str:
    return f"{entry['saving_us']} us ({entry['saving_pct']}%)" if "saving_us" in entry else "not measured"


def verdict(calls: dict, crash: dict, zero_copy: dict) -> dict:
    """Compiled graph vs ordinary call from the measurements: per-call saving, crash survival, what to keep."""
    savings: dict[str, Any] = {}
    wins: dict[str, list[str]] = {}  # setup -> compiled layouts that are faster and survived the crash test
    idle_per_actor: dict[str, float | None] = {}
    for size, by_size in calls.items():
        for setup, count, layouts in SETUPS:
            block = by_size.get(setup, {})
            key = f"{size}_{setup}"
            if "error" in block or "ordinary" not in block:
                savings[key] = {"error": block.get("error", "not measured")}
                wins[key] = []
                continue
            base = block["ordinary"]
            wins[key] = []
            for layout in layouts:
                cg = block[layout]
                saving = base["us_per_call"] - cg["us_per_call"]
                survived = crash.get(CRASH_TEST_OF.get(layout, layout), {}).get("survived", False)
                savings[f"{key}_{layout}"] = {
                    "ordinary_us_per_call": base["us_per_call"],
                    "compiled_us_per_call": cg["us_per_call"],
                    "saving_us": round(saving, 1),
                    "saving_pct": round(100.0 * saving / base["us_per_call"], 1),
                    "median_latency_saving_us": round(base["latency_us_median"] - cg["latency_us_median"], 1),
                    "driver_cpu_saving_us": round(base["driver_cpu_us_per_call"] - cg["driver_cpu_us_per_call"], 1),
                    "survived_crash_test": survived,
                }
                if saving > 0 and survived:
                    wins[key].append(layout)
                fraction = block.get("idle_actor_cpu_fraction", {}).get(layout)
                idle_per_actor[f"{key}_{layout}"] = None if fraction is None else round(fraction / count, 4)
    compiled_wins_everywhere = bool(wins) and all(wins.values())
    # The call-cost rule above cannot see this: a compiled actor's channel read spins while it waits, so
    # between steps (while the learner runs the VLA and PPO) it takes a core from whatever shares its node.
    idle_values = [v for v in idle_per_actor.values() if v is not None]
    busy_polls = bool(idle_values) and max(idle_values) > IDLE_SPIN_THRESHOLD_CORES
    compiled_crashes = {k: v for k, v in crash.items() if k.startswith("compiled")}
    recompiles = any(v.get("needs_recompile") for v in compiled_crashes.values())
    # Compiled graphs are kept only if they are faster everywhere and cost nothing else: no core spent
    # spinning per idle simulator actor (the learner's core on a laptop, a CARLA server's on a node), and
    # crash recovery that stays the pool's restart-and-report (no graph teardown and recompile).
    keep = "compiled_graph" if compiled_wins_everywhere and not busy_polls and not recompiles else "ordinary_actor_call"
    keep_reasons = [
        reason
        for reason, applies in (
            ("not faster in every setup", not compiled_wins_everywhere),
            ("idle compiled actors busy-poll a core", busy_polls),
            ("a crash kills the graph: teardown and recompile", recompiles),
        )
        if applies
    ]
    zero = {
        f"{size}_{mode}": bool(z.get(mode, {}).get("in_object_store")) and not z.get(mode, {}).get("writeable", True)
        for size, z in zero_copy.items()
        for mode in ("ordinary", "compiled")
    }
    single = crash.get("compiled_single", {})
    idle_seq = {
        size: by_size.get("sequential", {}).get("idle_actor_cpu_fraction", {}) for size, by_size in calls.items()
    }
    summary = (
        "compiled graph lowers per-step cost by "
        f"{_saving_text(savings.get('tiny_sequential_compiled', {}))} at tiny obs and "
        f"{_saving_text(savings.get('paper_sequential_compiled', {}))} at paper obs (one actor, sequential); "
        f"with 4 actors in flight (one graph per actor) by "
        f"{_saving_text(savings.get('tiny_concurrent_4_compiled_per_actor', {}))} tiny and "
        f"{_saving_text(savings.get('paper_concurrent_4_compiled_per_actor', {}))} paper; "
        f"survives crash: {all(c.get('survived', False) for c in compiled_crashes.values())} "
        f"(needs teardown + recompile: {single.get('needs_recompile')}; recovery {single.get('recovery_s')} s "
        f"vs ordinary {crash.get('ordinary', {}).get('recovery_s')} s); idle actor CPU (cores, one actor, "
        f"compiled vs ordinary): "
        + ", ".join(f"{size} {v.get('compiled')} vs {v.get('ordinary')}" for size, v in idle_seq.items())
        + f"; keep: {keep}"
        + (f" ({'; '.join(keep_reasons)})" if keep == "ordinary_actor_call" else "")
    )
    return {
        "savings": savings,
        "faster_and_survived_layouts": wins,
        "compiled_wins_everywhere": compiled_wins_everywhere,
        "compiled_survives_crash": {k: v.get("survived", False) for k, v in compiled_crashes.items()},
        "compiled_needs_recompile_after_crash": {k: v.get("needs_recompile") for k, v in compiled_crashes.items()},
        "ordinary_survives_crash": crash.get("ordinary", {}).get("survived", False),
        "recovery_s": {k: v.get("recovery_s") for k, v in crash.items() if isinstance(v, dict) and "survived" in v},
        "idle_compiled_actor_cpu_cores_per_actor": idle_per_actor,
        "idle_actor_cpu_cores_sequential": idle_seq,
        "compiled_actors_busy_poll_while_idle": busy_polls,
        "zero_copy_read_only_from_object_store": zero,
        "keep": keep,
        "compiled_not_kept_because": keep_reasons if keep == "ordinary_actor_call" else [],
        "summary": summary,
    }


# ---------------------------------------------------------------- main


def _alarm(signum, frame):
    raise TimeoutError("ray_channels: the whole run passed --deadline-s")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000, help="calls per mode and setup (split over blocks)")
    parser.add_argument("--blocks", type=int, default=4, help="alternating ordinary / compiled blocks")
    parser.add_argument("--warmup", type=int, default=30, help="untimed calls per mode first")
    parser.add_argument("--zero-copy-calls", type=int, default=100)
    parser.add_argument("--sizes", nargs="+", default=list(OBS_SHAPES), choices=list(OBS_SHAPES))
    parser.add_argument("--deadline-s", type=int, default=900, help="the whole run gives up (and reports) after this")
    parser.add_argument("--quick", action="store_true", help="100 calls in 2 blocks: a smoke run")
    args = parser.parse_args(argv)
    calls, blocks, warmup, zc_calls = (
        (100, 2, 5, 10) if args.quick else (args.calls, args.blocks, args.warmup, args.zero_copy_calls)
    )
    result: dict[str, Any] = {
        "benchmark": NAME,
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "calls_per_mode": calls,
            "blocks": blocks,
            "warmup": warmup,
            "concurrent_actors": CONCURRENT,
            "obs_shapes": {size: list(OBS_SHAPES[size]) for size in args.sizes},
            "actor_options": ACTOR_OPTIONS,
            "ray_init": {"num_cpus": 2},
            "cgraph_context": {},
            "buffer": "experimental_compile(_buffer_size_bytes=reply_bytes + 4096); "
            "compiled_default_buffer runs the paper reply at the default size (resized on the first write)",
        },
        "calls": {},
        "zero_copy": {},
        "crash": {},
    }
    started = time.perf_counter()
    with json_stdout():
        signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(args.deadline_s)
        ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
        try:
            context = DAGContext.get_current()
            result["setup"]["cgraph_context"] = {
                "buffer_size_bytes": context.buffer_size_bytes,
                "max_inflight_executions": context.max_inflight_executions,
                "get_timeout_s": context.get_timeout,
                "submit_timeout_s": context.submit_timeout,
                "read_iteration_timeout_s": context.read_iteration_timeout,
            }
            for size in args.sizes:
                result["calls"][size] = measure_calls(size, OBS_SHAPES[size], calls, blocks, warmup)
            for size in args.sizes:
                progress(NAME, f"{size}: zero-copy probes")
                result["zero_copy"][size] = measure_zero_copy(OBS_SHAPES[size], zc_calls)
            crash_shape = OBS_SHAPES["paper" if "paper" in args.sizes else args.sizes[0]]
            result["crash"]["obs_shape"] = list(crash_shape)
            progress(NAME, "crash: ordinary call")
            result["crash"]["ordinary"] = crash_ordinary(crash_shape)
            for layout in ("single", "multi", "per_actor"):
                progress(NAME, f"crash: compiled graph, {layout}")
                result["crash"][f"compiled_{layout}"] = crash_compiled(crash_shape, layout)
            crash = {k: v for k, v in result["crash"].items() if isinstance(v, dict)}
            result["verdict"] = verdict(result["calls"], crash, result["zero_copy"])
        except Exception as exc:  # a partial result with the reason beats no JSON at all
            result["error"] = _error(exc)
            progress(NAME, f"failed: {type(exc).__name__}: {exc}")
        finally:
            signal.alarm(0)
            ray.shutdown()
        result["wall_s"] = round(time.perf_counter() - started, 1)
        result["load_average_1m_end"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
        emit(result)
    return result


if __name__ == "__main__":
    main()
