"""PPO algorithm pieces against plain reference computations, and end-to-end learning on Pendulum-v1."""

import copy
import math
import time

import pytest
import torch

from clear.config import ConfigError
from clear.models.actor_critic import MLPActorCritic
from clear.rl import (
    Batch,
    PPOConfig,
    RolloutBuffer,
    approx_kl,
    clip_fraction,
    clipped_surrogate_loss,
    compute_gae,
    explained_variance,
    learning_rate,
    ppo_update,
    successor_values,
    train_gym,
    value_loss,
)


# -- GAE --------------------------------------------------------------------------------------------------------
def _reference_gae(rewards, values, terminated, truncated, final_values, last_values, gamma, lam):
    """Explicit per-env, per-step loops over Python floats."""
    T, N = len(rewards), len(rewards[0])
    advantages = [[0.0] * N for _ in range(T)]
    for n in range(N):
        next_advantage = 0.0
        for t in reversed(range(T)):
            if terminated[t][n]:
                successor = 0.0
            elif truncated[t][n]:
                successor = final_values[t][n]
            elif t == T - 1:
                successor = last_values[n]
            else:
                successor = values[t + 1][n]
            delta = rewards[t][n] + gamma * successor - values[t][n]
            if terminated[t][n] or truncated[t][n]:
                next_advantage = delta  # nothing flows back across an episode boundary
            else:
                next_advantage = delta + gamma * lam * next_advantage
            advantages[t][n] = next_advantage
    returns = [[advantages[t][n] + values[t][n] for n in range(N)] for t in range(T)]
    return torch.tensor(advantages), torch.tensor(returns)


def _random_rollout(T=37, N=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(T, N, generator=g)
    values = torch.randn(T, N, generator=g)
    final_values = torch.randn(T, N, generator=g)
    last_values = torch.randn(N, generator=g)
    ends = torch.rand(T, N, generator=g)
    terminated = ends < 0.08
    truncated = ends > 0.92
    truncated[-1, 0] = True  # truncation on the rollout's last step
    terminated[5, 1] = truncated[5, 1] = True  # both flags: termination wins
    return rewards, values, terminated, truncated, final_values, last_values


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0), (0.97, 0.0)])
def test_gae_matches_reference_loops_with_terminations_and_truncations(gamma, lam):
    rewards, values, terminated, truncated, final_values, last_values = _random_rollout()
    assert terminated.any() and truncated.any()
    next_values = successor_values(values, last_values, truncated, final_values)
    advantages, returns = compute_gae(rewards, values, next_values, terminated, truncated, gamma, lam)
    ref_adv, ref_ret = _reference_gae(
        rewards.tolist(),
        values.tolist(),
        terminated.tolist(),
        truncated.tolist(),
        final_values.tolist(),
        last_values.tolist(),
        gamma,
        lam,
    )
    torch.testing.assert_close(advantages, ref_adv, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(returns, ref_ret, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_from_the_final_observation_and_termination_does_not():
    rewards, values = torch.ones(3, 1), torch.zeros(3, 1)
    flags = torch.tensor([[False], [True], [False]])
    final = torch.full((3, 1), 10.0)
    last = torch.zeros(1)
    none = torch.zeros(3, 1, dtype=torch.bool)
    truncated_adv, _ = compute_gae(rewards, values, successor_values(values, last, flags, final), none, flags, 0.5, 1.0)
    terminated_adv, _ = compute_gae(rewards, values, successor_values(values, last, none), flags, none, 0.5, 1.0)
    torch.testing.assert_close(truncated_adv[:, 0], torch.tensor([1 + 0.5 * 6.0, 1 + 0.5 * 10.0, 1.0]))
    torch.testing.assert_close(terminated_adv[:, 0], torch.tensor([1.5, 1.0, 1.0]))
    with pytest.raises(ValueError, match="final_values"):
        successor_values(values, last, flags)


def test_rollout_buffer_flattens_what_it_stored_with_reference_gae():
    rewards, values, terminated, truncated, final_values, last_values = _random_rollout(T=12, N=3, seed=3)
    T, N = rewards.shape
    buffer = RolloutBuffer(T, N, {"features": (4,), "base_plan": (2,)}, act_dim=2)
    obs = torch.randn(T, N, 6)
    actions, logprobs = torch.randn(T, N, 2), torch.randn(T, N)
    for t in range(T):
        buffer.add(
            {"features": obs[t, :, :4], "base_plan": obs[t, :, 4:]},
            actions[t],
            logprobs[t],
            values[t],
            rewards[t],
            terminated[t],
            truncated[t],
        )
        if truncated[t].any():
            buffer.set_final_values(t, truncated[t], final_values[t][truncated[t]])
    assert buffer.full
    with pytest.raises(RuntimeError, match="full"):
        buffer.add(
            {"features": obs[0, :, :4], "base_plan": obs[0, :, 4:]},
            actions[0],
            logprobs[0],
            values[0],
            rewards[0],
            terminated[0],
            truncated[0],
        )
    batch = buffer.finish(last_values, 0.99, 0.95)
    ref_adv, ref_ret = _reference_gae(
        rewards.tolist(),
        values.tolist(),
        terminated.tolist(),
        truncated.tolist(),
        final_values.tolist(),
        last_values.tolist(),
        0.99,
        0.95,
    )
    assert len(batch) == T * N
    torch.testing.assert_close(batch.advantages, ref_adv.reshape(-1), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(batch.returns, ref_ret.reshape(-1), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(batch.obs["features"], obs[..., :4].reshape(-1, 4))
    torch.testing.assert_close(batch.actions, actions.reshape(-1, 2))
    # Minibatches: a permutation of the batch, cut into equal parts.
    seen = torch.cat([mb.logprobs for mb in batch.minibatches(9, torch.Generator().manual_seed(0))])
    torch.testing.assert_close(seen.sort().values, batch.logprobs.sort().values)
    with pytest.raises(ValueError, match="divide"):
        next(batch.minibatches(7))


# -- loss pieces --------------------------------------------------------------------------------------------------
def _loss_data(B=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    logratio = 0.3 * torch.randn(B, generator=g)  # ratios well inside and outside [1 - eps, 1 + eps]
    advantages = torch.randn(B, generator=g)
    old_values, returns = torch.randn(B, generator=g), torch.randn(B, generator=g)
    new_values = old_values + 0.4 * torch.randn(B, generator=g)
    return logratio, advantages, old_values, new_values, returns


def test_loss_pieces_match_reference_formulas():
    logratio, adv, old_v, new_v, ret = _loss_data()
    eps = 0.1
    r = [math.exp(x) for x in logratio.tolist()]
    A, ov, nv, R = adv.tolist(), old_v.tolist(), new_v.tolist(), ret.tolist()
    B = len(r)
    surrogate = -sum(min(r[i] * A[i], min(max(r[i], 1 - eps), 1 + eps) * A[i]) for i in range(B)) / B
    clipped_v = [ov[i] + min(max(nv[i] - ov[i], -eps), eps) for i in range(B)]
    v_clip = 0.5 * sum(max((nv[i] - R[i]) ** 2, (clipped_v[i] - R[i]) ** 2) for i in range(B)) / B
    v_plain = 0.5 * sum((nv[i] - R[i]) ** 2 for i in range(B)) / B
    kl = sum((r[i] - 1) - math.log(r[i]) for i in range(B)) / B
    frac = sum(abs(r[i] - 1) > eps for i in range(B)) / B
    assert 0.2 < frac < 0.9  # the data exercises both branches
    ratio = logratio.exp()
    assert clipped_surrogate_loss(ratio, adv, eps).item() == pytest.approx(surrogate, rel=1e-5)
    assert value_loss(new_v, old_v, ret, eps).item() == pytest.approx(v_clip, rel=1e-5)
    assert value_loss(new_v, old_v, ret, None).item() == pytest.approx(v_plain, rel=1e-5)
    assert approx_kl(logratio).item() == pytest.approx(kl, rel=1e-5)
    assert clip_fraction(ratio, eps).item() == pytest.approx(frac)
    assert explained_variance(ret, ret) == pytest.approx(1.0)
    assert math.isnan(explained_variance(ret, torch.ones_like(ret)))


def _fixed_minibatch(B=64, obs_dim=3, act_dim=2, seed=0):
    torch.manual_seed(seed)
    agent = MLPActorCritic(obs_dim, act_dim, hidden=16)
    obs = torch.randn(B, obs_dim)
    with torch.no_grad():
        actions, logprob, _, value = agent.get_action_and_value(obs)
    logratio, advantages, _, _, returns = _loss_data(B, seed)
    batch = Batch(
        obs=obs,
        actions=actions,
        logprobs=logprob - logratio,  # new - old = logratio at the start
        values=value - 0.4 * torch.randn(B),
        advantages=advantages,
        returns=returns,
    )
    return agent, batch


@pytest.mark.parametrize("clip_value_loss,value_clip", [(True, None), (True, 0.3), (False, None)])
def test_ppo_update_step_matches_reference_loss_and_gradient(clip_value_loss, value_clip):
    """One minibatch, one epoch: the diagnostics and the parameter step equal a hand-built loss's."""
    agent, batch = _fixed_minibatch()
    # Raw scales far from a normalized batch's, so the scale diagnostics can tell raw from normalized.
    batch.advantages, batch.returns = 3.0 * batch.advantages + 2.0, 2.0 * batch.returns + 5.0
    config = PPOConfig(
        total_batch=len(batch),
        minibatch=len(batch),
        epochs=1,
        clip=0.1,
        ent_coef=0.01,
        vf_coef=0.5,
        max_grad_norm=1e9,
        lr=0.1,
        clip_value_loss=clip_value_loss,
        value_clip=value_clip,
    )
    reference = copy.deepcopy(agent)
    v_range = 0.1 if value_clip is None else value_clip  # None: the policy clip, PPO2's convention

    # Reference: the same loss, written out (advantages normalized over the whole minibatch).
    _, new_logprob, entropy, new_value = reference.get_action_and_value(batch.obs, batch.actions)
    logratio = new_logprob - batch.logprobs
    ratio = logratio.exp()
    adv = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
    pg = torch.max(-adv * ratio, -adv * ratio.clamp(0.9, 1.1)).mean()
    if clip_value_loss:
        v_clipped = batch.values + (new_value - batch.values).clamp(-v_range, v_range)
        vl = 0.5 * torch.max((new_value - batch.returns) ** 2, (v_clipped - batch.returns) ** 2).mean()
    else:
        vl = 0.5 * ((new_value - batch.returns) ** 2).mean()
    (pg - 0.01 * entropy.mean() + 0.5 * vl).backward()
    with torch.no_grad():
        for p in reference.parameters():
            p -= 0.1 * p.grad

    stats = ppo_update(agent, torch.optim.SGD(agent.parameters(), lr=0.1), batch, config)
    assert stats["policy_loss"] == pytest.approx(pg.item(), rel=1e-5)
    assert stats["value_loss"] == pytest.approx(vl.item(), rel=1e-5)
    assert stats["entropy"] == pytest.approx(entropy.mean().item(), rel=1e-5)
    assert stats["approx_kl"] == pytest.approx(((ratio - 1) - logratio).mean().item(), rel=1e-4)
    assert stats["clipfrac"] == pytest.approx(((ratio - 1).abs() > 0.1).float().mean().item())
    assert stats["explained_variance"] == pytest.approx(explained_variance(batch.values, batch.returns))
    assert stats["minibatch_steps"] == 1 and stats["early_stopped"] == 0
    # The batch's raw scale: advantages before normalization, values and returns as stored.
    assert stats["advantage_mean"] == pytest.approx(batch.advantages.mean().item(), rel=1e-5)
    assert stats["advantage_std"] == pytest.approx(batch.advantages.std().item(), rel=1e-5)
    assert stats["value_mean"] == pytest.approx(batch.values.mean().item(), rel=1e-5)
    assert stats["return_mean"] == pytest.approx(batch.returns.mean().item(), rel=1e-5)
    assert stats["return_std"] == pytest.approx(batch.returns.std().item(), rel=1e-5)
    for p, q in zip(agent.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_gradient_clipping_bounds_the_step():
    agent, batch = _fixed_minibatch()
    config = PPOConfig(total_batch=len(batch), minibatch=len(batch), epochs=1, max_grad_norm=1e-3, lr=1.0)
    before = [p.detach().clone() for p in agent.parameters()]
    stats = ppo_update(agent, torch.optim.SGD(agent.parameters(), lr=1.0), batch, config)
    step = torch.sqrt(sum(((p - b) ** 2).sum() for p, b in zip(agent.parameters(), before, strict=True)))
    assert stats["grad_norm"] > 1e-3  # reported before clipping
    assert step.item() == pytest.approx(1e-3, rel=1e-3)


def test_minibatch_epochs_target_kl_and_world_size():
    agent, batch = _fixed_minibatch(B=64)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3)
    stats = ppo_update(agent, optimizer, batch, PPOConfig(total_batch=64, minibatch=16, epochs=3))
    assert stats["minibatch_steps"] == 12 and stats["epochs"] == 3
    # The initial ratios already exceed a tiny target KL: stop after the first epoch, on every learner.
    seen = []

    def reduce_mean(x):
        seen.append(x)
        return x

    stats = ppo_update(
        agent,
        optimizer,
        batch,
        PPOConfig(total_batch=64, minibatch=16, epochs=3, target_kl=1e-4),
        reduce_mean=reduce_mean,
    )
    assert stats["epochs"] == 1 and stats["minibatch_steps"] == 4 and stats["early_stopped"] == 1 and len(seen) == 1
    # Global sizes: 4 learners, 256 / 64 global -> each holds 64 and steps on minibatches of 16.
    stats = ppo_update(agent, optimizer, batch, PPOConfig(total_batch=256, minibatch=64, epochs=2), world_size=4)
    assert stats["minibatch_steps"] == 8
    with pytest.raises(ValueError, match="needs 32"):
        ppo_update(agent, optimizer, batch, PPOConfig(total_batch=64, minibatch=16), world_size=2)


@pytest.mark.parametrize(
    "changes,key",
    [
        ({"minibatch": 300}, "minibatch"),
        ({"lr_schedule": "cosine"}, "lr_schedule"),
        ({"gamma": 1.5}, "gamma"),
        ({"clip": 0.0}, "clip"),
        ({"target_kl": -1.0}, "target_kl"),
        ({"value_clip": 0.0}, "value_clip"),
        ({"epochs": 0}, "epochs"),
    ],
)
def test_config_errors_name_the_key(changes, key):
    with pytest.raises(ConfigError, match=f"'{key}'"):
        PPOConfig(**changes).validate()


def test_config_checks_learner_division_and_lr_schedule():
    PPOConfig(total_batch=16384, minibatch=4096).validate(world_size=8)  # the paper's largest rung
    with pytest.raises(ConfigError, match="'total_batch'.*3 learners"):
        PPOConfig(total_batch=1024, minibatch=256).validate(world_size=3)
    linear = PPOConfig(lr=1e-3, lr_schedule="linear")
    assert learning_rate(linear, 0, 10) == pytest.approx(1e-3)
    assert learning_rate(linear, 9, 10) == pytest.approx(1e-4)
    assert learning_rate(PPOConfig(lr=1e-3), 9, 10) == pytest.approx(1e-3)


# -- end to end: Pendulum-v1 --------------------------------------------------------------------------------------
# Verified by hand (2 cores, 1 torch thread, ~15 s a run): seeds 0-7 all cross -400 by ~30k steps and end at
# -53 .. -174 after 65k (no update after the 17th below -320); random play scores about -1100 .. -1350. The
# same run with the advantages' sign flipped ends at about -1760 (seed 0) / -1850 (seed 1), never better than
# its first update. The suite checks seed 0 of both. Pendulum-specific choices (from rl-zoo): gamma 0.9,
# 10 epochs, clip 0.2, no entropy bonus, rewards x 0.1, no value clipping (with it: slower, crosses -400 at
# ~45k). CaRL's driving defaults (3 epochs, clip 0.1, gamma 0.99) do not solve Pendulum in this budget.
PENDULUM = PPOConfig(
    total_batch=2048,
    minibatch=128,
    epochs=10,
    clip=0.2,
    gamma=0.9,
    gae_lambda=0.95,
    ent_coef=0.0,
    lr=1e-3,
    clip_value_loss=False,
)


PENDULUM_THRESHOLD = -400.0  # mean return of the last 10 episodes


def _train_pendulum(seed: int = 0):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: threading only adds overhead
    try:
        start = time.perf_counter()
        history = train_gym("Pendulum-v1", PENDULUM, total_timesteps=65536, num_envs=8, seed=seed, reward_scale=0.1)
        elapsed = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    curve = [round(u["mean_return"]) for u in history.updates]
    print(f"Pendulum-v1 seed {seed}: {elapsed:.0f} s, SPS {history.updates[-1]['sps']:.0f}, return curve {curve}")
    return history, curve


@pytest.mark.slow
def test_ppo_learns_pendulum():
    history, curve = _train_pendulum(seed=0)
    assert len(history.updates) == 32 and history.updates[-1]["global_step"] == 65536
    assert curve[0] < -900  # starts out as bad as random play
    assert history.mean_return(10) >= PENDULUM_THRESHOLD, curve


@pytest.mark.slow
def test_pendulum_threshold_rejects_a_broken_ppo(monkeypatch):
    """The same run with the advantages' sign flipped (a classic bug) must stay below the threshold."""
    import clear.rl.ppo as ppo_module

    normalize = ppo_module.normalize
    monkeypatch.setattr(ppo_module, "normalize", lambda advantages, eps=1e-8: -normalize(advantages, eps))
    history, curve = _train_pendulum(seed=0)
    assert history.mean_return(10) < PENDULUM_THRESHOLD - 500, curve


# -- against SB3's update, written out -------------------------------------------------------------------------
def _sb3_style_update(agent, batch, *, epochs, clip, ent_coef, vf_coef_on_mse, max_grad_norm, lr):
    """stable-baselines3's ``PPO.train()`` on one full-batch minibatch, written out by hand from its source:
    the Gaussian log-density and entropy from their formulas, advantages normalized by the minibatch's mean
    and std (+1e-8), the clipped surrogate, the value loss as the plain MSE (no 0.5: SB3's vf_coef weighs
    twice what CLEAR's does), the entropy bonus, a global grad-norm clip and Adam(eps=1e-5).
    (benchmarks/ppo_vs_sb3_update.py checks ppo_update against SB3 itself, which the test extra lacks.)"""
    optimizer = torch.optim.Adam(agent.parameters(), lr=lr, eps=1e-5)
    clipped = []
    for _ in range(epochs):
        mean = agent.actor_mean(batch.obs)
        log_std = agent.actor_logstd.expand_as(mean)
        z = (batch.actions - mean) / log_std.exp()
        logprob = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(-1)
        value = agent.critic(batch.obs).reshape(-1)
        advantages = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
        ratio = torch.exp(logprob - batch.logprobs)
        clipped.append(float(((ratio - 1).abs() > clip).float().mean()))
        policy_loss = -torch.min(advantages * ratio, advantages * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
        loss = policy_loss - ent_coef * entropy.mean() + vf_coef_on_mse * ((batch.returns - value) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.parameters(), max_grad_norm)
        optimizer.step()
    return clipped


def test_ppo_update_equals_sb3s_update_written_out_on_the_same_batch_and_weights():
    """ppo_update and the written-out SB3 update from the same weights on the same batch give the same
    weights: one minibatch (no shuffling to differ), 3 epochs of Adam, no value clip, CLEAR's vf_coef
    doubled to match SB3's. The same run with vf_coef not doubled, or another clip, must differ."""
    torch.manual_seed(0)
    start = MLPActorCritic(3, 1, hidden=64)
    with torch.no_grad():
        start.actor_logstd.fill_(-0.5)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(256, 3, generator=g)
    with torch.no_grad():
        actions, logprobs, _, values = start.get_action_and_value(obs)
    advantages = torch.randn(256, generator=g)
    # Old log-probs off the start policy, as after a few updates: ratios leave [0.9, 1.1] from the first epoch.
    batch = Batch(
        obs=obs,
        actions=actions,
        logprobs=logprobs + 0.2 * torch.randn(256, generator=g),
        values=values + 0.1 * torch.randn(256, generator=g),
        advantages=advantages,
        returns=advantages + values,
    )
    hparams = dict(ent_coef=0.01, max_grad_norm=0.5, lr=1e-3)
    reference = copy.deepcopy(start)
    clipped = _sb3_style_update(reference, batch, epochs=3, clip=0.1, vf_coef_on_mse=0.5, **hparams)
    expected = reference.state_dict()
    moved = max((expected[k] - v).abs().max().item() for k, v in start.state_dict().items())

    def gap(vf_coef, clip=0.1):
        agent = copy.deepcopy(start)
        config = PPOConfig(
            total_batch=256, minibatch=256, epochs=3, clip=clip, vf_coef=vf_coef, clip_value_loss=False, **hparams
        )
        ppo_update(agent, torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5), batch, config)
        return max((agent.state_dict()[k] - v).abs().max().item() for k, v in expected.items())

    assert moved > 1e-3 and min(clipped) > 0.1  # the update moved the weights, with the clip at work
    assert gap(vf_coef=1.0) < 1e-6
    assert gap(vf_coef=0.5) > 1e-4 and gap(vf_coef=1.0, clip=0.3) > 1e-4  # the comparison can tell a different loss


def test_train_gym_collects_until_the_budget_is_reached_as_sb3_does():
    # SB3's learn() collects rollouts while num_timesteps < total_timesteps: 100 steps of 64 is 2 rollouts.
    # A floor did one update fewer (97 instead of SB3's 98 at 100,000 steps of 1,024).
    config = PPOConfig(total_batch=64, minibatch=32, epochs=1)
    history = train_gym("Pendulum-v1", config, total_timesteps=100, num_envs=2, seed=0)
    assert len(history.updates) == 2 and history.updates[-1]["global_step"] == 128
    assert len(train_gym("Pendulum-v1", config, total_timesteps=64, num_envs=2, seed=0).updates) == 1
    with pytest.raises(ValueError, match="total_timesteps must be at least 1, got 0"):
        train_gym("Pendulum-v1", config, total_timesteps=0, num_envs=2, seed=0)
