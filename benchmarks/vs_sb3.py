"""This platform's finetune vs stable-baselines3 PPO on the same task: samples/s of each, in one run.

The same task for both:
- the finetune default env config (``train`` routes, waypoint actions);
- 4 envs and the same tiny frozen VLA checkpoint, whose features [h_t, u_hat] the policy acts on;
- the residual waypoint action a, with u_wp = clip(u_hat + a);
- the same PPO sizes: total batch 512 (128 steps x 4 envs), minibatch 128, 3 epochs, clip 0.1,
  gamma 0.99, lambda 0.95, lr 3e-4, entropy 0.01, a 2 x 256 tanh network.

- SB3: ``PPO("MlpPolicy")`` on a ``SubprocVecEnv`` of 4 processes. Each process wraps ``DriveEnv``
  with the frozen VLA (``FrozenVLAResidualEnv``: one unbatched VLA forward per env step, torch limited
  to 1 thread per process). SB3 uses separate 2 x 256 policy and value MLPs and a Gaussian policy;
  ours uses a shared 2 x 256 trunk and a Beta policy.
- CLEAR: ``pipelines/finetune.py`` with its local default (1 learner, 1 simulator actor with the 4
  envs in 2 alternating groups, the VLA batched on the learner).

samples/s is trained env steps over the training loop's wall time. For SB3 that is ``learn()``, after
the subprocesses were started. For CLEAR it is the stage's own ``sps``, from the first rollout to the
last update. Both stage wall times, start-up included, are reported too.

    .venv/bin/pip install -e ".[bench]" && .venv/bin/python benchmarks/vs_sb3.py [--samples 4096]
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium import spaces  # noqa: E402

NUM_ENVS = 4


class FrozenVLAResidualEnv(gym.Env):
    """``DriveEnv`` seen through the frozen VLA: obs [h_t, u_hat], action the residual a."""

    def __init__(self, checkpoint: str, env_config, policy_config, seed: int):
        from clear.envs import DriveEnv
        from clear.models.checkpoint import load_checkpoint

        torch.set_num_threads(1)
        self.vla, self.tokenizer, _ = load_checkpoint(checkpoint)
        self.env = DriveEnv(env_config)
        self.config, self.policy_config, self.seed_base, self.episodes = env_config, policy_config, seed, 0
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

        inputs = policy_inputs(self.vla.plan([obs], self.tokenizer), self.config.anchors_x, self.policy_config.speed_dt,
                               self.policy_config.speed_horizon_s)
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


def _make_env(checkpoint: str, env_config, policy_config, seed: int):
    return lambda: FrozenVLAResidualEnv(checkpoint, env_config, policy_config, seed)


def run_sb3(checkpoint: Path, config, samples: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import SubprocVecEnv

    started = time.perf_counter()
    envs = SubprocVecEnv([_make_env(str(checkpoint), config.env, config.policy, 1000 * k) for k in range(NUM_ENVS)],
                         start_method="spawn")
    ppo = config.ppo
    model = PPO("MlpPolicy", envs, n_steps=ppo.total_batch // NUM_ENVS, batch_size=ppo.minibatch, n_epochs=ppo.epochs,
                gamma=ppo.gamma, gae_lambda=ppo.gae_lambda, clip_range=ppo.clip, ent_coef=ppo.ent_coef,
                vf_coef=ppo.vf_coef, max_grad_norm=ppo.max_grad_norm, learning_rate=ppo.lr, device="cpu", seed=0,
                policy_kwargs={"net_arch": [config.policy.hidden] * config.policy.layers,
                               "activation_fn": torch.nn.Tanh})
    learn_began = time.perf_counter()
    model.learn(total_timesteps=samples)
    learn_s = time.perf_counter() - learn_began
    trained = int(model.num_timesteps)
    envs.close()
    return {"samples": trained, "samples_per_s": trained / learn_s, "learn_seconds": learn_s,
            "stage_wall_s": time.perf_counter() - started,
            "version": __import__("stable_baselines3").__version__}


def run_clear(checkpoint: Path, samples: int, root: Path) -> dict:
    from clear.config import load_config
    from pipelines.finetune import DEFAULT_CONFIG, FinetuneConfig, run_finetune

    config = load_config(FinetuneConfig, DEFAULT_CONFIG, [
        f"pretrain_checkpoint={checkpoint}", f"output_dir={root / 'clear'}", f"total_samples={samples}",
        "checkpoint_every=1000", f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}",
        f"tracking.artifact_root={root / 'art'}"])
    started = time.perf_counter()
    _, _, metrics = run_finetune(config)
    return {"samples": int(metrics["samples"]), "samples_per_s": float(metrics["sps"]),
            "stage_wall_s": time.perf_counter() - started}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4096)
    parser.add_argument("--checkpoint", type=Path, default=None, help="VLA checkpoint (default: tiny random)")
    args = parser.parse_args()
    from clear.config import load_config
    from clear.models.synthetic import save_tiny_random_vla
    from pipelines.finetune import DEFAULT_CONFIG, FinetuneConfig

    config = load_config(FinetuneConfig, DEFAULT_CONFIG, [])
    if config.simulators.num_actors * config.simulators.envs_per_actor != NUM_ENVS:
        raise SystemExit(f"the finetune default no longer has {NUM_ENVS} envs; update NUM_ENVS")
    # Ray's driver prints worker and raylet warnings to stdout: keep stdout for the one JSON object.
    json_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        checkpoint = args.checkpoint or save_tiny_random_vla(root / "vla.pt")
        print("[vs_sb3] CLEAR finetune", file=sys.stderr, flush=True)
        ours = run_clear(checkpoint, args.samples, root)
        print("[vs_sb3] stable-baselines3 PPO", file=sys.stderr, flush=True)
        sb3 = run_sb3(checkpoint, config, args.samples)
    print(json.dumps({"num_envs": NUM_ENVS, "total_batch": config.ppo.total_batch, "minibatch": config.ppo.minibatch,
                      "epochs": config.ppo.epochs, "cpus": os.cpu_count(), "clear": ours, "sb3": sb3,
                      "clear_over_sb3": ours["samples_per_s"] / sb3["samples_per_s"],
                      "meets_target_clear_ge_sb3": ours["samples_per_s"] >= sb3["samples_per_s"]}, indent=2),
          file=json_out, flush=True)


if __name__ == "__main__":
    main()
