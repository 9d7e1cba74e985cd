"""This platform's finetune vs stable-baselines3 PPO on the same task, the same env processes: samples/s.

The same task for both sides:
- the finetune default env config (``train`` routes, waypoint actions), 4 envs;
- the same frozen VLA checkpoint (default: tiny random), whose features [h_t, u_hat] the policy acts on;
- the residual waypoint action a, with u_wp = clip(u_hat + a);
- the same PPO settings, read from the finetune default config and written to the JSON (``ppo``):
  total batch (steps per env x 4), minibatch, epochs, clip (the value clip: value_clip, else clip),
  gamma, lambda, lr (constant), entropy and value coefficients, max grad norm, advantage normalisation;
  a 2-layer tanh MLP of the policy's hidden size. SB3 uses separate policy and value MLPs and a Gaussian policy; ours a
  shared trunk and a Beta policy.

The same number of env processes on both sides, in two setups (both sides measured in each):
- ``1_env_process``: SB3 ``DummyVecEnv`` (the 4 envs, each with an unbatched VLA forward per step, in
  the learner's own process, torch at ``--sb3-threads``, default 1 like CLEAR's learner) vs CLEAR's
  former local default (1 simulator actor hosting the 4 envs in 2 alternating groups; the VLA batched on the
  learner).
- ``4_env_processes``: SB3 ``SubprocVecEnv`` (one process per env, each running its own VLA forward,
  torch 1 thread per process) vs CLEAR with 4 simulator actors of 1 env each (0.25 CPU each).
SB3's fastest setup here is the faster of the two; the headline ``clear_over_sb3_fastest`` compares it
with CLEAR at the same number of env processes.

samples/s is trained env steps over every update of the run: for SB3 ``learn()`` (after its env
processes started), for CLEAR the stage's own ``sps`` (first rollout to last update). Stage wall times
with start-up are reported too.

    .venv/bin/pip install -e ".[test,bench]" && .venv/bin/python benchmarks/vs_sb3.py [--samples 3072] [--quick]
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium import spaces  # noqa: E402

from clear.benchmarking import emit, json_stdout, machine_info, progress  # noqa: E402

NAME = "vs_sb3"
NUM_ENVS = 4
# setup -> (SB3 vec env, CLEAR simulator actors): the same number of env processes on both sides.
SETUPS = {"1_env_process": ("DummyVecEnv", 1), "4_env_processes": ("SubprocVecEnv", NUM_ENVS)}


class FrozenVLAResidualEnv(gym.Env):
    """``DriveEnv`` seen through the frozen VLA: obs [h_t, u_hat], action the residual a."""

    def __init__(self, checkpoint: str, env_config, policy_config, seed: int, torch_threads: int | None):
        from clear.envs import DriveEnv
        from clear.models.checkpoint import load_checkpoint

        if torch_threads:  # one per process when each env has its own (SubprocVecEnv), as many cores as envs
            torch.set_num_threads(torch_threads)
        self.vla, self.tokenizer, _ = load_checkpoint(checkpoint)
        self.env = DriveEnv(env_config)
        self.config, self.seed_base, self.episodes = env_config, seed, 0
        from clear.models.acting import resolve_policy_config

        self.policy_config = resolve_policy_config(policy_config, self.vla.config, checkpoint)  # the VLA's speed_dt
        dim = self.vla.feature_dim + len(env_config.anchors_x) + 1
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        m = len(env_config.anchors_x)
        scale = np.array([policy_config.residual_lateral] * m + [policy_config.residual_speed], dtype=np.float32)
        self.action_space = spaces.Box(-scale, scale, dtype=np.float32)
        self.plan_low = np.array([-env_config.lateral_limit] * m + [env_config.min_speed_command], dtype=np.float32)
        self.plan_high = np.array([env_config.lateral_limit] * m + [env_config.max_speed_command], dtype=np.float32)
        self._plan = np.zeros(m + 1, dtype=np.float32)

    def _encode(self, obs) -> np.ndarray:
        from clear.models.policies import BASE_PLAN, FEATURES, policy_inputs

        inputs = policy_inputs(
            self.vla.plan([obs], self.tokenizer),
            self.config.anchors_x,
            self.policy_config.speed_dt,
            self.policy_config.speed_horizon_s,
        )
        self._plan = inputs[BASE_PLAN][0].numpy()
        return np.concatenate([inputs[FEATURES][0].numpy(), self._plan]).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=self.seed_base + self.episodes if seed is None else seed)
        self.episodes += 1
        return self._encode(obs), {}

    def step(self, action):
        command = np.clip(self._plan + np.asarray(action, dtype=np.float32), self.plan_low, self.plan_high)
        obs, reward, terminated, truncated, info = self.env.step(command)
        return self._encode(obs), reward, terminated, truncated, {}


def _make_env(checkpoint: str, env_config, policy_config, seed: int, torch_threads: int | None):
    return lambda: FrozenVLAResidualEnv(checkpoint, env_config, policy_config, seed, torch_threads)


def sb3_kwargs(config) -> dict:
    """The finetune config's PPO settings in SB3's names (what the JSON reports for both sides)."""
    ppo = config.ppo
    if ppo.lr_schedule != "constant":
        raise SystemExit(f"{NAME}: the finetune default's lr_schedule is {ppo.lr_schedule!r}; map it to SB3 first")
    return {
        "n_steps": ppo.total_batch // NUM_ENVS,
        "batch_size": ppo.minibatch,
        "n_epochs": ppo.epochs,
        "gamma": ppo.gamma,
        "gae_lambda": ppo.gae_lambda,
        "clip_range": ppo.clip,
        # The value clip's range: value_clip if set, else clip (as clear/rl/ppo.py reads it).
        "clip_range_vf": (ppo.clip if ppo.value_clip is None else ppo.value_clip) if ppo.clip_value_loss else None,
        "normalize_advantage": ppo.norm_adv,
        "ent_coef": ppo.ent_coef,
        "vf_coef": ppo.vf_coef,
        "max_grad_norm": ppo.max_grad_norm,
        "learning_rate": ppo.lr,
        "target_kl": ppo.target_kl,
    }


def run_sb3(checkpoint: Path, config, samples: int, vec_env: str, threads: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    started = time.perf_counter()
    torch.set_num_threads(threads)  # the learner process (and, in a DummyVecEnv, its envs' VLA forwards)
    env_threads = 1 if vec_env == "SubprocVecEnv" else threads
    makers = [_make_env(str(checkpoint), config.env, config.policy, 1000 * k, env_threads) for k in range(NUM_ENVS)]
    envs = SubprocVecEnv(makers, start_method="spawn") if vec_env == "SubprocVecEnv" else DummyVecEnv(makers)
    model = PPO(
        "MlpPolicy",
        envs,
        device="cpu",
        seed=0,
        **sb3_kwargs(config),
        policy_kwargs={"net_arch": [config.policy.hidden] * config.policy.layers, "activation_fn": torch.nn.Tanh},
    )
    learn_began = time.perf_counter()
    model.learn(total_timesteps=samples)
    learn_s = time.perf_counter() - learn_began
    trained = int(model.num_timesteps)
    envs.close()
    return {
        "vec_env": vec_env,
        "env_processes": NUM_ENVS if vec_env == "SubprocVecEnv" else 1,
        "env_process_torch_threads": env_threads,
        "learner_torch_threads": torch.get_num_threads(),
        "samples": trained,
        "samples_per_s": trained / learn_s,
        "learn_seconds": learn_s,
        "stage_wall_s": time.perf_counter() - started,
    }


def sb3_shape(actors: int) -> list[str]:
    """NUM_ENVS envs, whatever the finetune default's shape: 1 actor hosting all of them in 2 alternating
    groups, or one env per actor; 2 CPUs locally: the learner takes one, the actors share the other."""
    overrides = [f"simulators.num_actors={actors}", f"simulators.envs_per_actor={NUM_ENVS // actors}"]
    if actors > 1:
        return [
            *overrides,
            f"cluster.local_resources.sim={actors}",  # one simulator slot per actor on the embedded cluster
            "simulators.groups_per_actor=1",
            f"simulators.num_cpus_per_actor={1 / actors}",
        ]
    return [*overrides, "simulators.groups_per_actor=2", "simulators.num_cpus_per_actor=1"]


def run_clear(
    checkpoint: Path, samples: int, root: Path, actors: int, extra: list[str], shape: list[str] | None = None
) -> dict:
    """CLEAR's finetune at ``sb3_shape(actors)`` (or ``shape``: [] keeps the finetune default's), plus ``extra``.

    The simulator shape reported is the one the config resolved to.
    """
    from _finetune_runs import bench_finetune_config

    from clear.runs.recipe import run_stage
    from pipelines.finetune import FinetuneRecipe

    overrides = [*extra, *(sb3_shape(actors) if shape is None else shape)]
    config = bench_finetune_config(checkpoint, root, f"vs_sb3_{actors}", samples, overrides)
    started = time.perf_counter()
    recipe = FinetuneRecipe(config)
    metrics = run_stage(recipe).metrics
    from mlflow.tracking import MlflowClient

    tags = MlflowClient(tracking_uri=recipe.tracker.uri).get_run(recipe.tracker.run_id).data.tags
    return {
        "simulator_actors": config.simulators.num_actors,
        "envs_per_actor": config.simulators.envs_per_actor,
        "cpus_per_actor": float(config.simulators.num_cpus_per_actor),
        "env_processes": config.simulators.num_actors,
        "learner_torch_threads": int(tags.get("learner_torch_threads", "0")) or None,
        "samples": int(metrics["samples"]),
        "samples_per_s": float(metrics["sps"]),
        "stage_wall_s": time.perf_counter() - started,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=3072)
    parser.add_argument("--checkpoint", type=Path, default=None, help="VLA checkpoint (default: tiny random)")
    parser.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    parser.add_argument(
        "--sb3-threads",
        type=int,
        default=1,
        help="torch threads of SB3's learner process (CLEAR's learner gets 1 from Ray here); 2 threads "
        "on 2 busy cores ran the in-process VLA 20x slower than 1 when measured",
    )
    parser.add_argument("--quick", action="store_true", help="128 samples at batch 64, 1 env process: a smoke run")
    args = parser.parse_args(argv)
    from _finetune_runs import bench_vla_checkpoint

    from clear.config import load_config
    from pipelines.finetune import DEFAULT_CONFIG, FinetuneConfig

    extra = ["ppo.total_batch=64", "ppo.minibatch=32"] if args.quick else []
    samples, setups = (128, ["1_env_process"]) if args.quick else (args.samples, args.setups)
    config = load_config(
        FinetuneConfig,
        DEFAULT_CONFIG,
        [*extra, "simulators.num_actors=1", f"simulators.envs_per_actor={NUM_ENVS}", "simulators.num_cpus_per_actor=1"],
    )
    result: dict = {
        "benchmark": NAME,
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "num_envs": NUM_ENVS,
            "samples_per_run": samples,
            "ppo": sb3_kwargs(config),
            "policy_hidden": config.policy.hidden,
            "policy_layers": config.policy.layers,
            "setups": {k: SETUPS[k] for k in setups},
            "sb3_learner_torch_threads": args.sb3_threads,
        },
        "runs": {},
    }
    with json_stdout(), tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        checkpoint = bench_vla_checkpoint(args.checkpoint, root, result["setup"])
        for name in setups:
            vec_env, actors = SETUPS[name]
            progress(NAME, f"{name}: CLEAR finetune with {actors} simulator actor(s)")
            ours = run_clear(checkpoint, samples, root, actors, extra)
            progress(NAME, f"{name}: stable-baselines3 PPO on a {vec_env}")
            sb3 = run_sb3(checkpoint, config, samples, vec_env, args.sb3_threads)
            result["runs"][name] = {
                "clear": ours,
                "sb3": sb3,
                "clear_over_sb3": ours["samples_per_s"] / sb3["samples_per_s"],
            }
        fastest = max(result["runs"], key=lambda k: result["runs"][k]["sb3"]["samples_per_s"])
        result["sb3_fastest_setup"] = fastest
        result["clear_over_sb3_fastest"] = result["runs"][fastest]["clear_over_sb3"]
        result["meets_target_clear_ge_sb3"] = result["clear_over_sb3_fastest"] >= 1.0
        result["sb3_version"] = __import__("stable_baselines3").__version__
        emit(result)
    return result


if __name__ == "__main__":
    main()
