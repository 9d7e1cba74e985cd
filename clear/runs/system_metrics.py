"""MLflow's own system metrics on a stage's run while the stage works (issue #26 item 6).

``SystemMetricsMonitor`` (MLflow's, not ours) samples CPU, memory, disk and network (and GPU where
``pynvml`` sees one) every ``tracking.system_metrics_interval_s`` seconds in a thread of the driver and
logs them as ``system/...`` metrics, which the UI charts in the run's System metrics tab. The readings
are the node's, so on one machine they cover the Ray workers too; on a cluster they are the driver's
node. A resumed run carries on from its last step. A reused stage does no work and logs none.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from clear.runs.tracking import Tracker

_log = logging.getLogger(__name__)
FINISH_TIMEOUT_S = 30.0


@contextmanager
def system_metrics(tracker: Tracker, interval_s: float) -> Iterator[None]:
    """Log MLflow's system metrics on ``tracker``'s run every ``interval_s`` seconds (0: not at all)."""
    if interval_s <= 0:
        yield
        return
    from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

    # Its start and stop lines are INFO on MLflow's console handler: the main job's console stays quiet.
    logging.getLogger("mlflow.system_metrics").setLevel(logging.WARNING)
    monitor = SystemMetricsMonitor(
        tracker.active_run_id, sampling_interval=interval_s, resume_logging=True, tracking_uri=tracker.uri
    )
    monitor.start()
    try:
        yield
    finally:
        # finish() wakes the thread, joins it and flushes; against a tracking server that stopped answering
        # that join could wait out MLflow's HTTP retries, so the stage waits FINISH_TIMEOUT_S at most.
        closer = threading.Thread(target=monitor.finish, daemon=True, name="system-metrics-finish")
        closer.start()
        closer.join(FINISH_TIMEOUT_S)
        if closer.is_alive():
            _log.warning("system metrics: the tracking store took no last sample in %.0f s", FINISH_TIMEOUT_S)
