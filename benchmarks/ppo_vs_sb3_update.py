"""One PPO update, CLEAR's ``ppo_update`` vs stable-baselines3's ``PPO.train()``: the same weights after it.

SB3 collects its first rollout on Pendulum-v1 (4 envs x 64 steps); a ``train()`` override snapshots the
rollout and the policy's weights before and after SB3's update. ``ppo_update`` then starts from the same
weights on the same rollout: one minibatch of 256 (no shuffling to differ), 3 epochs of Adam, no value
clip. SB3's value loss has no 0.5, so CLEAR's vf_coef is doubled to match; the same update with vf_coef
not doubled must differ (the comparison can tell a different loss). The test suite checks the same
update against a written-out copy of SB3's loss (tests/test_ppo.py), since SB3 is only in the bench extra.

    .venv/bin/pip install -e ".[test,bench]" && .venv/bin/python benchmarks/ppo_vs_sb3_update.py
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import copy  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402
from _ppo_core_runs import SB3_NAMES  # noqa: E402

from clear.benchmarking import emit, json_stdout  # noqa: E402
from clear.models.actor_critic import MLPActorCritic  # noqa: E402
from clear.rl import Batch, PPOConfig, ppo_update  # noqa: E402

NAME = "ppo_vs_sb3_update"
SAMPLES = 256  # 4 envs x 64 steps: SB3's first rollout, one minibatch
HPARAMS: dict[str, Any] = dict(gamma=0.99, gae_lambda=0.95, ent_coef=0.01, max_grad_norm=0.5)


def sb3_first_update() -> dict[str, Any]:
    """SB3's first rollout and its policy weights before and after its first ``train()``."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    snapshot: dict[str, Any] = {}

    class FirstUpdate(sb3.PPO):
        def train(self) -> None:
            if not snapshot:
                snapshot.update(
                    rollout=copy.deepcopy(self.rollout_buffer), before=copy.deepcopy(self.policy.state_dict())
                )
                super().train()
                snapshot["after"] = copy.deepcopy(self.policy.state_dict())

    model = FirstUpdate(
        "MlpPolicy",
        make_vec_env("Pendulum-v1", n_envs=4, seed=0),
        n_steps=64,
        batch_size=SAMPLES,
        n_epochs=3,
        clip_range=0.1,
        vf_coef=0.5,
        learning_rate=1e-3,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.Tanh},
        **HPARAMS,
    )
    model.learn(total_timesteps=SAMPLES)
    return snapshot


def ours(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """An SB3 policy state dict under CLEAR's MLPActorCritic names."""
    mapped = {f"{a}.{p}": state[f"{b}.{p}"] for a, b in SB3_NAMES.items() for p in ("weight", "bias")}
    return {**mapped, "actor_logstd": state["log_std"].reshape(1, -1)}


def main() -> dict[str, Any]:
    torch.set_num_threads(1)
    snapshot = sb3_first_update()
    rollout = snapshot["rollout"]

    def flat(x: Any) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32).reshape(SAMPLES, -1).squeeze(-1)

    batch = Batch(
        obs=flat(rollout.observations),
        actions=flat(rollout.actions).reshape(SAMPLES, 1),
        logprobs=flat(rollout.log_probs),
        values=flat(rollout.values),
        advantages=flat(rollout.advantages),
        returns=flat(rollout.returns),
    )
    expected = ours(snapshot["after"])
    moved = max((expected[k] - v).abs().max().item() for k, v in ours(snapshot["before"]).items())

    def gap(vf_coef: float) -> float:
        agent = MLPActorCritic(3, 1, hidden=64)
        agent.load_state_dict(ours(snapshot["before"]))
        config = PPOConfig(
            total_batch=SAMPLES,
            minibatch=SAMPLES,
            epochs=3,
            clip=0.1,
            vf_coef=vf_coef,
            lr=1e-3,
            clip_value_loss=False,
            **HPARAMS,
        )
        ppo_update(agent, torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5), batch, config)
        return max((agent.state_dict()[k] - v).abs().max().item() for k, v in expected.items())

    same, different = gap(vf_coef=1.0), gap(vf_coef=0.5)
    return {
        "benchmark": NAME,
        "setup": {"env": "Pendulum-v1", "samples": SAMPLES, "epochs": 3, "clip": 0.1, "lr": 1e-3, **HPARAMS},
        "sb3_moved_weights_by": moved,
        "max_weight_gap_vf_coef_doubled": same,
        "max_weight_gap_vf_coef_not_doubled": different,
        "equal": moved > 1e-3 and same < 1e-6 and different > 1e-4,
    }


if __name__ == "__main__":
    with json_stdout():
        result = main()
        emit(result)
    raise SystemExit(0 if result["equal"] else 1)
