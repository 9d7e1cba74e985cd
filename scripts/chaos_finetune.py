"""Chaos run of the finetune stage: simulator actors and a learner SIGKILLed at random moments.

One real finetune stage run (``run_stage(FinetuneRecipe(config))``: Ray Train learner, Ray simulator pool,
sqlite MLflow, tiny random VLA) on an embedded Ray node. A chaos thread SIGKILLs ``--sim-kills``
simulator actor processes and, once, the Ray Train worker (the learner), at seeded random moments of a
``--window`` seconds long window that opens when the first simulator actor is up. At the end it reads
the MLflow run and the Ray Train checkpoints back and prints ONE JSON object: the kills (with
timestamps), the MLflow run status, the final counters, the checks, and ``ok``. Exit code 1 when a
check fails, 3 when the run hangs past ``--timeout`` (every thread's stack goes to stderr, then the JSON).

What "exact accounting" means here, with a learner restart in the run:

* Every update's counters hold ``env_steps = samples + dropped_steps``: an env step is either trained
  on or dropped because its episode was lost to a killed simulator. Checked on the final metrics and on
  every update's increments in MLflow's history. With one learner (no straggler preemption) every
  rollout is ``ppo.total_batch`` env steps, so ``env_steps == ppo.total_batch x update`` too.
* A killed learner restarts from its latest checkpoint and the counters restore with it. The updates
  it had done after that checkpoint are thrown away and redone: their env steps happened in the
  simulators but are counted once, by the redo, as their MLflow metrics are logged once (metrics reach
  MLflow only with the checkpoint that covers them). So ``env_steps`` counts the env steps of the
  updates the final policy was trained through, not every step the simulators took. The checks: MLflow
  holds updates 1..N exactly once each, and the final checkpoint's Adam step count equals the sum of
  the logged updates' ``ppo/minibatch_steps`` (the optimizer was restored, not restarted or stepped
  twice for an update).
* No trajectory spliced: a killed simulator loses its envs' episodes in flight; the sampler drops every
  step of such an episode from that rollout, the lost row included. So ``dropped_steps >=
  lost_episodes``; a kept lost row would be a transition of a dead episode spliced onto a new one.
* Lost episodes: a kill counts for sure when it falls between the start of a counted update's rollout
  and the start of the next counted update's rollout of the same learner process (the loss then lands
  in one of those two updates). Other kills are "uncertain": during a pool (re)start or reset (no
  episode in flight yet), in the last update (the loss may never be noticed), or after the checkpoint
  a killed learner restored (that loss is rolled back with the counters). Checked:
  ``sure kills <= lost_episodes <= envs_per_actor x sim kills`` (a kill loses its actor's envs' episodes).
* The learner restart: a new Ray Train worker appears after the kill; the first update logged after it
  follows the restored checkpoint's update (counters continue) and its ``elapsed_seconds`` started
  again (a new process ran it).

The run uses 3 simulator actors x 2 envs on 2 CPUs (0.25 CPU reserved per actor, 1 for the learner),
``checkpoint_every=2``, ``max_failures=1`` (exactly the one learner kill: any other learner failure
fails the run) and ``simulators.max_restarts=20``. Extra ``key=value`` arguments override the finetune
config (e.g. ``collection.mode=completion``). Measured once (seed 0, sync collection): the stage took
210 s, the machine shared with other jobs (load average up to 43); Ray Train needed 22 s to bring a new
learner up. Sim kills before a learner kill are mostly rolled back with the counters, so where the
learner kill falls decides how many sim kills the final counters can show.

    SDL_VIDEODRIVER=dummy .venv/bin/python scripts/chaos_finetune.py [--seed 0] [--sim-kills 10]
        [--window 45] [--out DIR] [key=value ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere: the repo's clear and pipelines packages
    sys.path.insert(0, str(ROOT))

from clear.benchmarking import bench_environment  # noqa: E402

bench_environment()  # before anything imports ray or pygame

import argparse  # noqa: E402
import faulthandler  # noqa: E402
import os  # noqa: E402
import random  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from typing import Any  # noqa: E402

from clear.benchmarking import emit, json_stdout, progress  # noqa: E402

NAME = "chaos_finetune"
# The state API names an actor by the class ray.remote wrapped: SimulatorActor = ray.remote(SimulatorHost).
SIM_CLASS = "SimulatorHost"
LEARNER_CLASS = "RayTrainWorker"  # Ray Train's worker actor: one per learner
HISTORY_KEYS = (
    "update",
    "samples",
    "env_steps",
    "dropped_steps",
    "lost_episodes",
    "rollout_seconds",
    "update_seconds",
    "elapsed_seconds",
    "ppo/minibatch_steps",
)
FINAL_KEYS = ("samples", "env_steps", "dropped_steps", "lost_episodes", "update")


def base_overrides(root: Path, vla: Path) -> dict[str, Any]:
    """The chaos run's finetune settings (command-line ``key=value`` pairs override them)."""
    return {
        "pretrain_checkpoint": vla,
        "runs_root": root / "runs",
        "tracking.tracking_uri": f"sqlite:///{root / 'mlflow.db'}",
        "tracking.artifact_root": root / "art",
        "total_samples": 5760,  # 30 updates: long enough that the kills fall inside the run
        "ppo.total_batch": 192,  # 6 envs x T=32
        "ppo.minibatch": 64,
        "ppo.epochs": 2,
        "policy.hidden": 32,
        "simulators.num_actors": 3,
        "simulators.envs_per_actor": 2,
        "simulators.groups_per_actor": 2,
        "simulators.num_cpus_per_actor": 0.25,  # 3 actors + the learner's 1 CPU fit the 2-CPU node
        "simulators.max_restarts": 20,  # more than all the kills: restarts never run out
        "simulators.step_timeout_s": 60,
        "simulators.restart_timeout_s": 120,
        "max_failures": 1,  # the one learner kill; any other learner failure fails the run
        "checkpoint_every": 2,  # a learner restart resumes, and may redo one update
    }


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


# -- reading the run back -----------------------------------------------------------------------------------
def update_rows(client: Any, run_id: str) -> tuple[list[dict[str, float]], dict[str, int]]:
    """Per logged update (by step, the sample counter): the history keys, and each key's point count."""
    rows: dict[int, dict[str, float]] = {}
    counts: dict[str, int] = {}
    for key in HISTORY_KEYS:
        history = client.get_metric_history(run_id, key)
        counts[key] = len(history)
        for point in history:
            row = rows.setdefault(int(point.step), {"step": int(point.step), "logged_unix_s": float("nan")})
            row[key] = float(point.value)
            if key == "update":
                row["logged_unix_s"] = point.timestamp / 1000.0  # MetricBuffer.add: the update's end
    ordered = [rows[s] for s in sorted(rows)]
    for row in ordered:  # the update's rollout began before its PPO update and rollout (a lower bound)
        spent = row.get("update_seconds", float("nan")) + row.get("rollout_seconds", float("nan"))
        row["rollout_start_unix_s"] = row["logged_unix_s"] - spent
    return ordered, counts


def classify_kills(kills: list[Kill], rows: list[dict[str, float]], learner_kill: float | None, margin: float) -> None:
    """Set each sim kill's verdict: "counted" when its loss surely lands in a counted update."""
    incarnations = [
        [r for r in rows if learner_kill is None or r["logged_unix_s"] < learner_kill],
        [r for r in rows if learner_kill is not None and r["logged_unix_s"] >= learner_kill],
    ]
    windows = [
        (inc[0]["rollout_start_unix_s"] + margin, inc[-1]["rollout_start_unix_s"]) for inc in incarnations if inc
    ]
    for kill in kills:
        if kill.kind != "sim":
            continue
        if any(start <= kill.unix_s < end for start, end in windows):
            kill.verdict = "counted"
        elif learner_kill is not None and kill.unix_s < learner_kill and incarnations[0]:
            if kill.unix_s >= incarnations[0][-1]["rollout_start_unix_s"]:
                kill.verdict = "uncertain: after the start of the restored checkpoint's update (rolled back?)"
            else:
                kill.verdict = "uncertain: before or at the first rollout's start (pool start or reset)"
        elif rows and kill.unix_s >= rows[-1]["rollout_start_unix_s"]:
            kill.verdict = "uncertain: in the last update (the loss may never be noticed)"
        else:
            kill.verdict = "uncertain: before or at the restarted learner's first rollout (pool start or reset)"


def checkpoints(root: Path) -> list[dict[str, Any]]:
    """Every Ray Train checkpoint of the run: its counters, Adam step count and write time."""
    import torch

    from pipelines.finetune import TRAIN_STATE_FILE

    found = []
    # Each once: runs/finetune/latest links to the identity folder the glob also finds.
    paths = {p.resolve() for p in root.glob(f"runs/finetune/*/ray_train/*/checkpoint_*/{TRAIN_STATE_FILE}")}
    for path in sorted(paths):
        state = torch.load(path, map_location="cpu", weights_only=True)
        adam = state["optimizer"]["state"]
        found.append(
            {
                "dir": path.parent.name,
                "written_unix_s": path.stat().st_mtime,
                "counters": {k: int(v) for k, v in state["counters"].items()},
                "adam_steps": int(adam[0]["step"]) if adam else 0,
            }
        )
    return sorted(found, key=lambda c: c["counters"]["update"])


def git_state() -> dict[str, Any]:
    """The commit and the uncommitted platform files this run used (the tree is edited concurrently)."""

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {
        "commit": git("rev-parse", "HEAD"),
        "modified": git("status", "--porcelain", "clear", "pipelines").split("\n"),
    }


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


# -- the run ---------------------------------------------------------------------------------------------------
def chaos_run(args: argparse.Namespace, root: Path, result: dict[str, Any]) -> None:
    import ray
    from mlflow.tracking import MlflowClient

    from clear.config import load_config
    from clear.models.synthetic import save_tiny_random_vla
    from clear.runs.recipe import run_stage
    from pipelines.finetune import DEFAULT_CONFIG, FinetuneConfig, FinetuneRecipe

    vla = save_tiny_random_vla(root / "vla.pt", texts=("Follow the lane. Target speed 20 m/s.",))
    settings = [f"{k}={v}" for k, v in base_overrides(root, vla).items()] + list(args.overrides)
    config = load_config(FinetuneConfig, DEFAULT_CONFIG, settings)
    sims = config.simulators
    result["setup"].update(
        {
            "overrides": list(args.overrides),
            "total_samples": config.total_samples,
            "num_learners": config.num_learners,
            "simulator_actors": sims.num_actors,
            "envs_per_actor": sims.envs_per_actor,
            "total_batch": config.ppo.total_batch,
            "checkpoint_every": config.checkpoint_every,
            "max_failures": config.max_failures,
            "max_restarts": sims.max_restarts,
            "collection": asdict(config.collection) if hasattr(config, "collection") else None,
        }
    )
    # Started here, not by the stage: the chaos thread needs the state API for the whole run, and the
    # stage keeps a connection it did not make (it shuts down only a Ray it started).
    context = ray.init(
        address="local",
        num_cpus=2,
        resources={
            config.cluster.simulator_resource: sims.num_actors * sims.simulator_resource_per_actor,
            config.cluster.learner_resource: config.num_learners,
        },
        include_dashboard=True,  # the state API (list_actors) and Ray Train's controller need it
        dashboard_host="127.0.0.1",
        dashboard_port=free_port(),  # 8265 may belong to another Ray on this machine
        namespace=config.cluster.namespace,
    )
    chaos = Chaos(
        f"http://{context.dashboard_url}", args.seed, args.sim_kills, args.window, root / "runs", args.settle, args.poll
    )
    result["_chaos"] = chaos  # the watchdog reports what happened so far
    chaos.start()
    started = time.time()
    metrics: dict[str, float] = {}
    recipe = FinetuneRecipe(config)
    finished = None
    try:
        finished = run_stage(recipe)
        final = finished.outputs["checkpoint"]
        metrics = recipe.last_report or finished.metrics  # Ray Train's last report (MLflow's if reused)
    except Exception:  # noqa: BLE001 - the failure is the finding: report it with the MLflow state
        result["error"] = traceback.format_exc()
        final = None
    finally:
        chaos.stop.set()
        chaos.join(timeout=30)
    result["stage_wall_s"] = round(time.time() - started, 1)

    client = MlflowClient(tracking_uri=config.tracking.tracking_uri)
    if finished is not None:
        run_id = recipe.tracker.run_id
    else:  # the stage raised before it finished: this store holds only its run
        experiment = client.get_experiment_by_name(config.tracking.experiment)
        runs = client.search_runs([experiment.experiment_id]) if experiment is not None else []
        run_id = runs[0].info.run_id if runs else None
    result["chaos"] = finish_report(chaos, client, run_id, root, config, metrics, final, args.margin)
    del result["_chaos"]
    result.update(result["chaos"].pop("summary"))


def finish_report(
    chaos: Chaos,
    client: Any,
    run_id: str | None,
    root: Path,
    config: Any,
    ray_train_metrics: dict,
    final: Path | None,
    margin: float,
) -> dict[str, Any]:
    sim = [k for k in chaos.kills if k.kind == "sim"]
    learner = [k for k in chaos.kills if k.kind == "learner"]
    learner_kill = learner[0].unix_s if learner else None
    report: dict[str, Any] = {"window_opened_unix_s": chaos.opened, "thread_errors": chaos.errors[-5:]}
    if run_id is None:
        report["summary"] = {"mlflow": None, "checks": {"mlflow_run_exists": False}, "ok": False}
        return report
    run = client.get_run(run_id)
    rows, counts = update_rows(client, run_id)
    classify_kills(chaos.kills, rows, learner_kill, margin)
    final_metrics = {k: run.data.metrics.get(k) for k in FINAL_KEYS}
    samples, env, dropped, lost, update = (final_metrics[k] or 0.0 for k in FINAL_KEYS)
    counted = sum(k.verdict == "counted" for k in sim)

    checks: dict[str, bool] = {
        "sim_kills_done": len(sim) == len(chaos.plan) - 1,
        "learner_killed_once": len(learner) == 1,
        "mlflow_run_finished": run.info.status == "FINISHED",
        "samples_reached_budget": samples >= config.total_samples,
        "env_steps_eq_samples_plus_dropped": env == samples + dropped,
    }
    # MLflow holds updates 1..N once each, in sample-counter order, every key at every update.
    updates = [int(r.get("update", -1)) for r in rows]
    checks["updates_logged_once_each"] = (
        bool(rows) and updates == list(range(1, len(rows) + 1)) and all(n == len(rows) for n in counts.values())
    )
    previous = dict.fromkeys(("samples", "env_steps", "dropped_steps"), 0.0)
    per_update_exact, batch_sized = True, True
    for row in rows:
        delta = {k: row.get(k, 0.0) - previous[k] for k in previous}
        per_update_exact &= delta["env_steps"] == delta["samples"] + delta["dropped_steps"]
        batch_sized &= delta["env_steps"] == config.ppo.total_batch
        previous = {k: row.get(k, 0.0) for k in previous}
    checks["every_update_env_steps_eq_samples_plus_dropped"] = per_update_exact
    if config.num_learners == 1:  # one learner is never preempted: every rollout is one total batch
        checks["every_update_env_steps_eq_total_batch"] = batch_sized
        checks["env_steps_eq_total_batch_x_updates"] = env == config.ppo.total_batch * update
    checks["no_splice_dropped_ge_lost"] = dropped >= lost
    checks["lost_episodes_ge_counted_sim_kills"] = lost >= counted
    checks["lost_episodes_le_envs_of_killed_actors"] = lost <= config.simulators.envs_per_actor * len(sim)

    saved = checkpoints(root)
    last = saved[-1] if saved else None
    minibatch_steps = sum(r.get("ppo/minibatch_steps", 0.0) for r in rows)
    checks["optimizer_restored_adam_steps_eq_logged"] = last is not None and last["adam_steps"] == minibatch_steps
    checks["final_checkpoint_counters_eq_mlflow"] = last is not None and all(
        last["counters"].get(k) == final_metrics[k] for k in FINAL_KEYS
    )
    exported = None
    if final is not None:  # the stage's output policy carries the counters it was trained through
        from clear.models.policy_checkpoint import load_policy_checkpoint

        exported = int(load_policy_checkpoint(final)[1]["extra"]["samples"])
    checks["finetuned_pt_samples_eq_mlflow"] = exported == samples

    restart: dict[str, Any] = {"learner_killed": bool(learner)}
    if learner_kill is not None:
        before = [r for r in rows if r["logged_unix_s"] < learner_kill]
        after = [r for r in rows if r["logged_unix_s"] >= learner_kill]
        restored = before[-1] if before else None
        restored_ckpt = [c for c in saved if restored and c["counters"]["update"] == int(restored["update"])]
        restart.update(
            {
                "new_worker_seen_after_kill_s": (
                    round(chaos.new_learner_seen_s - learner_kill, 1) if chaos.new_learner_seen_s else None
                ),
                "restored_update": int(restored["update"]) if restored else None,
                "restored_checkpoint": restored_ckpt[0]["dir"] if restored_ckpt else None,
                "first_update_after_restart": int(after[0]["update"]) if after else None,
                # Training time since the restored checkpoint's update ended: thrown away and redone.
                "seconds_redone": round(learner_kill - restored["logged_unix_s"], 1) if restored else None,
                "elapsed_seconds_before_after": (
                    [round(restored["elapsed_seconds"], 1), round(after[0]["elapsed_seconds"], 1)]
                    if restored and after
                    else None
                ),
            }
        )
        restart["resumed_from_checkpoint"] = bool(
            chaos.new_learner_seen_s
            and restored
            and after
            and restored_ckpt
            and restored_ckpt[0]["written_unix_s"] < learner_kill
            and int(after[0]["update"]) == int(restored["update"]) + 1
            and after[0]["elapsed_seconds"] < restored["elapsed_seconds"]  # a new process ran it
        )
    checks["learner_restarted_from_checkpoint"] = bool(restart.get("resumed_from_checkpoint"))

    report.update(
        {
            "ray_train_last_report": {k: ray_train_metrics.get(k) for k in FINAL_KEYS},
            "checkpoints": [{"dir": c["dir"], **c["counters"], "adam_steps": c["adam_steps"]} for c in saved],
            "logged_minibatch_steps": minibatch_steps,
            "updates": [
                {k: round(r.get(k, float("nan")), 2) for k in ("update", "env_steps", "dropped_steps", "lost_episodes")}
                | {"logged_s": round(r["logged_unix_s"] - (chaos.opened or 0.0), 1)}
                for r in rows
            ],
        }
    )
    report["summary"] = {
        "kills": {
            "sim": [asdict(k) for k in sim],
            "learner": [asdict(k) for k in learner],
            "sim_count": len(sim),
            "learner_count": len(learner),
            "sim_counted_for_sure": counted,
        },
        "mlflow": {"run_id": run_id, "status": run.info.status, "final_metrics": final_metrics},
        "accounting": {
            "env_steps": env,
            "samples_plus_dropped": samples + dropped,
            "lost_episodes": lost,
            "lost_bounds": [counted, config.simulators.envs_per_actor * len(sim)],
        },
        "learner_restart": restart,
        "checks": checks,
        "ok": all(checks.values()),
    }
    return report


def start_watchdog(timeout_s: float, result: dict[str, Any]) -> threading.Timer:
    """A hang is a finding too: dump every thread's stack to stderr, emit what is known, exit 3."""

    def fire() -> None:
        faulthandler.dump_traceback(all_threads=True)
        chaos = result.pop("_chaos", None)
        if chaos is not None:
            result["kills_so_far"] = [asdict(k) for k in chaos.kills]
        result.update({"error": f"no result after {timeout_s:.0f} s: hung (stacks on stderr)", "ok": False})
        emit(result)
        sys.stdout.flush()
        os._exit(3)

    timer = threading.Timer(timeout_s, fire)
    timer.daemon = True
    timer.start()
    return timer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seeds the kill moments and targets")
    parser.add_argument("--sim-kills", type=int, default=10)
    parser.add_argument("--window", type=float, default=45.0, help="seconds over which the kills are spread")
    parser.add_argument("--settle", type=float, default=2.0, help="a restarted actor is up this long before a kill")
    parser.add_argument("--poll", type=float, default=0.5, help="state API poll period (s)")
    parser.add_argument("--margin", type=float, default=0.5, help="slack at a rollout's estimated start (s)")
    parser.add_argument("--timeout", type=float, default=420.0, help="hang watchdog (s)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: a new temp dir, kept)")
    parser.add_argument("overrides", nargs="*", help="finetune config key=value overrides")
    args = parser.parse_args(argv)
    root = (args.out or Path(tempfile.mkdtemp(prefix="chaos_finetune_"))).resolve()
    root.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "script": NAME,
        "setup": {"seed": args.seed, "sim_kills": args.sim_kills, "window_s": args.window, "out": str(root)},
        "git": git_state(),
        "error": None,
        "ok": False,
    }
    with json_stdout():
        watchdog = start_watchdog(args.timeout, result)
        try:
            chaos_run(args, root, result)
        except Exception:  # noqa: BLE001 - emit the JSON either way
            result["error"] = traceback.format_exc()
            result.pop("_chaos", None)
            result["ok"] = False
        finally:
            watchdog.cancel()
            import ray

            ray.shutdown()
        emit(result)
    return 0 if result["ok"] and result["error"] is None else 1


if __name__ == "__main__":
    sys.exit(main())
