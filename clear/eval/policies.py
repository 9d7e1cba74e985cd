"""The three policies evaluation drives, behind the one acting protocol, and one loader for them.

Each is a ``clear.rollout.acting.ActingPolicy`` (``encode`` / ``act(deterministic)`` / ``value`` /
``env_actions``). Evaluation always acts with ``deterministic=True`` (the Beta mean).

- ``finetuned``: a finetune checkpoint (``clear-policy/1``, residual or direct control), the
  ``FrozenVLAPolicy`` finetune trained, rebuilt by ``load_policy_checkpoint``.
- ``il``: a pretrain checkpoint (``clear-vla/1``) driving its own plan, i.e. CLEAR with a zero residual
  (``VLAPlanPolicy``). It is a ``FrozenVLAPolicy`` too, so the plan -> command code (phi, the anchor
  interpolation, the clip to the action box) is the code the finetuned residual is added to.
- ``expert``: the privileged expert (``ExpertPolicy``). It declares ``observes = "expert_action"``: the
  runner hands it each env's ``info["expert_action"]`` in place of the observation.

Which kind a file is comes from its ``format`` field; anything else is a ``CheckpointError`` naming it.
Each kind drives in its own action space (``policy_env_config``): the IL plan and the expert in waypoint
space, a finetuned policy in the one it was trained in; every other env setting is the evaluation's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from clear.config import ConfigError, StageInputError
from clear.envs.drive_env import DriveEnvConfig
from clear.models.acting import FrozenVLAPolicy, PolicyConfig, build_actor_critic, resolve_policy_config
from clear.models.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    CheckpointNotFoundError,
    check_vla_payload,
    model_from_payload,
)
from clear.models.policies import BASE_PLAN
from clear.models.policy_checkpoint import POLICY_FORMAT, check_policy_env, load_policy_checkpoint
from clear.rollout.acting import ActingPolicy

EXPERT = "expert"  # the source string of the privileged expert
KINDS = ("il", "finetuned", EXPERT)
# The paper's "Mode" column per kind.
MODES = {"il": "IL", "finetuned": "IL+RL", EXPERT: "privileged"}
DEFAULT_SPEED_HORIZON_S = PolicyConfig().speed_horizon_s  # phi's horizon, finetune's default


@dataclass(frozen=True)
class LoadedPolicy:
    """An acting policy and what the tables need to know about it."""

    policy: ActingPolicy[Any]
    kind: str  # one of KINDS
    source: str  # "expert" or the checkpoint path
    env_config: DriveEnvConfig  # the env it drives in (its action space)
    payload: dict | None = None  # the checkpoint's dict (None for the expert)

    @property
    def mode(self) -> str:
        return MODES[self.kind]

    @property
    def has_vla(self) -> bool:
        return self.kind != EXPERT

    @property
    def action_space(self) -> str:
        return self.env_config.action_space


class VLAPlanPolicy(FrozenVLAPolicy):
    """The IL baseline: the pretrained VLA's plan executed as it is (zero residual, u_wp = clip(u_hat)).

    The residual waypoint agent inside is only the command map (``command``: plan + residual, clipped to
    the env's waypoint box); its networks are never used. ``value`` is 0: the plan has no critic.
    """

    def act(self, features: dict[str, Tensor], deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        plan = features[BASE_PLAN]
        zeros = plan.new_zeros(plan.shape[0])
        return torch.zeros_like(plan), zeros, zeros  # the plan itself: no residual, deterministic or not

    def value(self, features: dict[str, Tensor]) -> Tensor:
        plan = features[BASE_PLAN]
        return plan.new_zeros(plan.shape[0])


class ExpertPolicy:
    """The privileged expert as an acting policy: its features are the expert's actions themselves."""

    observes = "expert_action"  # the runner passes info["expert_action"] instead of the observation

    def encode(self, observations: Sequence[Any]) -> Tensor:
        return torch.as_tensor(np.stack([np.asarray(o, dtype=np.float32).reshape(-1) for o in observations]))

    def act(self, features: Tensor, deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        zeros = features.new_zeros(features.shape[0])
        return features, zeros, zeros  # the expert is deterministic; no log-prob or value to speak of

    def value(self, features: Tensor) -> Tensor:
        return features.new_zeros(features.shape[0])

    def env_actions(self, features: Tensor, actions: Tensor) -> list[np.ndarray]:
        return list(actions.detach().cpu().numpy().astype(np.float32))


def read_source(source: str) -> tuple[str, dict | None]:
    """(kind, checkpoint dict or None for the expert) of a policy source; errors name the file."""
    if source == EXPERT:
        return EXPERT, None
    path = Path(source)
    if not path.is_file():
        raise CheckpointNotFoundError(
            f"policy checkpoint not found: {path}: give '{EXPERT}', a pretrain checkpoint (vla.pt) or a "
            "finetuned policy checkpoint (finetuned.pt)"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unpickling failure (text read as a pickle: KeyError) is one
        detail = (str(error).splitlines() or [""])[0].split(". ")[0][:160]
        raise CheckpointError(
            f"cannot read policy checkpoint {path}: corrupt or not a torch checkpoint "
            f"({type(error).__name__}: {detail}); point to a pretrain vla.pt or a finetuned .pt"
        ) from None
    found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
    if found == CHECKPOINT_FORMAT:
        check_vla_payload(payload, str(path))
        return "il", payload
    if found == POLICY_FORMAT:
        return "finetuned", payload
    raise CheckpointError(
        f"{path} is neither a pretrain VLA checkpoint (format {CHECKPOINT_FORMAT!r}) nor a finetuned policy "
        f"checkpoint ({POLICY_FORMAT!r}): its format is {found!r}; point to the pretrain stage's vla.pt or "
        "the finetune stage's finetuned.pt"
    )


def policy_env_config(kind: str, payload: dict | None, env_config: DriveEnvConfig) -> DriveEnvConfig:
    """``env_config`` in the action space the policy acts in; for the expert on highway-env, without drawing
    the camera image it never looks at (the same episodes, cheaper). Everything else unchanged."""
    if kind == "finetuned":
        assert payload is not None
        action_space = str(payload.get("env", {}).get("action_space", env_config.action_space))
    else:  # the IL plan is a waypoint command; the expert drives the evaluation's default, waypoints
        action_space = "waypoint"
    if kind == EXPERT and env_config.backend == "highway":
        return replace(env_config, action_space=action_space, highway=replace(env_config.highway, camera=False))
    return replace(env_config, action_space=action_space)


def check_source(
    source: str, env_config: DriveEnvConfig, il_speed_horizon_s: float = DEFAULT_SPEED_HORIZON_S
) -> tuple[str, dict | None, DriveEnvConfig]:
    """Everything ``load_acting_policy`` checks, without building a model: (kind, payload, its env).

    Refuses a checkpoint of another kind, a VLA whose camera differs from the env's or whose speed
    waypoints do not cover ``il_speed_horizon_s``, and a finetuned policy trained in an env with other
    driving settings (``check_policy_env``).
    """
    kind, payload = read_source(source)
    env = policy_env_config(kind, payload, env_config)
    if kind == "il":
        assert payload is not None
        image = [payload["config"].get("image_height"), payload["config"].get("image_width")]
        if image != [env.image_height, env.image_width]:
            raise StageInputError(
                f"VLA checkpoint {source} expects {image[0]}x{image[1]} camera images, the env renders "
                f"{env.image_height}x{env.image_width}: drive it with env.image_height={image[0]} "
                f"env.image_width={image[1]}"
            )
        try:  # phi must average a whole number of this VLA's speed-waypoint steps
            resolve_policy_config(_il_config(il_speed_horizon_s), payload["config"], source)
        except ConfigError as error:
            message = str(error).replace("config key 'policy.speed_horizon_s'", "config key 'il_speed_horizon_s'")
            raise ConfigError(message) from None
    elif kind == "finetuned":
        assert payload is not None
        check_policy_env(payload, env, source)
    return kind, payload, env


def load_acting_policy(
    source: str,
    env_config: DriveEnvConfig,
    map_location: str | torch.device = "cpu",
    *,
    il_speed_horizon_s: float = DEFAULT_SPEED_HORIZON_S,
) -> LoadedPolicy:
    """The acting policy of ``source``: "expert", a pretrain ``vla.pt`` (IL row) or a finetuned ``.pt``.

    ``env_config`` is the env evaluation drives (its suite and protocol do not matter here); the policy's
    own action space is put in (``policy_env_config``). ``il_speed_horizon_s``: the horizon phi averages
    the IL plan's speed over, as ``PolicyConfig.speed_horizon_s`` does for a finetuned policy.
    """
    kind, payload, env = check_source(source, env_config, il_speed_horizon_s)
    if kind == EXPERT:
        return LoadedPolicy(ExpertPolicy(), kind, source, env)
    assert payload is not None
    if kind == "finetuned":
        policy, payload = load_policy_checkpoint(source, map_location=map_location, env_config=env)
        return LoadedPolicy(policy, kind, source, env, payload)
    vla, tokenizer, _ = model_from_payload(payload, source, map_location=map_location)
    config = _il_config(il_speed_horizon_s)
    # Only its command map (bounds of the waypoint box) is used; the one-unit networks stay untouched.
    agent = build_actor_critic(
        config, vla.feature_dim, env.anchors_x, env.lateral_limit, (env.min_speed_command, env.max_speed_command)
    ).to(map_location)
    il = VLAPlanPolicy(vla, tokenizer, agent, config, env.anchors_x)
    return LoadedPolicy(il, kind, source, env, payload)


def _il_config(speed_horizon_s: float) -> PolicyConfig:
    return PolicyConfig(action_space="waypoint", hidden=1, layers=1, speed_horizon_s=speed_horizon_s)


def check_policy_rows(policies: dict[str, str | None], baseline: str | None) -> dict[str, str]:
    """The ``policies`` table rows without the null entries, file sources made absolute; ``ConfigError``
    for a label that cannot name metrics and files, or a ``baseline`` that is not one of the rows."""
    from clear.eval.report import LABEL_PATTERN

    rows = {label: source for label, source in policies.items() if source is not None}
    if not rows:
        raise ConfigError("config key 'policies': no policy to evaluate (every entry is null)")
    for label, source in rows.items():
        if not LABEL_PATTERN.match(label):
            raise ConfigError(
                f"config key 'policies.{label}': a label may hold letters, digits, '_', '.', '-' only "
                "(it names metrics and files)"
            )
        if not isinstance(source, str):  # an override like policies.x.y=1 makes a mapping of it
            raise ConfigError(
                f"config key 'policies.{label}': must be a checkpoint path, {EXPERT!r} or null, got {source!r}"
            )
        if source != EXPERT:  # existence is checked at setup: in full.py an earlier stage writes it
            rows[label] = str(Path(source).resolve())
    if baseline is not None and baseline not in rows:
        raise ConfigError(
            f"config key 'baseline': {baseline!r} is not one of the policies {sorted(rows)}; "
            "name the row to compare against, or null"
        )
    return rows


@dataclass(frozen=True)
class CheckedSources:
    """What ``check_sources`` found, per row label."""

    kinds: dict[str, str]  # il | finetuned | expert
    vlas: dict[str, tuple[str, dict]]  # (source, its VLA's checkpoint payload), rows with a VLA only
    envs: dict[str, DriveEnvConfig]  # the env each row drives in (policy_env_config)


def check_sources(policies: dict[str, str], env_config: DriveEnvConfig, il_speed_horizon_s: float) -> CheckedSources:
    """``check_source`` for every row. A refused source names its row as well as its file."""
    checked = CheckedSources({}, {}, {})
    for label, source in policies.items():
        try:
            kind, payload, env = check_source(source, env_config, il_speed_horizon_s)
        except StageInputError as error:
            raise StageInputError(f"policies.{label}: {error}") from None
        checked.kinds[label], checked.envs[label] = kind, env
        if payload is not None:
            checked.vlas[label] = (source, payload["vla"] if kind == "finetuned" else payload)
    return checked
