"""ray_channels 4: a simulator actor SIGKILLed mid-step, under ordinary calls and under compiled graphs."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from typing import Any

import ray
from _channel_actor import (
    CONCURRENT,
    GET_TIMEOUT_S,
    RECOVERY_DEADLINE_S,
    _action,
    _check,
    _compile,
    _error,
    _make_actors,
    _multi_graph,
    _serialized_bytes,
    _single_graph,
    _teardown,
)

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
