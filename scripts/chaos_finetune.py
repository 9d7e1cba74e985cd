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

The kills are ``_chaos_kills``', reading the run back and the report ``_chaos_report``'s; here: the run.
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
import socket  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from dataclasses import asdict  # noqa: E402
from typing import Any  # noqa: E402

from _chaos_kills import NAME, Chaos  # noqa: E402
from _chaos_report import finish_report, git_state  # noqa: E402

from clear.benchmarking import emit, json_stdout  # noqa: E402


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
