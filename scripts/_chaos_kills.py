"""chaos_finetune's fault injection: the thread that SIGKILLs simulator actors (and one learner) at random
while the finetune runs, and the record of each kill.
"""

from __future__ import annotations

import os
import random
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clear.benchmarking import progress

NAME = "chaos_finetune"
# The state API names an actor by the class ray.remote wrapped: SimulatorActor = ray.remote(SimulatorHost).
SIM_CLASS = "SimulatorHost"
LEARNER_CLASS = "RayTrainWorker"  # Ray Train's worker actor: one per learner


@dataclass
class Kill:
    kind: str  # "sim" | "learner"
    unix_s: float  # time.time() of the SIGKILL (MLflow timestamps use the same clock)
    since_window_s: float  # seconds after the chaos window opened
    pid: int
    actor_id: str
    planned_s: float  # the seeded moment; the kill waits past it for an eligible target
    verdict: str = ""  # sim kills: "counted" or why uncertain (filled in by classify_kills)


class Chaos(threading.Thread):
    """Kills simulator actors and one learner at seeded moments (see the module docstring)."""

    def __init__(
        self, api: str, seed: int, sim_kills: int, window_s: float, runs_root: Path, settle_s: float, poll_s: float
    ):
        super().__init__(name="chaos", daemon=True)
        # This Ray's dashboard URL: without it the state API refuses to pick when another Ray runs here.
        self.api = api
        self.rng = random.Random(seed)
        # Sim kills at least min_gap apart (planned and done), so that the pool has recovered from one kill
        # and trained a little before the next: kills in a burst keep every actor restarting (a restart
        # takes seconds under load) and no update finishes.
        self.min_gap = max(window_s / (2 * sim_kills), 1.0)
        moments = sorted(self.rng.uniform(1.0, window_s) for _ in range(sim_kills))
        for i in range(1, len(moments)):
            moments[i] = max(moments[i], moments[i - 1] + self.min_gap)
        self.plan = [(m, "sim") for m in moments] + [(self.rng.uniform(0.3, 0.6) * window_s, "learner")]
        self.plan.sort()
        self.runs_root, self.settle_s, self.poll_s = runs_root, settle_s, poll_s
        self.stop = threading.Event()
        self.kills: list[Kill] = []
        self.opened: float | None = None  # time.time() when the first simulator actor was seen alive
        self.first_seen: dict[tuple[str, int], float] = {}  # (actor id, pid) -> when this incarnation was seen
        # A SIGKILLed process lingers (a zombie until reaped, still ALIVE in the state API for a moment):
        # os.kill on it succeeds without killing anything, so a pid is a target once.
        self.killed_pids: set[int] = set()
        self.new_learner_seen_s: float | None = None  # a worker other than the killed one, after the kill
        self.errors: list[str] = []

    # -- state API ------------------------------------------------------------------------------------
    def alive(self, class_name: str) -> list[Any]:
        from ray.util.state import list_actors

        try:
            actors = list_actors(self.api, filters=[("class_name", "=", class_name), ("state", "=", "ALIVE")])
        except Exception as error:  # noqa: BLE001 - the dashboard is busy or restarting: ask again
            self.errors.append(f"list_actors: {error!r}"[:300])
            return []
        now = time.time()
        for actor in actors:
            self.first_seen.setdefault((actor.actor_id, actor.pid), now)
        return [a for a in actors if a.pid]

    def wait_until(self, moment: float) -> None:
        while not self.stop.is_set() and time.time() < moment:
            self.alive(SIM_CLASS)  # keeps first_seen current: restarted actors get their settle time
            self.watch_learner()
            self.stop.wait(min(self.poll_s, max(0.0, moment - time.time())))

    # -- kills ----------------------------------------------------------------------------------------
    def run(self) -> None:
        try:
            while not self.stop.is_set() and not self.alive(SIM_CLASS):
                self.stop.wait(self.poll_s)
            self.opened = time.time()
            progress(NAME, f"chaos window opens; plan (s): {[(round(m, 1), k) for m, k in self.plan]}")
            for moment, kind in self.plan:
                self.wait_until(self.opened + moment)
                if self.stop.is_set():
                    return
                (self.kill_simulator if kind == "sim" else self.kill_learner)(moment)
            while self.new_learner_seen_s is None and not self.stop.is_set():
                self.watch_learner()
                self.stop.wait(self.poll_s)
        except Exception:  # noqa: BLE001 - reported in the JSON, never a silent dead thread
            self.errors.append(traceback.format_exc())

    def kill_simulator(self, planned: float) -> None:
        learner_killed = max((k.unix_s for k in self.kills if k.kind == "learner"), default=0.0)
        last = max((k.unix_s for k in self.kills if k.kind == "sim"), default=0.0)
        self.wait_until(last + self.min_gap)
        while not self.stop.is_set():
            now = time.time()
            eligible = [
                actor
                for actor in self.alive(SIM_CLASS)
                # Up for settle_s (the pool has reset a restarted actor), not killed already, and not one of
                # the dead learner's actors, which die with their owner.
                if self.settle_s <= now - self.first_seen[actor.actor_id, actor.pid]
                and self.first_seen[actor.actor_id, actor.pid] > learner_killed
                and actor.pid not in self.killed_pids
            ]
            if eligible:
                target = self.rng.choice(sorted(eligible, key=lambda a: a.actor_id))
                if self.sigkill("sim", target, planned):
                    return
            self.stop.wait(self.poll_s)

    def kill_learner(self, planned: float) -> None:
        # Only once a checkpoint exists, so that the restart resumes rather than starts over.
        pattern = "finetune/*/ray_train/*/checkpoint_*"
        while not self.stop.is_set():
            if any(p.is_dir() for p in self.runs_root.glob(pattern)):
                workers = self.alive(LEARNER_CLASS)
                if workers and self.sigkill("learner", workers[0], planned):
                    return
            self.stop.wait(self.poll_s)

    def watch_learner(self) -> None:
        """Note when a worker other than the killed one is up (Ray Train restarted the group)."""
        killed = [k for k in self.kills if k.kind == "learner"]
        if not killed or self.new_learner_seen_s is not None:
            return
        if any(w.actor_id != killed[0].actor_id for w in self.alive(LEARNER_CLASS)):
            self.new_learner_seen_s = time.time()

    def sigkill(self, kind: str, actor: Any, planned: float) -> bool:
        if actor.pid in self.killed_pids:
            return False
        try:
            os.kill(actor.pid, signal.SIGKILL)  # the actor runs on this machine (embedded node)
        except ProcessLookupError:  # it died or restarted since the state API looked
            return False
        self.killed_pids.add(actor.pid)
        now = time.time()
        assert self.opened is not None
        kill = Kill(kind, now, now - self.opened, actor.pid, actor.actor_id, planned)
        self.kills.append(kill)
        progress(NAME, f"killed {kind} pid {actor.pid} at {kill.since_window_s:.1f} s (planned {planned:.1f} s)")
        return True
