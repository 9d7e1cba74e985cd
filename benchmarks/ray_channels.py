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

The measurements are ``_channel_calls`` (1 + 2), ``_channel_zero_copy`` (3) and ``_channel_crash`` (4), on the
actor and helpers of ``_channel_actor``; the verdict (5) and the command line are here.
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import ray  # noqa: E402
from _channel_actor import ACTOR_OPTIONS, CONCURRENT, NAME, OBS_SHAPES, _error  # noqa: E402
from _channel_calls import measure_calls  # noqa: E402
from _channel_crash import crash_compiled, crash_ordinary  # noqa: E402
from _channel_zero_copy import measure_zero_copy  # noqa: E402
from ray.dag.context import DAGContext  # noqa: E402

from clear.benchmarking import emit, json_stdout, machine_info, progress  # noqa: E402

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
