"""The one acting protocol: what every driver of a policy calls, from PPO collection to the final tables.

Why one: PPO's collector (``clear.rl.collector``), the episode runner (evaluation, validation, the demo)
and the qualitative video all drive the same policies: the finetuned checkpoint (``FrozenVLAPolicy``),
the IL baseline (the VLA's plan alone, i.e. a zero residual: ``clear.eval.policies.VLAPlanPolicy``), the
privileged expert (``clear.eval.policies.ExpertPolicy``) and the plain Box one (``VectorPolicy``). So a
policy written once acts everywhere, and the numbers of a validation curve and of a final table come
from the same calls.

Per env step, batched over the envs a driver steps together:

1. ``encode(observations) -> features``: raw observations to features, once per step (the frozen VLA's
   forward; what the rollout buffer stores, so PPO epochs never re-run the backbone);
2. ``act(features, deterministic=False) -> (actions, logprobs, values)``, each with the batch dimension
   first: a draw from the policy, or with ``deterministic`` its mean (evaluation and validation drive
   the mean; the log-prob is the mean's under the same distribution). PPO's collector only draws and
   calls ``act(features)``, so a policy that never drives evaluation may leave ``deterministic`` out;
3. ``env_actions(features, actions) -> list``: what each env executes (e.g. the VLA plan plus the
   residual, clipped to the action box).

``value(features) -> V`` of shape (B,) is for bootstrapping: the collector calls it for truncated
episodes and at a rollout's end; the episode runner never does. A policy with no critic (the IL plan,
the expert) returns zeros.

Optional: a policy may declare ``observes = "expert_action"`` (the privileged expert): the episode
runner then hands its ``encode`` each env's ``info["expert_action"]`` in place of the observation, and
resets and steps the pool with ``with_expert=True``. Without it a policy observes the observation.

What PPO *trains* is a different, smaller interface: ``clear.rl.ppo.ActorCritic``, the network that
evaluates stored actions (``agent(obs, actions) -> (logprob, entropy, value)``); an acting policy wraps
one (``FrozenVLAPolicy.agent``) and calls its ``get_action_and_value`` / ``get_value`` to act.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, TypeVar, runtime_checkable

from torch import Tensor

OBSERVES = ("observation", "expert_action")  # what a policy's encode() may be handed

# The features a policy's encode returns and its act / value / env_actions take: a tensor, or a dict of
# them (the VLA's {"features": h_t, "base_plan": u_hat}).
FeaturesT = TypeVar("FeaturesT")


@runtime_checkable
class ActingPolicy(Protocol[FeaturesT]):
    """A policy every driver can act with (see the module docstring; ``observes`` is optional)."""

    def encode(self, observations: Sequence[Any]) -> FeaturesT:
        """Features of raw env observations, batched (what the rollout buffer stores)."""
        ...

    def act(self, features: FeaturesT, deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """(actions, logprobs, values): a draw from the policy, or its mean with ``deterministic``."""
        ...

    def value(self, features: FeaturesT) -> Tensor:
        """V(features), (B,): the bootstrap of truncated episodes and of a rollout's end."""
        ...

    def env_actions(self, features: FeaturesT, actions: Tensor) -> list[Any]:
        """What each env executes for ``actions`` (e.g. the residual added to the VLA plan)."""
        ...


def observes(policy: Any) -> str:
    """What ``policy``'s ``encode`` is handed: its ``observes`` (default "observation"); a ValueError otherwise."""
    found = getattr(policy, "observes", "observation")
    if found not in OBSERVES:
        raise ValueError(f"policy.observes must be one of {OBSERVES}, got {found!r}")
    return found
