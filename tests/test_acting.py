"""The RL-time policy without Ray: frozen VLA, residual waypoint and direct-control actor-critics acting
on real env observations, and the finetuned-policy checkpoint round trip."""

import dataclasses

import numpy as np
import pytest
import torch

from clear.config import ConfigError, StageInputError, load_config
from clear.envs import make_env
from clear.models.acting import (
    FORWARD_ROWS,
    FrozenVLAPolicy,
    PolicyConfig,
    VectorPolicy,
    build_actor_critic,
    resolve_policy_config,
)
from clear.models.actor_critic import MLPActorCritic
from clear.models.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from clear.models.policies import BASE_PLAN, FEATURES, base_speed
from clear.models.policy_checkpoint import DRIVING_SETTINGS, load_policy_checkpoint, save_policy_checkpoint
from clear.models.synthetic import save_tiny_random_vla, tiny_random_vla
from clear.models.vla_config import VLAConfig
from clear.rollout.acting import ActingPolicy, observes


@pytest.fixture(scope="module")
def vla_and_tokenizer():
    return tiny_random_vla(seed=0)


def _policy(vla_and_tokenizer, action_space):
    vla, tokenizer = vla_and_tokenizer
    env = make_env(suite="train", action_space=action_space)
    config = PolicyConfig(action_space=action_space, hidden=32)
    agent = build_actor_critic(
        config,
        vla.feature_dim,
        env.config.anchors_x,
        env.config.lateral_limit,
        (env.config.min_speed_command, env.config.max_speed_command),
    )
    return FrozenVLAPolicy(vla, tokenizer, agent, config, env.config.anchors_x), env


@pytest.mark.parametrize("action_space", ["waypoint", "control"])
def test_policy_acts_on_env_observations_with_a_frozen_vla(vla_and_tokenizer, action_space):
    policy, env = _policy(vla_and_tokenizer, action_space)
    assert not any(p.requires_grad for p in policy.vla.parameters())  # backbone frozen during RL
    observations = [env.reset(seed=s)[0] for s in range(3)]
    features = policy.encode(observations)
    assert features[FEATURES].shape == (3, policy.vla.feature_dim) and features[BASE_PLAN].shape == (3, 5)
    assert not features[FEATURES].requires_grad
    actions, logprobs, values = policy.act(features)
    assert actions.shape == (3, 5 if action_space == "waypoint" else 2)
    assert torch.isfinite(logprobs).all() and values.shape == (3,)
    commands = policy.env_actions(features, actions)
    assert all(env.action_space.contains(c) for c in commands)
    env.step(commands[0])  # the env accepts what the policy emits


def test_an_env_gets_the_same_action_bit_for_bit_whatever_it_is_batched_with(vla_and_tokenizer):
    """The evaluate stage reuses a row driven on another pool shape: with fixed-shape forwards, each
    observation's features and deterministic action must not depend on the batch around it."""
    policy, env = _policy(vla_and_tokenizer, "waypoint")
    policy.forward_rows = FORWARD_ROWS  # what the evaluate stage sets
    env.action_space.seed(0)
    observations = []
    for seed in range(11):  # varied scenes, speeds and commands: prompts of different lengths
        obs, _ = env.reset(seed=seed)
        for _ in range(seed % 3):
            obs = env.step(env.action_space.sample())[0]
        observations.append(obs)

    def acted(batch):
        features = policy.encode(batch)
        return features, policy.act(features, deterministic=True)[0]

    features, actions = acted(observations)
    for start, size in ((0, 1), (4, 1), (2, 3), (1, 8), (3, 7), (0, 9)):
        part, part_actions = acted(observations[start : start + size])
        for key in (FEATURES, BASE_PLAN):
            assert torch.equal(part[key], features[key][start : start + size]), (key, start, size)
        assert torch.equal(part_actions, actions[start : start + size]), (start, size)
    threads = torch.get_num_threads()  # nor on the thread count (the evaluate stage acts on 1: acting_threads)
    try:
        torch.set_num_threads(1 if threads > 1 else 2)
        assert torch.equal(policy.encode(observations)[FEATURES], features[FEATURES])
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("action_space", ["waypoint", "control"])
def test_deterministic_actions_are_the_beta_mean(vla_and_tokenizer, action_space):
    policy, env = _policy(vla_and_tokenizer, action_space)
    features = policy.encode([env.reset(seed=s)[0] for s in range(3)])
    torch.manual_seed(0)
    actions, logprobs, values = policy.act(features, deterministic=True)
    # By hand: alpha, beta = 1 + softplus(actor(z)); the Beta mean alpha / (alpha + beta) mapped to the box.
    agent = policy.agent
    with torch.no_grad():
        z = agent.trunk(agent.trunk_input(features))
        alpha, beta = (1.0 + torch.nn.functional.softplus(agent.actor(z))).chunk(2, dim=-1)
    torch.testing.assert_close(actions, agent.low + (agent.high - agent.low) * alpha / (alpha + beta))
    logprob_of_mean, _, value = agent(features, actions)  # ppo_update's interface, on the stored action
    torch.testing.assert_close(logprobs, logprob_of_mean)
    torch.testing.assert_close(values, value)
    again = policy.act(features, deterministic=True)
    assert all(torch.equal(a, b) for a, b in zip((actions, logprobs, values), again, strict=True))
    sampled, sampled_logprobs, sampled_values = policy.act(features)
    assert (sampled - actions).abs().max() > 1e-3  # a draw from Beta(~5, ~5) is not its mean
    assert not torch.equal(sampled_logprobs, logprobs)
    torch.testing.assert_close(sampled_values, values)  # V does not depend on the action
    assert all(env.action_space.contains(c) for c in policy.env_actions(features, actions))


def test_vector_policy_deterministic_actions_are_the_gaussian_mean():
    torch.manual_seed(0)
    policy = VectorPolicy(MLPActorCritic(3, 2), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    features = policy.encode([np.array([0.1, -0.2, 0.3]), np.array([1.0, 0.5, -0.5])])
    actions, logprobs, _ = policy.act(features, deterministic=True)
    torch.testing.assert_close(actions, policy.agent.actor_mean(features))
    torch.testing.assert_close(logprobs, policy.agent(features, actions)[0])
    assert torch.equal(policy.act(features, deterministic=True)[0], actions)
    assert not torch.allclose(policy.act(features)[0], actions)  # std 1 at init: a sample is not the mean


def test_every_policy_is_an_acting_policy(vla_and_tokenizer):
    from clear.eval.policies import ExpertPolicy, VLAPlanPolicy

    frozen, env = _policy(vla_and_tokenizer, "waypoint")
    vla, tokenizer = vla_and_tokenizer
    plan = VLAPlanPolicy(vla, tokenizer, frozen.agent, frozen.config, env.config.anchors_x)
    vector = VectorPolicy(MLPActorCritic(3, 2), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    for policy in (frozen, _policy(vla_and_tokenizer, "control")[0], plan, ExpertPolicy(), vector):
        assert isinstance(policy, ActingPolicy), type(policy).__name__
    assert observes(ExpertPolicy()) == "expert_action" and observes(frozen) == "observation"


def test_policy_checkpoint_round_trip(vla_and_tokenizer, tmp_path):
    policy, env = _policy(vla_and_tokenizer, "waypoint")
    vla, tokenizer = vla_and_tokenizer
    vla_path = save_checkpoint(tmp_path / "vla.pt", vla, tokenizer)
    settings = {k: getattr(env.config, k) for k in (*DRIVING_SETTINGS, "suite")}
    path = save_policy_checkpoint(
        tmp_path / "finetuned.pt",
        policy.agent,
        policy.config,
        settings,
        read_checkpoint(vla_path),
        extra={"samples": 10},
    )
    loaded, payload = load_policy_checkpoint(path, env_config=env.config)
    assert payload["policy_config"]["speed_dt"] == 0.25  # stored resolved, from the VLA
    assert payload["extra"] == {"samples": 10}
    obs = [env.reset(seed=0)[0]]
    a, b = policy.encode(obs), loaded.encode(obs)
    torch.testing.assert_close(a[FEATURES], b[FEATURES])
    torch.testing.assert_close(policy.agent.get_value(a), loaded.agent.get_value(b))
    with pytest.raises(CheckpointError, match="not a policy checkpoint"):
        load_policy_checkpoint(vla_path)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_policy_checkpoint(tmp_path / "missing.pt")


def test_bad_policy_config_names_the_key():
    with pytest.raises(ConfigError, match=r"config key 'policy.residual_lateral': must be > 0, got 0.0"):
        PolicyConfig(residual_lateral=0.0).validate()
    with pytest.raises(ConfigError, match=r"config key 'policy.action_space': must be .*, got 'steer'"):
        PolicyConfig(action_space="steer").validate()
    with pytest.raises(ConfigError, match=r"config key 'policy.init_concentration': must be > 1, got 1.0"):
        PolicyConfig(init_concentration=1.0).validate()
    PolicyConfig(speed_dt=None).validate()  # None: the VLA checkpoint's spacing


def test_speed_dt_comes_from_the_vla_and_a_mismatch_names_the_key():
    vla_config = VLAConfig(speed_waypoint_dt=0.5, num_speed_waypoints=6)  # 3 s at 0.5 s
    resolved = resolve_policy_config(PolicyConfig(), vla_config, "vla.pt")
    assert resolved.speed_dt == 0.5 and resolved.speed_horizon_s == 1.0
    assert resolve_policy_config(PolicyConfig(speed_dt=0.5), vla_config, "vla.pt").speed_dt == 0.5
    with pytest.raises(ConfigError, match=r"config key 'policy.speed_dt': 0.25 s differs .* 0.5 s .* vla.pt"):
        resolve_policy_config(PolicyConfig(speed_dt=0.25), vla_config, "vla.pt")
    with pytest.raises(ConfigError, match="config key 'policy.speed_horizon_s'"):  # beyond the 3 s it predicts
        resolve_policy_config(PolicyConfig(speed_horizon_s=4.0), vla_config, "vla.pt")
    with pytest.raises(ConfigError, match="config key 'policy.speed_horizon_s'"):  # not whole 0.5 s steps
        resolve_policy_config(PolicyConfig(speed_horizon_s=0.75), vla_config, "vla.pt")
    # A checkpoint's dict works too; one saved before the key existed reads the historical default.
    assert resolve_policy_config(PolicyConfig(), {"preset": "tiny"}, "old.pt").speed_dt == 0.25


def test_frozen_policy_reads_the_plan_at_the_vla_s_waypoint_spacing():
    torch.manual_seed(0)
    from clear.models.vla import build_vla
    from clear.models.vla_backbone import build_tokenizer

    config = VLAConfig(speed_waypoint_dt=0.5, num_speed_waypoints=6)
    tokenizer = build_tokenizer(config, ["Follow the lane."])
    vla = build_vla(config, tokenizer)
    env = make_env(suite="train")
    agent = build_actor_critic(
        PolicyConfig(hidden=16),
        vla.feature_dim,
        env.config.anchors_x,
        env.config.lateral_limit,
        (env.config.min_speed_command, env.config.max_speed_command),
    )
    policy = FrozenVLAPolicy(vla, tokenizer, agent, PolicyConfig(hidden=16), env.config.anchors_x)
    assert policy.config.speed_dt == 0.5
    obs = [env.reset(seed=0)[0]]
    plan = vla.plan(obs, tokenizer)
    expected = base_speed(plan.speed, 0.5, 1.0)  # 2 steps of 0.5 s, not 4 of a default 0.25 s
    torch.testing.assert_close(policy.encode(obs)[BASE_PLAN][:, -1], expected)
    with pytest.raises(ConfigError, match="policy.speed_dt"):
        FrozenVLAPolicy(vla, tokenizer, agent, PolicyConfig(hidden=16, speed_dt=0.25), env.config.anchors_x)


def test_finetune_refuses_a_policy_speed_dt_the_vla_was_not_trained_with(tmp_path, monkeypatch):
    import pipelines.finetune as finetune

    checkpoint = save_tiny_random_vla(tmp_path / "vla.pt")
    monkeypatch.setattr(finetune, "connect", lambda *a, **k: pytest.fail("Ray started before the check"))
    config = load_config(
        finetune.FinetuneConfig,
        finetune.DEFAULT_CONFIG,
        [f"pretrain_checkpoint={checkpoint}", f"runs_root={tmp_path / 'runs'}", "policy.speed_dt=0.5"],
    )
    with pytest.raises(ConfigError, match="config key 'policy.speed_dt'.*vla.pt"):
        finetune.FinetuneRecipe(config).validate()


def _saved_policy(vla_and_tokenizer, tmp_path):
    policy, env = _policy(vla_and_tokenizer, "waypoint")
    vla, tokenizer = vla_and_tokenizer
    vla_path = save_checkpoint(tmp_path / "vla.pt", vla, tokenizer)
    settings = {k: getattr(env.config, k) for k in (*DRIVING_SETTINGS, "suite")}
    return save_policy_checkpoint(
        tmp_path / "finetuned.pt", policy.agent, policy.config, settings, read_checkpoint(vla_path)
    ), env


@pytest.mark.parametrize(
    "change",
    [
        {"action_space": "control"},
        {"anchors_x": [4.0, 8.0, 12.0, 16.0]},
        {"lateral_limit": 3.0},
        {"max_speed_command": 10.0},
        {"image_width": 64},
        {"policy_frequency": 10},
    ],
)
def test_policy_checkpoint_refuses_an_env_with_other_settings(vla_and_tokenizer, tmp_path, change):
    path, env = _saved_policy(vla_and_tokenizer, tmp_path)
    other = dataclasses.replace(env.config, **change)
    key = next(iter(change))
    with pytest.raises(
        StageInputError,
        match=rf"finetuned.pt was trained in an env with other settings: {key}="
        rf".*drive it with env.{key}=",
    ):
        load_policy_checkpoint(path, env_config=other)
    # Another suite (held-out evaluation) is what a trained policy is for: accepted.
    load_policy_checkpoint(path, env_config=dataclasses.replace(env.config, suite="bench2drive"))


def test_policy_checkpoint_without_recorded_env_settings_is_refused(vla_and_tokenizer, tmp_path):
    policy, env = _policy(vla_and_tokenizer, "waypoint")
    vla, tokenizer = vla_and_tokenizer
    path = save_policy_checkpoint(
        tmp_path / "old.pt",
        policy.agent,
        policy.config,
        {"anchors_x": [5.0]},
        read_checkpoint(save_checkpoint(tmp_path / "vla.pt", vla, tokenizer)),
    )
    with pytest.raises(StageInputError, match="old.pt does not record the env settings"):
        load_policy_checkpoint(path, env_config=env.config)
