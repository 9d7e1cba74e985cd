"""The RL-time policy without Ray: frozen VLA, residual waypoint and direct-control actor-critics acting
on real env observations, and the finetuned-policy checkpoint round trip."""

import pytest
import torch

from clear.config import ConfigError
from clear.envs import make_env
from clear.models.acting import FrozenVLAPolicy, PolicyConfig, build_actor_critic
from clear.models.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from clear.models.policies import BASE_PLAN, FEATURES
from clear.models.policy_checkpoint import load_policy_checkpoint, save_policy_checkpoint
from clear.models.synthetic import tiny_random_vla


@pytest.fixture(scope="module")
def vla_and_tokenizer():
    return tiny_random_vla(seed=0)


def _policy(vla_and_tokenizer, action_space):
    vla, tokenizer = vla_and_tokenizer
    env = make_env(suite="train", action_space=action_space)
    config = PolicyConfig(action_space=action_space, hidden=32)
    agent = build_actor_critic(config, vla.feature_dim, env.config.anchors_x, env.config.lateral_limit,
                               (env.config.min_speed_command, env.config.max_speed_command))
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


def test_policy_checkpoint_round_trip(vla_and_tokenizer, tmp_path):
    policy, env = _policy(vla_and_tokenizer, "waypoint")
    vla, tokenizer = vla_and_tokenizer
    vla_path = save_checkpoint(tmp_path / "vla.pt", vla, tokenizer)
    settings = {k: getattr(env.config, k) for k in ("action_space", "anchors_x", "lateral_limit",
                                                    "min_speed_command", "max_speed_command")}
    path = save_policy_checkpoint(tmp_path / "finetuned.pt", policy.agent, policy.config, settings,
                                  read_checkpoint(vla_path), extra={"samples": 10})
    loaded, payload = load_policy_checkpoint(path)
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
    with pytest.raises(ConfigError, match="policy.residual_lateral"):
        PolicyConfig(residual_lateral=0.0).validate()
    with pytest.raises(ConfigError, match="policy.action_space"):
        PolicyConfig(action_space="steer").validate()
