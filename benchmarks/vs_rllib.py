"""This platform's finetune vs RLlib's PPO (new API stack) on the same task, the same env processes: samples/s.

The peer a Ray user would pick instead. The same task as ``vs_sb3`` (whose helpers this reuses): the
finetune default env config, the same frozen VLA checkpoint (default: tiny random), the residual waypoint
action u_wp = clip(u_hat + a), and the PPO settings of the finetune default config (written to the JSON
under ``ppo`` in RLlib's names): train batch = total batch, minibatch, epochs, lr, gamma, lambda, clip,
entropy and value coefficients, global-norm gradient clip; no KL term. CPU only, one local learner (the
driver process, 1 torch thread like CLEAR's learner).

RLlib variants (``--rllib-variants``):
- ``vla_encoder`` (the issue's peer, the headline): the frozen VLA is the RLModule's encoder, run on raw
  observations (camera image, navigation, the prompt as UTF-8 bytes) by a ``DefaultPPOTorchRLModule``
  subclass, followed by CLEAR's 2-layer tanh trunk on [h_t, u_hat] and linear policy / value heads. The
  Gaussian's mean is u_hat + the head's output, so the env action is the plan u_wp and the residual is
  a = u_wp - u_hat (same density, since u_hat is a function of the observation). The VLA is frozen and
  loaded from the checkpoint in every process, so it is kept out of the module's state: weight syncs
  ship only the trunk and heads. RLlib's design re-runs the encoder wherever the module runs: once per
  env step on the env runners, then over the whole train batch for GAE values and once per minibatch
  per epoch on the learner; CLEAR caches the features and runs the VLA once per sample.
- ``feature_obs``: ``vs_sb3``'s env wrapper (the VLA runs inside each env, unbatched; observation
  [h_t, u_hat], action a) with RLlib's default PPO module (2 x hidden tanh MLP, shared with the value
  head). Not the issue's peer; it shows how much of the gap is the re-run encoder.

The same env processes on both sides: RLlib gets one env runner per CLEAR simulator actor, with as many
envs each and the actor's CPU share (``simulators.num_cpus_per_actor``). Setups:
``finetune_default`` (CLEAR's finetune config as it resolves, with ``--clear-overrides``: its actors and
envs per actor are in the JSON) and ``vs_sb3``'s ``4_env_processes`` (4 actors of 1 env, 0.25 CPU each).
``--clear-overrides`` passes dotted keys to CLEAR's finetune config (e.g. ``collection.mode=completion
simulators.num_actors=2``); the JSON records them.

samples/s: for RLlib, env steps sampled over the ``algo.train()`` iterations after the first, divided by
their wall time (the first iteration, with its warm-up, is reported separately, as is the rate over all
iterations and the wall time including Ray and RLlib start-up); for CLEAR the stage's own ``sps`` (first
rollout to last update, so CLEAR's first iteration counts against it).

ray[rllib] 2.60.1 pins gymnasium==1.2.2, so the ``rllib`` extra downgrades it; the JSON's versions say
which gymnasium a result ran with.

    .venv/bin/pip install -e ".[test,rllib]" && .venv/bin/python benchmarks/vs_rllib.py \
        [--samples 3072] [--setups finetune_default 4_env_processes] [--clear-overrides KEY=VALUE ...] [--quick]

The RLlib env and module are ``_rllib_modules``'; here: the RLlib training run and the comparison.
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402
from _rllib_modules import FrozenVLAResidualPPOModule, _feature_env, _raw_env  # noqa: E402
from vs_sb3 import NUM_ENVS, run_clear  # noqa: E402

from clear.benchmarking import emit, json_stdout, machine_info, progress  # noqa: E402

NAME = "vs_rllib"
VARIANTS = ("vla_encoder", "feature_obs")
# setup -> vs_sb3.run_clear's ``actors``: finetune_default keeps the finetune config's simulator shape as
# it resolves (shape=[]), 4_env_processes forces vs_sb3's 4 actors of 1 env.
SETUPS = {"finetune_default": 1, "4_env_processes": NUM_ENVS}


def rllib_training(config) -> dict:
    """The finetune config's PPO settings in RLlib's ``PPOConfig.training`` names (what the JSON reports)."""
    ppo = config.ppo
    if ppo.lr_schedule != "constant":
        raise SystemExit(f"{NAME}: the finetune default's lr_schedule is {ppo.lr_schedule!r}; map it to RLlib first")
    if ppo.target_kl is not None:
        raise SystemExit(f"{NAME}: the finetune default sets target_kl; RLlib's PPO has no early stop, map it first")
    return {
        "train_batch_size_per_learner": ppo.total_batch,
        "minibatch_size": ppo.minibatch,
        "num_epochs": ppo.epochs,
        "lr": ppo.lr,
        "gamma": ppo.gamma,
        "lambda_": ppo.gae_lambda,
        "clip_param": ppo.clip,
        "entropy_coeff": ppo.ent_coef,
        "vf_loss_coeff": ppo.vf_coef,
        "grad_clip": ppo.max_grad_norm,
        "grad_clip_by": "global_norm",
        "use_kl_loss": False,  # CLEAR's PPO has no KL penalty
        # RLlib always standardises advantages over the train batch (CLEAR: norm_adv), and its
        # vf_clip_param clips the squared value error rather than the value change: left at RLlib's default.
    }


def run_rllib(
    variant: str, checkpoint: Path, config, samples: int, runners: int, envs_per_runner: int, cpus_per_runner: float
) -> dict[str, Any]:
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME
    from ray.tune.registry import register_env

    from clear.models.acting import resolve_policy_config
    from clear.models.checkpoint import read_checkpoint

    started = time.perf_counter()
    torch.set_num_threads(1)  # the local learner, like CLEAR's learner (Ray gives it 1 CPU)
    # address="local": a fresh embedded instance, as CLEAR's connect() starts, never a cluster found running
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        policy = resolve_policy_config(config.policy, read_checkpoint(checkpoint)["config"], str(checkpoint))
        maker = _raw_env if variant == "vla_encoder" else _feature_env
        env_name = f"clear_{variant}"
        register_env(env_name, maker(str(checkpoint), config.env, config.policy))
        if variant == "vla_encoder":
            module = RLModuleSpec(
                module_class=FrozenVLAResidualPPOModule,
                model_config={
                    "checkpoint": str(checkpoint),
                    "anchors_x": list(config.env.anchors_x),
                    "speed_dt": policy.speed_dt,
                    "speed_horizon_s": policy.speed_horizon_s,
                    "hidden": config.policy.hidden,
                    "layers": config.policy.layers,
                },
            )
        else:
            module = RLModuleSpec(
                model_config=DefaultModelConfig(
                    fcnet_hiddens=[config.policy.hidden] * config.policy.layers,
                    fcnet_activation="tanh",
                    vf_share_layers=True,  # one trunk for policy and value, as CLEAR's actor-critic
                )
            )
        algo_config = (
            PPOConfig()
            .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
            # clip_actions: the env gets the sample clipped to its box, as SB3 and CLEAR do; no
            # normalisation, so the vla_encoder module's u_hat + residual is in the env's units.
            .environment(env_name, normalize_actions=False, clip_actions=True)
            .framework("torch")
            .env_runners(
                num_env_runners=runners,
                num_envs_per_env_runner=envs_per_runner,
                num_cpus_per_env_runner=cpus_per_runner,  # each simulator actor's share in CLEAR's run
                rollout_fragment_length="auto",  # train batch / (runners x envs): T steps per env
            )
            .learners(num_learners=0)  # the learner in this process
            .training(**rllib_training(config))
            .rl_module(rl_module_spec=module)
            .debugging(seed=0)
        )
        algo = algo_config.build_algo()
        built_s = time.perf_counter() - started
        iterations, walls, sampled = [], [], []
        timers: dict[str, float] = {}
        total = 0
        while total < samples or len(iterations) < 2:  # at least one iteration after the first
            began = time.perf_counter()
            result = algo.train()
            walls.append(time.perf_counter() - began)
            lifetime = int(result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME])
            sampled.append(lifetime - total)
            total = lifetime
            timers = {k: float(v) for k, v in result.get("timers", {}).items() if isinstance(v, (int, float))}
            iterations.append(len(iterations) + 1)
            progress(NAME, f"rllib {variant}: iteration {len(iterations)}, {total} env steps, {walls[-1]:.1f} s")
        runner_threads = algo.env_runner_group.foreach_env_runner(
            lambda runner: torch.get_num_threads(), local_env_runner=False
        )
        algo.stop()
    finally:
        ray.shutdown()
    after_first_s = sum(walls[1:])
    return {
        "variant": variant,
        "env_runners": runners,
        "envs_per_env_runner": envs_per_runner,
        "cpus_per_env_runner": cpus_per_runner,
        "env_processes": runners,
        "env_runner_torch_threads": runner_threads,
        "learner_torch_threads": torch.get_num_threads(),
        "iterations": len(iterations),
        "samples": total,
        "samples_per_s": sum(sampled[1:]) / after_first_s,
        "samples_per_s_all_iterations": total / sum(walls),
        "first_iteration_s": walls[0],
        "iteration_s": walls,
        # where RLlib's iteration time goes (sampling, learner update, weight sync), as RLlib reports it
        # after the last iteration: its own running means, not this script's measurement
        "rllib_timers_s": timers,
        "build_s": built_s,
        "stage_wall_s": time.perf_counter() - started,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=3072)
    parser.add_argument("--checkpoint", type=Path, default=None, help="VLA checkpoint (default: tiny random)")
    parser.add_argument("--setups", nargs="+", default=["finetune_default"], choices=list(SETUPS))
    parser.add_argument("--rllib-variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument(
        "--clear-overrides",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="dotted finetune config overrides for CLEAR's run, e.g. collection.mode=completion",
    )
    parser.add_argument("--quick", action="store_true", help="128 samples at batch 64, finetune_default: a smoke run")
    args = parser.parse_args(argv)
    import ray
    from _finetune_runs import bench_vla_checkpoint

    from clear.config import load_config
    from pipelines.finetune import DEFAULT_CONFIG, FinetuneConfig

    extra = (["ppo.total_batch=64", "ppo.minibatch=32"] if args.quick else []) + list(args.clear_overrides)
    samples, setups = (128, ["finetune_default"]) if args.quick else (args.samples, args.setups)
    config = load_config(FinetuneConfig, DEFAULT_CONFIG, extra)
    result: dict = {
        "benchmark": NAME,
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "samples_per_run": samples,
            "clear_overrides": list(args.clear_overrides),
            "ppo": rllib_training(config),
            "policy_hidden": config.policy.hidden,
            "policy_layers": config.policy.layers,
            "setups": list(setups),
            "rllib_variants": list(args.rllib_variants),
            "rllib_api_stack": "new (RLModule + Learner, EnvRunner + ConnectorV2)",
            "rllib_version": ray.__version__,
        },
        "runs": {},
    }
    with json_stdout(), tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        checkpoint = bench_vla_checkpoint(args.checkpoint, root, result["setup"])
        for name in setups:
            actors = SETUPS[name]
            progress(NAME, f"{name}: CLEAR finetune")
            # finetune_default: the config as it resolves (with --clear-overrides); 4_env_processes: vs_sb3's.
            ours = run_clear(checkpoint, samples, root, actors, extra, shape=[] if name == "finetune_default" else None)
            num_actors, envs_per_actor, cpus = ours["simulator_actors"], ours["envs_per_actor"], ours["cpus_per_actor"]
            run: dict[str, Any] = {"clear": ours, "rllib": {}, "clear_over_rllib": {}}
            for variant in args.rllib_variants:
                progress(NAME, f"{name}: RLlib PPO ({variant}), {num_actors} env runner(s) of {envs_per_actor} env(s)")
                theirs = run_rllib(variant, checkpoint, config, samples, num_actors, envs_per_actor, cpus)
                run["rllib"][variant] = theirs
                run["clear_over_rllib"][variant] = ours["samples_per_s"] / theirs["samples_per_s"]
            result["runs"][name] = run
        for variant in args.rllib_variants:
            fastest = max(result["runs"], key=lambda k: result["runs"][k]["rllib"][variant]["samples_per_s"])
            result[f"rllib_fastest_setup_{variant}"] = fastest
            result[f"clear_over_rllib_{variant}"] = result["runs"][fastest]["clear_over_rllib"][variant]
        if "vla_encoder" in args.rllib_variants:
            result["clear_over_rllib"] = result["clear_over_rllib_vla_encoder"]  # the peer
            result["meets_target_clear_ge_1_5x_rllib"] = result["clear_over_rllib"] >= 1.5
        emit(result)
    return result


if __name__ == "__main__":
    # Run from the module vs_rllib (benchmarks/ is on every Ray worker's path), not from __main__: Ray
    # then pickles the env makers and the RLModule class by reference instead of by value.
    import vs_rllib

    vs_rllib.main()
