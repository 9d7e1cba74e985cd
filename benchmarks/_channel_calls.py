"""ray_channels 1 + 2: the per-step call cost, ordinary Ray calls vs compiled graphs, and the channel buffer."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import ray
from _channel_actor import (
    CONCURRENT,
    GET_TIMEOUT_S,
    NAME,
    CpuMeter,
    Series,
    _action,
    _check,
    _compile,
    _error,
    _idle_cpu_fraction,
    _make_actors,
    _multi_graph,
    _serialized_bytes,
    _single_graph,
    _teardown,
)
from ray.dag.context import DAGContext

from clear.benchmarking import progress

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
