"""What MLflow's system metrics cost a stage (``tracking.system_metrics_interval_s``, issue #26 item 6).

Two measurements, both against a sqlite tracking store in a temporary folder:

* ``per_sample_ms``: one sampling cycle of ``SystemMetricsMonitor`` as its thread runs it (read every
  monitor, then ``get_run`` to see whether the run still runs), timed over ``--samples`` cycles; its share
  of one core at the default 10 s interval is ``per_sample_ms / 10 s``;
* ``workload``: a fixed CPU-bound torch loop (the shape of a learner's step) timed with no monitor and
  with one sampling every ``--interval`` seconds, in alternating rounds, so the slowdown includes the GIL
  the monitor's thread takes from the main thread.

    python benchmarks/system_metrics_cost.py [--rounds 3] [--seconds 20] [--interval 10] [--samples 50]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from clear.benchmarking import emit
from clear.runs.system_metrics import system_metrics
from clear.runs.tracking import Tracker, TrackingConfig


def workload(seconds: float) -> tuple[int, float]:
    """(iterations, wall seconds) of matmul steps for about ``seconds``: the iteration count is fixed
    by a first calibration run, so every round does the same work."""
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    started, n = time.perf_counter(), 0
    while time.perf_counter() - started < seconds:
        (a @ b).sum().item()
        n += 1
    return n, time.perf_counter() - started


def timed(iterations: int) -> float:
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    started = time.perf_counter()
    for _ in range(iterations):
        (a @ b).sum().item()
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--interval", type=float, default=10.0)
    parser.add_argument("--samples", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        tracking = TrackingConfig(tracking_uri=f"sqlite:///{Path(folder) / 'mlflow.db'}", artifact_root=folder)
        tracker = Tracker(tracking)
        tracker.start("system-metrics-cost", {}, {})

        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        monitor = SystemMetricsMonitor(tracker.active_run_id, tracking_uri=tracker.uri)
        client = tracker.client
        started = time.perf_counter()
        for _ in range(args.samples):
            monitor.collect_metrics()
            client.get_run(tracker.active_run_id)
        per_sample_s = (time.perf_counter() - started) / args.samples

        iterations, _ = workload(args.seconds)
        plain, monitored = [], []
        for _ in range(args.rounds):
            plain.append(timed(iterations))
            with system_metrics(tracker, args.interval):
                monitored.append(timed(iterations))
        logged = len(client.get_metric_history(tracker.active_run_id, "system/cpu_utilization_percentage"))
        tracker.end()
    emit(
        {
            "benchmark": "system_metrics_cost",
            "per_sample_ms": 1000.0 * per_sample_s,
            "share_of_one_core_at_10s": per_sample_s / 10.0,
            "share_of_one_core_at_interval": per_sample_s / args.interval,
            "interval_s": args.interval,
            "workload_iterations": iterations,
            "plain_s": plain,
            "monitored_s": monitored,
            "slowdown": min(monitored) / min(plain) - 1.0,
            "samples_logged": logged,
        }
    )


if __name__ == "__main__":
    main()
