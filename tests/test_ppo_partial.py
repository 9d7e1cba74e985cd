"""PPO on partial batches (DD-PPO after a simulator crash or a preempted straggler).

Two properties: a minibatch with no samples anywhere takes no optimizer step (Adam on zero gradients
would still move the weights through its moments), and learners holding different sample counts
all-reduce to the gradient of the mean loss over the union of their samples (two real gloo processes).
"""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.nn.parallel import DistributedDataParallel

from clear.models.actor_critic import MLPActorCritic
from clear.rl import Batch, PPOConfig, ppo_update
from clear.rl.ppo import all_reduce_mean

OBS_DIM, ACT_DIM = 3, 2


def _batch(n: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(n, OBS_DIM, generator=g),
        actions=torch.randn(n, ACT_DIM, generator=g),
        logprobs=torch.randn(n, generator=g) - 2,
        values=torch.randn(n, generator=g),
        advantages=torch.randn(n, generator=g),
        returns=torch.randn(n, generator=g),
    )


def _agent() -> MLPActorCritic:
    torch.manual_seed(0)
    return MLPActorCritic(OBS_DIM, ACT_DIM, hidden=8)


def _weights(agent: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in agent.parameters()]


def test_empty_minibatches_leave_weights_and_adam_state_untouched():
    agent = _agent()
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-2)
    config = PPOConfig(total_batch=32, minibatch=8, epochs=2)
    ppo_update(agent, optimizer, _batch(32, seed=1), config)  # Adam now has non-zero moments
    before, steps_before = _weights(agent), optimizer.state[agent.actor_logstd]["step"].item()

    stats = ppo_update(agent, optimizer, _batch(0, seed=2), config, allow_partial=True)

    assert stats["minibatch_steps"] == 0
    assert optimizer.state[agent.actor_logstd]["step"].item() == steps_before
    for p, b in zip(agent.parameters(), before, strict=True):
        assert torch.equal(p, b)


def test_a_partial_batch_updates_as_if_the_empty_minibatches_were_not_there():
    """One sample in 4 minibatch slots: exactly the update of a 1-sample batch with one slot."""
    agent = _agent()
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-2)
    warm = PPOConfig(total_batch=16, minibatch=4, epochs=1, norm_adv=False)
    ppo_update(agent, optimizer, _batch(16, seed=3), warm)  # non-zero Adam moments, as mid-training
    reference = copy.deepcopy(agent)
    reference_optimizer = torch.optim.Adam(reference.parameters(), lr=1e-2)
    reference_optimizer.load_state_dict(copy.deepcopy(optimizer.state_dict()))  # load shares the moment tensors
    one = _batch(1, seed=4)

    stats = ppo_update(agent, optimizer, one, warm, allow_partial=True)
    ppo_update(reference, reference_optimizer, one, PPOConfig(total_batch=1, minibatch=1, epochs=1, norm_adv=False))

    assert stats["minibatch_steps"] == 1
    for p, q in zip(agent.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_partial_batches_over_several_learners_need_the_group_mean():
    agent = _agent()
    with pytest.raises(ValueError, match="reduce_mean"):
        ppo_update(
            agent,
            torch.optim.Adam(agent.parameters()),
            _batch(3, seed=5),
            PPOConfig(total_batch=16, minibatch=8),
            world_size=2,
            allow_partial=True,
        )


# -- two gloo learners -------------------------------------------------------------------------------------------
CONFIG = PPOConfig(total_batch=16, minibatch=16, epochs=1, norm_adv=False, max_grad_norm=1e9, lr=1e-3)


def _learner(rank: int, world: int, store: str, counts: tuple[int, ...], out: str) -> None:
    """One DDP learner: its own slice of the union batch, one all-reduced step; writes grads and weights."""
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        agent = _agent()
        ddp_agent = DistributedDataParallel(agent)
        optimizer = torch.optim.SGD(agent.parameters(), lr=CONFIG.lr)
        start = sum(counts[:rank])
        mine = _batch(sum(counts), seed=7)[torch.arange(start, start + counts[rank])]
        ppo_update(
            ddp_agent, optimizer, mine, CONFIG, world_size=world, reduce_mean=all_reduce_mean, allow_partial=True
        )
        grads = [p.grad for p in agent.parameters()]
        assert all(g is not None for g in grads), "ppo_update left a parameter without a gradient"
        torch.save(
            {"grads": [g.clone() for g in grads if g is not None], "weights": _weights(agent)},
            Path(out) / f"rank{rank}.pt",
        )
    finally:
        dist.destroy_process_group()


@pytest.mark.timeout(180)
@pytest.mark.parametrize("counts", [(3, 5), (0, 5)])
def test_learners_with_different_sample_counts_all_reduce_to_the_union_gradient(tmp_path, counts):
    mp.spawn(_learner, args=(2, str(tmp_path / "store"), counts, str(tmp_path)), nprocs=2, join=True)

    agent = _agent()
    ppo_update(
        agent,
        torch.optim.SGD(agent.parameters(), lr=CONFIG.lr),
        _batch(sum(counts), seed=7),
        CONFIG,
        allow_partial=True,
    )  # one learner holding the union: the mean loss over every sample
    for rank in range(2):
        result = torch.load(tmp_path / f"rank{rank}.pt")
        for grad, p in zip(result["grads"], agent.parameters(), strict=True):
            torch.testing.assert_close(grad, p.grad, rtol=1e-5, atol=1e-7)
        for weight, p in zip(result["weights"], agent.parameters(), strict=True):  # every replica took the same step
            torch.testing.assert_close(weight, p.detach(), rtol=1e-6, atol=1e-7)
