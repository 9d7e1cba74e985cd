"""ray_channels 3: how an observation arrives (zero-copy from the object store, or a private copy)."""

from __future__ import annotations

import os
import pickle
import time
from typing import Any

import numpy as np
import ray
from _channel_actor import (
    GET_TIMEOUT_S,
    HOLD_PROBE_TIMEOUT_S,
    _action,
    _check,
    _compile,
    _error,
    _make_actors,
    _serialized_bytes,
    _single_graph,
    _teardown,
)
from ray.dag.context import DAGContext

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
