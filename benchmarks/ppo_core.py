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
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import copy  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from clear.atomic import write_json_atomic  # noqa: E402
from clear.benchmarking import core_seconds, emit, json_stdout, machine_info, progress  # noqa: E402
from clear.rl import PPOConfig, train_gym  # noqa: E402

NAME = "ppo_core"
ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "results" / "benchmarks" / "ppo_core.json"
FINETUNE_YAML = ROOT / "pipelines" / "configs" / "finetune.yaml"
EVAL_SEED = 10_000
HIDDEN = 64
CURVE_BINS = 10
SB3_POLICY = {"net_arch": {"pi": [HIDDEN, HIDDEN], "vf": [HIDDEN, HIDDEN]}, "activation_fn": torch.nn.Tanh}


@dataclass
class Setting:
    """The hyperparameters both sides share, in CLEAR's names, and the number of envs."""

    config: PPOConfig
    num_envs: int


def _finetune_ppo() -> PPOConfig:
    """The finetune default's PPO section over ``PPOConfig()``'s defaults (read, so it cannot drift)."""
    section = OmegaConf.load(FINETUNE_YAML).ppo
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PPOConfig), section))  # type: ignore[return-value]


def settings() -> dict[str, Setting]:
    sb3 = PPOConfig(
        total_batch=2048, minibatch=64, epochs=10, clip=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, lr=3e-4
    )
    return {
        "clear_defaults": Setting(PPOConfig(), 4),
        "finetune_hparams": Setting(_finetune_ppo(), 8),
        "sb3_defaults": Setting(sb3, 1),
    }


@dataclass
class Variant:
    """One change, on one side; ``clear`` / ``sb3`` map the setting's shared config to that side's settings."""

    doc: str
    clear: Callable[[PPOConfig], dict[str, Any]] = field(default=lambda c: {})
    sb3: Callable[[PPOConfig], dict[str, Any]] = field(default=lambda c: {})


# Each variant's CLEAR side names its value clip explicitly, so the table does not change meaning when
# PPOConfig's default does.
VARIANTS: dict[str, Variant] = {
    "value_clip_clear_only": Variant(
        "CLEAR with its default value clip of +-clip (absolute, on unscaled returns); SB3 as shipped "
        "(clip_range_vf=None): the comparison the issue made",
        clear=lambda c: {"clip_value_loss": True, "value_clip": None},
    ),
    "value_clip_both": Variant(
        "a value clip of +-clip on both sides (SB3 clip_range_vf=clip; SB3 uses the clipped prediction "
        "alone, CLEAR PPO2's max of clipped and unclipped: either moves V at most ~clip per update)",
        clear=lambda c: {"clip_value_loss": True, "value_clip": None},
        sb3=lambda c: {"clip_range_vf": c.clip},
    ),
    "no_value_clip": Variant(
        "no value clip on either side (SB3's default)",
        clear=lambda c: {"clip_value_loss": False},
    ),
    "no_value_clip_sb3_vf_weight": Variant(
        "no value clip; CLEAR's vf_coef doubled so its value-loss weight equals SB3's (SB3: no 0.5 in the MSE)",
        clear=lambda c: {"clip_value_loss": False, "vf_coef": 2 * c.vf_coef},
    ),
    "value_clip_10": Variant(
        "CLEAR with a value clip of +-10 (value_clip=10: about a tenth of this task's return scale); SB3 as shipped",
        clear=lambda c: {"clip_value_loss": True, "value_clip": 10.0},
    ),
}
ALL_STEPS = ["value_clip_clear_only", "value_clip_both", "no_value_clip", "no_value_clip_sb3_vf_weight"]
# What the default invocation runs per setting (``--variants`` replaces it for every setting). sb3_defaults
# takes 10 epochs of minibatch 64, about 3.5x the others' CPU time per run, so only the fully matched
# variant there: the default invocation then stays near 25 min on one idle core.
DEFAULT_PLAN = {
    "clear_defaults": ALL_STEPS,
    "finetune_hparams": ALL_STEPS,
    "sb3_defaults": ["no_value_clip_sb3_vf_weight"],
}


def sb3_kwargs(config: PPOConfig, num_envs: int) -> dict[str, Any]:
    """``config`` in SB3's names (clip_range_vf None, SB3's default, unless a variant sets it)."""
    if config.lr_schedule != "constant":
        raise SystemExit(f"{NAME}: lr_schedule {config.lr_schedule!r} has no SB3 mapping here")
    return {
        "n_steps": config.total_batch // num_envs,
        "batch_size": config.minibatch,
        "n_epochs": config.epochs,
        "gamma": config.gamma,
        "gae_lambda": config.gae_lambda,
        "clip_range": config.clip,
        "clip_range_vf": None,
        "normalize_advantage": config.norm_adv,
        "ent_coef": config.ent_coef,
        "vf_coef": config.vf_coef,
        "max_grad_norm": config.max_grad_norm,
        "learning_rate": config.lr,
        "target_kl": config.target_kl,
    }


def evaluate(env_id: str, act: Callable[[np.ndarray], np.ndarray], episodes: int) -> list[float]:
    """Undiscounted returns of ``episodes`` deterministic episodes, env k seeded EVAL_SEED + k."""
    env = gym.make(env_id)
    low, high = env.action_space.low, env.action_space.high
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + k)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.clip(act(obs), low, high))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


def learning_curve(episodes: list[tuple[int, float]], steps: int, bins: int = CURVE_BINS) -> list[float | None]:
    """Mean return of the training episodes that ended in each of ``bins`` equal slices of the budget."""
    slices: list[list[float]] = [[] for _ in range(bins)]
    for step, ret in episodes:
        slices[min((step - 1) * bins // steps, bins - 1)].append(ret)
    return [float(np.mean(s)) if s else None for s in slices]


def curve_mean(curve: list[float | None]) -> float:
    """The curve's mean over the slices that saw an episode: how early a run got good, not only whether."""
    seen = [x for x in curve if x is not None]
    return float(np.mean(seen)) if seen else float("nan")


def run_clear(env_id: str, config: PPOConfig, num_envs: int, steps: int, seed: int, episodes: int) -> dict:
    started, cpu = time.perf_counter(), core_seconds()
    history = train_gym(env_id, config, steps, num_envs=num_envs, seed=seed, hidden=HIDDEN)
    train_s, train_core_s = time.perf_counter() - started, core_seconds() - cpu
    agent = history.agent

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return agent.actor_mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    returns = evaluate(env_id, act, episodes)
    last = history.updates[-1]
    curve = learning_curve([(step, ret) for step, ret, _ in history.episodes], steps)
    return {
        "eval_mean": float(np.mean(returns)),
        "eval_returns": returns,
        "train_last10": history.mean_return(10),
        "train_curve": curve,
        "train_curve_mean": curve_mean(curve),
        "train_s": train_s,
        "train_core_s": train_core_s,  # CPU time: the wall time an idle core would take
        # Why a run trails: the critic's fit and its scale against the returns' at the last update.
        "last_update": {
            key: last[key]
            for key in ("explained_variance", "value_mean", "return_mean", "return_std", "value_loss", "approx_kl")
        },
    }


def run_sb3(env_id: str, kwargs: dict[str, Any], num_envs: int, steps: int, seed: int, episodes: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    finished: list[tuple[int, float]] = []  # (global step, return), as train_gym's history.episodes

    class RecordEpisodes(BaseCallback):
        def _on_step(self) -> bool:
            finished.extend(
                (self.num_timesteps, info["episode"]["r"]) for info in self.locals["infos"] if "episode" in info
            )
            return True

    started, cpu = time.perf_counter(), core_seconds()
    envs = make_vec_env(env_id, n_envs=num_envs, seed=seed)
    model = PPO(
        "MlpPolicy",
        envs,
        device="cpu",
        seed=seed,
        policy_kwargs=SB3_POLICY,
        **kwargs,
    )
    model.learn(total_timesteps=steps, callback=RecordEpisodes())
    train_s, train_core_s = time.perf_counter() - started, core_seconds() - cpu
    envs.close()

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    returns = evaluate(env_id, act, episodes)
    recent = [ret for _, ret in finished[-10:]]
    curve = learning_curve(finished, steps)
    return {
        "eval_mean": float(np.mean(returns)),
        "eval_returns": returns,
        "train_last10": float(np.mean(recent)) if recent else float("nan"),
        "train_curve": curve,
        "train_curve_mean": curve_mean(curve),
        "train_s": train_s,
        "train_core_s": train_core_s,  # CPU time: the wall time an idle core would take
    }


# SB3's ActorCriticPolicy parameter -> MLPActorCritic's (same shapes; log_std is (act_dim,) there).
SB3_NAMES = {
    "actor_mean.0": "mlp_extractor.policy_net.0",
    "actor_mean.2": "mlp_extractor.policy_net.2",
    "actor_mean.4": "action_net",
    "critic.0": "mlp_extractor.value_net.0",
    "critic.2": "mlp_extractor.value_net.2",
    "critic.4": "value_net",
}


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
