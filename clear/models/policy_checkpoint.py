"""Finetuned-policy checkpoints: the RL actor-critic plus the frozen VLA it acts on, in one file.

Self-describing (nanoGPT style), ``torch.load(weights_only=True)``-loadable, written atomically:

    {"format": "clear-policy/1", "policy_config": PolicyConfig dict, "env": the driving-env settings
     the policy was trained with (anchors, bounds, action space), "policy_state": actor-critic tensors,
     "vla": the pretrain checkpoint's own payload (clear-vla/1), "extra": counters (samples, updates)}

``load_policy_checkpoint`` rebuilds everything needed to drive: VLA, tokenizer, actor-critic and a
``FrozenVLAPolicy`` around them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from clear.atomic import atomic_output
from clear.config import to_dict
from clear.models.acting import FrozenVLAPolicy, PolicyConfig, build_actor_critic
from clear.models.checkpoint import CheckpointError, _check_plain, check_vla_payload, load_payload, model_from_payload

POLICY_FORMAT = "clear-policy/1"


def save_policy_checkpoint(path: str | Path, agent: nn.Module, policy_config: PolicyConfig, env_settings: dict,
                           vla_payload: dict, extra: dict | None = None) -> Path:
    """Write the finetuned policy atomically; ``vla_payload`` is ``read_checkpoint(pretrain_path)``."""
    check_vla_payload(vla_payload, "vla_payload")
    extra = dict(extra or {})
    _check_plain(extra, "extra")
    _check_plain(env_settings, "env")
    payload = {"format": POLICY_FORMAT, "policy_config": to_dict(policy_config), "env": dict(env_settings),
               "policy_state": {k: v.detach().cpu() for k, v in agent.state_dict().items()},
               "vla": vla_payload, "extra": extra}
    with atomic_output(path) as tmp, open(tmp, "wb") as handle:
        torch.save(payload, handle)
        handle.flush()
        os.fsync(handle.fileno())
    return Path(path)


def read_policy_checkpoint(path: str | Path) -> dict[str, Any]:
    return load_payload(path, POLICY_FORMAT, "policy")


def load_policy_checkpoint(path: str | Path, pretrained_path: str | None = None,
                           map_location: str | torch.device = "cpu") -> tuple[FrozenVLAPolicy, dict]:
    """(policy ready to act, payload); the VLA is rebuilt from the payload it carries."""
    payload = read_policy_checkpoint(path)
    vla, tokenizer, _ = model_from_payload(payload["vla"], f"{path} (its VLA)", pretrained_path, map_location)
    config = PolicyConfig(**payload["policy_config"])
    env = payload["env"]
    agent = build_actor_critic(config, vla.feature_dim, env["anchors_x"], env["lateral_limit"],
                               (env["min_speed_command"], env["max_speed_command"]))
    try:
        agent.load_state_dict(payload["policy_state"])
    except RuntimeError as error:
        raise CheckpointError(f"policy checkpoint {path}: weights do not fit the stored policy_config "
                              f"({str(error).splitlines()[0]})") from None
    agent.to(map_location).eval()
    return FrozenVLAPolicy(vla, tokenizer, agent, config, env["anchors_x"]), payload
