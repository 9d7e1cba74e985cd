"""PPO (clipped surrogate, GAE) in CleanRL's shape: one update that reads top to bottom.

Roles:
- ``PPOConfig``: the hyperparameters (CaRL's defaults), validated with the offending key in the message.
- ``ppo_update``: normalize advantages -> minibatch epochs -> ratio -> clipped surrogate, (clipped) value
  loss, entropy bonus -> grad clip -> approx_kl / clipfrac -> target-KL early stop -> diagnostics (with
  the batch's raw advantage, value and return scale).
Two loops run this one update: ``clear.rl.learner`` (the finetune stage's DD-PPO learner) and
``clear.rl.gym_trainer.train_gym`` (the serial trainer for gymnasium Box envs and
``clear.models.actor_critic.MLPActorCritic``).

Agent interface (what ``ppo_update`` needs): ``agent(obs, actions) -> (logprob, entropy, value)``, each
(B,), i.e. the agent's ``forward`` evaluates stored actions. Going through ``forward`` (not a custom
method) is what lets a ``DistributedDataParallel``-wrapped agent all-reduce its gradients. Agents also
offer CleanRL's ``get_value`` and ``get_action_and_value`` for acting.

Batch sizes are global: with ``world_size`` learners (DD-PPO) each one holds ``total_batch / world_size``
samples and steps on minibatches of ``minibatch / world_size``; averaging gradients across learners (DDP)
is the caller's job, as is passing ``reduce_mean`` so every learner takes the same early-stop decision
and, for partial batches, knows how many samples each minibatch has across the group.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from clear.config import ConfigError, check
from clear.rl.buffer import Batch, Obs

LR_SCHEDULES = ("constant", "linear")


@dataclass
class PPOConfig:
    """PPO hyperparameters; batch sizes are global (summed over all learners)."""

    total_batch: int = 1024  # samples per update, all learners together (T x N x world_size)
    minibatch: int = 256  # samples per gradient step, all learners together
    epochs: int = 3  # passes over the batch per update (CaRL: 3)
    clip: float = 0.1  # surrogate clip epsilon, also the value clip's range unless value_clip is set (CaRL: 0.1)
    gamma: float = 0.99  # discount
    gae_lambda: float = 0.95  # GAE lambda
    ent_coef: float = 0.01  # entropy bonus coefficient
    vf_coef: float = 0.5  # value loss coefficient, on 0.5 * MSE (SB3's vf_coef is on the MSE: twice this weight)
    max_grad_norm: float = 0.5  # global gradient-norm clip
    lr: float = 3e-4  # Adam learning rate (start value under the linear schedule)
    lr_schedule: str = "constant"  # constant | linear (anneal to 0 over the run's updates)
    # PPO2-style clipped value loss around the rollout's values; the range is absolute, in return units, so
    # at returns of ~100 it holds V far below them (value_mean 18.7 vs return_mean 29 at the last update). Kept
    # on: benchmarks/ppo_core.py (results/benchmarks/ppo_core.json, InvertedPendulum-v5, 100k steps, these
    # defaults, 4 envs, 3 seeds, deterministic eval) scores 888 with it, 188 without, 428 at value_clip=10;
    # SB3 752 with clip_range_vf=0.1, 222 without. The driving reward's returns are O(1) (reward.py).
    clip_value_loss: bool = True
    value_clip: float | None = None  # the value clip's range; None: ``clip`` (PPO2). Scale it with the returns
    target_kl: float | None = None  # stop the update's epochs once the epoch's mean approx_kl exceeds it
    norm_adv: bool = True  # normalize advantages per (learner-local) minibatch, as CleanRL

    def validate(self, world_size: int = 1) -> None:
        """Raise ConfigError naming the first bad key."""
        check(self, "total_batch", "minibatch", "epochs", ge=1)
        if world_size < 1:
            raise ConfigError(f"world_size must be >= 1, got {world_size}")
        if self.total_batch % self.minibatch:
            raise ConfigError(
                f"config key 'minibatch': must divide total_batch {self.total_batch}, got {self.minibatch}"
            )
        if self.total_batch % world_size:
            raise ConfigError(
                f"config key 'total_batch': must be divisible by the {world_size} learners, got {self.total_batch}"
            )
        if self.minibatch % world_size:
            raise ConfigError(
                f"config key 'minibatch': must be divisible by the {world_size} learners, got {self.minibatch}"
            )
        if self.norm_adv and self.minibatch // world_size < 2:
            raise ConfigError(
                "config key 'minibatch': advantage normalization needs >= 2 samples per learner minibatch, "
                f"got {self.minibatch} over {world_size} learner(s)"
            )
        check(self, "clip", gt=0)
        check(self, "gamma", gt=0, le=1)
        check(self, "gae_lambda", ge=0, le=1)
        check(self, "ent_coef", "vf_coef", ge=0)
        check(self, "max_grad_norm", "lr", gt=0)
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"config key 'lr_schedule': must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        for key in ("value_clip", "target_kl"):  # None: off
            if getattr(self, key) is not None:
                check(self, key, gt=0)


def learning_rate(config: PPOConfig, update: int, num_updates: int) -> float:
    """The lr for update ``update`` (0-based) of ``num_updates``: constant, or linear from lr down to lr / N."""
    if config.lr_schedule == "linear":
        return config.lr * (1.0 - update / max(num_updates, 1))
    return config.lr


class ActorCritic(Protocol):
    """What ``ppo_update`` needs from an agent (an ``nn.Module``, possibly DDP-wrapped): the learning side.

    Not an acting policy (``clear.rollout.acting.ActingPolicy``): an acting policy wraps such an agent and
    acts through its ``get_action_and_value`` / ``get_value``; PPO only re-evaluates the stored actions
    through ``forward``, which is all a ``DistributedDataParallel`` wrapper exposes.
    """

    def __call__(self, obs: Obs, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]: ...  # logprob, entropy, value

    def parameters(self) -> Any: ...


# -- loss pieces (pure functions of one minibatch) ---------------------------------------------------------------
def normalize(advantages: Tensor, eps: float = 1e-8) -> Tensor:
    if advantages.numel() < 2:  # a one-sample minibatch (partial batch) has no spread to scale by
        return advantages - advantages.mean()
    return (advantages - advantages.mean()) / (advantages.std() + eps)


def clipped_surrogate_loss(ratio: Tensor, advantages: Tensor, clip: float) -> Tensor:
    """-E[min(r A, clip(r, 1 - eps, 1 + eps) A)], written as CleanRL's max of the negated terms."""
    return torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()


def value_loss(new_values: Tensor, old_values: Tensor, returns: Tensor, clip: float | None) -> Tensor:
    """0.5 E[(V - R)^2]; with ``clip``, the pessimistic max with V clipped to old_values +- clip."""
    unclipped = (new_values - returns) ** 2
    if clip is None:
        return 0.5 * unclipped.mean()
    clipped_values = old_values + torch.clamp(new_values - old_values, -clip, clip)
    return 0.5 * torch.max(unclipped, (clipped_values - returns) ** 2).mean()


def approx_kl(logratio: Tensor) -> Tensor:
    """KL(old || new) estimate E[(r - 1) - log r] (unbiased, >= 0; Schulman's k3)."""
    return ((logratio.exp() - 1) - logratio).mean()


def clip_fraction(ratio: Tensor, clip: float) -> Tensor:
    """Share of samples whose ratio left [1 - clip, 1 + clip]."""
    return ((ratio - 1.0).abs() > clip).float().mean()


def explained_variance(predicted: Tensor, target: Tensor) -> float:
    """1 - Var[target - predicted] / Var[target]; nan when the targets are constant or fewer than 2."""
    if target.numel() < 2:  # a (partial) batch this small has no variance to explain
        return float("nan")
    var_target = target.var()
    if var_target == 0:
        return float("nan")
    return float(1 - (target - predicted).var() / var_target)


# -- the update ---------------------------------------------------------------------------------------------------
def ppo_update(
    agent: ActorCritic,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    config: PPOConfig,
    *,
    world_size: int = 1,
    generator: torch.Generator | None = None,
    reduce_mean: Callable[[Tensor], Tensor] | None = None,
    allow_partial: bool = False,
) -> dict[str, float]:
    """One PPO update on this learner's share of the batch; returns mean diagnostics over the steps done.

    ``batch`` must hold ``total_batch / world_size`` samples. ``reduce_mean`` (e.g. an all-reduce average
    over the learner group) is applied to the early-stop statistic so all learners stop together.

    ``allow_partial`` accepts a smaller batch (trajectories dropped after a simulator crash, a rollout
    preempted as a straggler): each epoch cuts what there is into ``total_batch / minibatch`` near-equal
    minibatches, and minibatch k is one all-reduced step on every learner of the group. It then needs
    ``reduce_mean`` when ``world_size > 1`` (and the same ``allow_partial`` on every learner), to learn
    each minibatch's mean sample count over the group:
    - each learner's mean loss is weighted by ``n_local / mean n``, so DDP's average of the gradients is
      the gradient of the mean loss over every valid sample of the group (a learner with fewer samples
      does not count as much as a full one);
    - a learner whose minibatch is empty runs a zero-loss backward (it joins DDP's all-reduce, adding
      nothing) and takes the same step as the others, with the group's gradient, so replicas stay equal;
    - a minibatch empty on every learner takes no step: Adam on zero gradients would still move the
      weights through its moment estimates.
    """
    config.validate(world_size)
    local_batch = config.total_batch // world_size
    if len(batch) > local_batch or (len(batch) < local_batch and not allow_partial):
        raise ValueError(
            f"batch holds {len(batch)} samples; total_batch {config.total_batch} over "
            f"{world_size} learner(s) needs {local_batch}"
        )
    num_minibatches = config.total_batch // config.minibatch
    # Every epoch cuts the batch the same way (``Batch.split``), so the minibatch sizes are known up front;
    # one all-reduce gives their group means. A full batch (required without allow_partial) has equal
    # sizes on every learner by construction, so it needs no collective.
    local_sizes = torch.tensor(
        [len(part) for part in torch.arange(len(batch)).tensor_split(num_minibatches)], dtype=torch.float64
    )
    mean_sizes = local_sizes
    if allow_partial and world_size > 1:
        if reduce_mean is None:
            raise ValueError(
                "allow_partial with world_size > 1 needs reduce_mean (the learner group's "
                "all-reduce mean) so learners agree on minibatch sizes"
            )
        mean_sizes = reduce_mean(local_sizes)
    value_clip = (config.clip if config.value_clip is None else config.value_clip) if config.clip_value_loss else None
    sums: dict[str, Tensor] = {}
    steps, learned_steps, epochs_done, early_stopped = 0, 0, 0, False

    for _ in range(config.epochs):
        epoch_kl: list[Tensor] = []
        for k, mb in enumerate(batch.split(num_minibatches, generator)):
            if mean_sizes[k] == 0:  # empty on every learner: nothing to learn, and no step (see docstring)
                continue
            new_logprob, entropy, new_value = agent(mb.obs, mb.actions)
            if len(mb) == 0:  # others have samples: join DDP's all-reduce with zero, then take the group's step
                optimizer.zero_grad(set_to_none=True)
                ((new_logprob.sum() + entropy.sum() + new_value.sum()) * 0.0).backward()
                nn.utils.clip_grad_norm_(_parameters(optimizer), config.max_grad_norm)
                optimizer.step()
                steps += 1
                continue
            logratio = new_logprob - mb.logprobs
            ratio = logratio.exp()
            with torch.no_grad():
                kl = approx_kl(logratio)
                stats = {
                    "approx_kl": kl,
                    "old_approx_kl": (-logratio).mean(),
                    "clipfrac": clip_fraction(ratio, config.clip),
                }

            advantages = normalize(mb.advantages) if config.norm_adv else mb.advantages
            pg_loss = clipped_surrogate_loss(ratio, advantages, config.clip)
            v_loss = value_loss(new_value, mb.values, mb.returns, value_clip)
            entropy_mean = entropy.mean()
            loss = pg_loss - config.ent_coef * entropy_mean + config.vf_coef * v_loss
            share = len(mb) / float(mean_sizes[k])  # 1 unless learners hold different sample counts

            optimizer.zero_grad(set_to_none=True)
            (loss * share).backward()
            grad_norm = nn.utils.clip_grad_norm_(_parameters(optimizer), config.max_grad_norm)
            optimizer.step()

            stats.update(
                policy_loss=pg_loss.detach(),
                value_loss=v_loss.detach(),
                entropy=entropy_mean.detach(),
                grad_norm=grad_norm.detach(),
            )
            for key, value in stats.items():
                sums[key] = sums.get(key, 0.0) + value.float()
            epoch_kl.append(kl * len(mb))
            steps += 1
            learned_steps += 1
        epochs_done += 1

        if config.target_kl is not None:
            # The epoch's sample-weighted mean approx_kl over the group: a learner with fewer (or no)
            # samples this epoch must not pull the group's statistic towards its own (or zero).
            kl_sum = torch.stack(epoch_kl).sum() if epoch_kl else torch.zeros(())
            kl_and_count = torch.stack([kl_sum.double(), torch.tensor(float(len(batch)), dtype=torch.float64)])
            if reduce_mean is not None:
                kl_and_count = reduce_mean(kl_and_count)
            mean_kl = kl_and_count[0] / kl_and_count[1].clamp_min(1.0)
            if mean_kl > config.target_kl:
                early_stopped = True
                break

    diagnostics = {key: float(value) / max(learned_steps, 1) for key, value in sums.items()}
    diagnostics.update(
        # The batch's raw scale (this learner's share): returns far from the values, or a value clip small
        # against return_std, show up here before they show up in the return.
        advantage_mean=_mean(batch.advantages),
        advantage_std=_std(batch.advantages),
        value_mean=_mean(batch.values),
        return_mean=_mean(batch.returns),
        return_std=_std(batch.returns),
        explained_variance=explained_variance(batch.values, batch.returns),
        minibatch_steps=float(steps),
        epochs=float(epochs_done),
        early_stopped=float(early_stopped),
        lr=float(optimizer.param_groups[0]["lr"]),
    )
    return diagnostics


def all_reduce_mean(x: Tensor) -> Tensor:
    """The mean of ``x`` over torch.distributed's default process group (a ``reduce_mean`` for ``ppo_update``)."""
    import torch.distributed as dist

    total = x.clone()
    dist.all_reduce(total)
    return total / dist.get_world_size()


def _mean(x: Tensor) -> float:
    return float(x.float().mean()) if x.numel() else float("nan")


def _std(x: Tensor) -> float:
    return float(x.float().std()) if x.numel() > 1 else float("nan")


def _parameters(optimizer: torch.optim.Optimizer) -> list[Tensor]:
    return [p for group in optimizer.param_groups for p in group["params"]]
