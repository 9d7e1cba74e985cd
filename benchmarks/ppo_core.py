"""CLEAR's PPO core (``clear.rl.train_gym``) vs stable-baselines3's PPO on a MuJoCo task: final return.

Both sides train the same agent shape (separate 64x64 tanh actor and critic, state-independent log std,
orthogonal init, Adam eps 1e-5) with the same PPO hyperparameters, the same number of envs (a serial
vector env: gymnasium's ``SyncVectorEnv`` / SB3's ``DummyVecEnv``) and the same step budget, one torch
thread. Each final policy is then scored by the same protocol: ``--eval-episodes`` deterministic episodes
(the Gaussian's mean, clipped to the action bounds) on fresh envs seeded 10_000 + k.

Settings (the hyperparameters both sides share):
- ``clear_defaults``: ``PPOConfig()``'s hyperparameters with ``train_gym``'s 4 envs;
- ``finetune_hparams``: the ``ppo`` section of pipelines/configs/finetune.yaml over ``PPOConfig()``, 8 envs
  (the driving finetune's 8 envs: 64 steps per env per update);
- ``sb3_defaults``: ``PPO("MlpPolicy")``'s own defaults (2048 x 1 env, minibatch 64, 10 epochs, clip 0.2,
  lr 3e-4, no entropy bonus).

Variants change one thing at a time on one side, towards the other's behaviour (``VARIANTS``). SB3's
``vf_coef`` multiplies ``mean((R - V)^2)``, CLEAR's ``0.5 * mean((R - V)^2)``: the same number means half
the value-loss weight in CLEAR, which matters through the shared global grad-norm clip. SB3 runs that a
variant does not change are trained once per seed and shared between variants.

``lockstep`` (per setting, seconds): SB3's first ``PPO.train()`` and ``ppo_update`` from the same weights
on SB3's own first rollout, one minibatch of the whole batch; the JSON gives the largest parameter
difference afterwards next to how far SB3's update moved them. Training curves (``train_curve``: mean
return of the training episodes ending in each tenth of the budget) show how early a run got good.

    .venv/bin/python benchmarks/ppo_core.py [--env InvertedPendulum-v5] [--steps 100000] [--seeds 0 1 2]
        [--settings ...] [--variants ...] [--quick] [--no-save]

Settings, variants and each side's training run are ``_ppo_core_runs``'; here: the lockstep check, the
summary and the command line.
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import copy  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _ppo_core_runs import (  # noqa: E402
    DEFAULT_PLAN,
    EVAL_SEED,
    HIDDEN,
    NAME,
    OUTPUT,
    ROOT,
    SB3_NAMES,
    SB3_POLICY,
    VARIANTS,
    Setting,
    run_clear,
    run_sb3,
    sb3_kwargs,
    settings,
)

from clear.atomic import write_json_atomic  # noqa: E402
from clear.benchmarking import emit, json_stdout, machine_info, progress  # noqa: E402


def clear_state(sb3_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """An SB3 MlpPolicy state dict in ``MLPActorCritic``'s names."""
    state = {
        f"{mine}.{p}": sb3_state[f"{theirs}.{p}"].clone()
        for mine, theirs in SB3_NAMES.items()
        for p in ("weight", "bias")
    }
    state["actor_logstd"] = sb3_state["log_std"].reshape(1, -1).clone()
    return state


def lockstep(env_id: str, setting: Setting, seed: int = 0) -> dict:
    """One SB3 ``PPO.train()`` and one ``ppo_update`` from the same weights on SB3's own first rollout.

    One minibatch of the whole batch (so shuffling order cannot differ), the setting's epochs, lr, clip,
    entropy and grad clip, no value clip, CLEAR's vf_coef doubled (SB3 has no 0.5 in its MSE). Equal
    parameters afterwards (to float rounding) mean the two updates compute the same thing; what then
    separates the runs is the rollouts' randomness, not the update.
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from clear.models.actor_critic import MLPActorCritic
    from clear.rl import Batch, ppo_update

    config = dataclasses.replace(
        setting.config, minibatch=setting.config.total_batch, clip_value_loss=False, vf_coef=2 * setting.config.vf_coef
    )
    snapshot: dict[str, Any] = {}

    class FirstUpdate(PPO):
        def train(self) -> None:
            if snapshot:
                return
            snapshot.update(rollout=copy.deepcopy(self.rollout_buffer), before=copy.deepcopy(self.policy.state_dict()))
            super().train()
            snapshot["after"] = copy.deepcopy(self.policy.state_dict())

    envs = make_vec_env(env_id, n_envs=setting.num_envs, seed=seed)
    kwargs = {**sb3_kwargs(setting.config, setting.num_envs), "batch_size": config.total_batch}
    model = FirstUpdate("MlpPolicy", envs, device="cpu", seed=seed, policy_kwargs=SB3_POLICY, **kwargs)
    model.learn(total_timesteps=config.total_batch)
    envs.close()

    rollout = snapshot["rollout"]
    obs_dim, act_dim = rollout.observations.shape[-1], rollout.actions.shape[-1]

    def flat(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32).reshape(config.total_batch, -1).squeeze(-1)

    batch = Batch(
        obs=flat(rollout.observations),
        actions=flat(rollout.actions).reshape(-1, act_dim),
        logprobs=flat(rollout.log_probs),
        values=flat(rollout.values),
        advantages=flat(rollout.advantages),
        returns=flat(rollout.returns),
    )
    agent = MLPActorCritic(obs_dim, act_dim, HIDDEN)
    agent.load_state_dict(clear_state(snapshot["before"]))
    optimizer = torch.optim.Adam(agent.parameters(), lr=config.lr, eps=1e-5)  # train_gym's (and SB3's) Adam
    ppo_update(agent, optimizer, batch, config)
    before, after, ours = clear_state(snapshot["before"]), clear_state(snapshot["after"]), agent.state_dict()
    return {
        "sb3_update_max_abs_change": max(float((after[k] - before[k]).abs().max()) for k in after),
        "clear_minus_sb3_max_abs": max(float((ours[k] - after[k]).abs().max()) for k in after),
        "epochs": config.epochs,
        "samples": config.total_batch,
    }


def summary(runs: list[dict]) -> dict:
    means = [run["eval_mean"] for run in runs]
    return {
        "mean": float(np.mean(means)),
        "per_seed": means,
        "train_last10_mean": float(np.mean([run["train_last10"] for run in runs])),
        "train_curve_mean": float(np.mean([run["train_curve_mean"] for run in runs])),
        "runs": runs,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--settings", nargs="+", default=list(settings()), choices=list(settings()))
    parser.add_argument(
        "--variants", nargs="+", default=None, choices=list(VARIANTS), help="for every setting (default: DEFAULT_PLAN)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="4096 steps, 1 seed, 2 eval episodes: a smoke run")
    parser.add_argument("--no-save", action="store_true", help=f"print only; do not write {OUTPUT.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.seeds, args.eval_episodes = 4096, args.seeds[:1], 2
    torch.set_num_threads(1)  # 64x64 MLPs: more threads only add overhead (and the other core is shared)

    chosen = {name: settings()[name] for name in args.settings}
    plan = {name: args.variants or DEFAULT_PLAN[name] for name in chosen}
    result: dict = {
        "benchmark": NAME,
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "env": args.env,
            "steps": args.steps,
            "seeds": args.seeds,
            "eval": f"{args.eval_episodes} deterministic episodes (mean action, clipped), seeds {EVAL_SEED}+k",
            "hidden": [HIDDEN, HIDDEN],
            "settings": {
                name: {"num_envs": s.num_envs, "ppo": dataclasses.asdict(s.config)} for name, s in chosen.items()
            },
            "variants": {name: VARIANTS[name].doc for name in VARIANTS},
            "plan": plan,
            "sb3_version": __import__("stable_baselines3").__version__,
        },
        "runs": {},
        "table": [],
    }
    started = time.perf_counter()
    with json_stdout():
        for setting_name, setting in chosen.items():
            progress(NAME, f"{setting_name}: lockstep update check")
            result.setdefault("lockstep", {})[setting_name] = lockstep(args.env, setting)
            sb3_cache: dict[tuple[str, int], dict] = {}
            result["runs"][setting_name] = {}
            for variant_name in plan[setting_name]:
                variant = VARIANTS[variant_name]
                clear_config = dataclasses.replace(setting.config, **variant.clear(setting.config))
                kwargs = {**sb3_kwargs(setting.config, setting.num_envs), **variant.sb3(setting.config)}
                clear_runs, sb3_runs = [], []
                for seed in args.seeds:
                    progress(NAME, f"{setting_name} / {variant_name} seed {seed}: CLEAR")
                    clear_runs.append(
                        run_clear(args.env, clear_config, setting.num_envs, args.steps, seed, args.eval_episodes)
                    )
                    key = (json.dumps(kwargs, sort_keys=True), seed)
                    if key not in sb3_cache:
                        progress(NAME, f"{setting_name} / {variant_name} seed {seed}: SB3")
                        sb3_cache[key] = run_sb3(
                            args.env, kwargs, setting.num_envs, args.steps, seed, args.eval_episodes
                        )
                    sb3_runs.append(sb3_cache[key])
                    progress(
                        NAME,
                        f"  CLEAR {clear_runs[-1]['eval_mean']:.1f}  SB3 {sb3_runs[-1]['eval_mean']:.1f}",
                    )
                clear_summary, sb3_summary = summary(clear_runs), summary(sb3_runs)
                result["runs"][setting_name][variant_name] = {
                    "clear_config": dataclasses.asdict(clear_config),
                    "sb3_kwargs": kwargs,
                    "clear": clear_summary,
                    "sb3": sb3_summary,
                }
                result["table"].append(
                    {
                        "setting": setting_name,
                        "variant": variant_name,
                        "clear_mean": clear_summary["mean"],
                        "sb3_mean": sb3_summary["mean"],
                        "clear_per_seed": clear_summary["per_seed"],
                        "sb3_per_seed": sb3_summary["per_seed"],
                        "clear_train_curve_mean": clear_summary["train_curve_mean"],
                        "sb3_train_curve_mean": sb3_summary["train_curve_mean"],
                    }
                )
        result["wall_s"] = time.perf_counter() - started
        emit(result)
    if not args.no_save:
        write_json_atomic(OUTPUT, result)
    return result


if __name__ == "__main__":
    main()
