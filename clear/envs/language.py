"""Language targets for imitation learning, from the privileged state (SimLingo-style).

- Commentary: why the expert acts as it does (the expert's decision, e.g. braking for a lead vehicle,
  merging, yielding), one sentence.
- VQA: templated question/answer pairs from ground truth (lead vehicle distance, the ego's lane, the
  speed limit, the route command).
"""

from __future__ import annotations

import numpy as np

from clear.envs.privileged import PrivilegedState

COMMENTARY = {
    "follow": "Following the lane at a steady speed.",
    "brake for lead": "Braking to keep a safe distance to the vehicle ahead.",
    "slow for limit": "Slowing down for the lower speed limit ahead.",
    "overtake": "Changing lanes to overtake the slower vehicle ahead.",
    "merge": "Merging left because the current lane ends.",
    "exit lane": "Moving right to reach the exit.",
    "wait for gap": "Waiting for a gap before changing lanes.",
    "give way": "Yielding to the crossing traffic before entering the intersection.",
    # the CARLA route expert's (clear.envs.route_expert)
    "red light": "Stopping at the red light.",
    "amber light": "Stopping because the light is turning red.",
    "stop sign": "Stopping at the stop sign.",
}
VQA_KINDS = ("lead_distance", "lane", "speed_limit", "command")


def commentary(reason: str) -> str:
    return COMMENTARY.get(reason, COMMENTARY["follow"])


def vqa(state: PrivilegedState, kind: str) -> tuple[str, str]:
    """One templated (question, answer) about the current ground truth (any backend's ``privileged_state()``)."""
    if kind == "lead_distance":
        question = "How far ahead is the next vehicle in the ego lane?"
        if state.lead_gap is None:
            return question, "There is no vehicle ahead in the ego lane."
        return question, f"The next vehicle is {max(state.lead_gap, 0.0):.0f} meters ahead."
    if kind == "lane":
        return "Which lane is the ego vehicle in?", f"Lane {state.lane} of {state.lane_count}, counted from the left."
    if kind == "speed_limit":
        return "What is the speed limit?", f"The speed limit is {state.speed_limit * 3.6:.0f} km/h."
    if kind == "command":
        from clear.envs.drive_env import COMMANDS

        return "What does the route ask for next?", f"The route says: {COMMANDS[state.command]}."
    raise ValueError(f"unknown VQA kind {kind!r}; choose one of {VQA_KINDS}")


def random_vqa(state: PrivilegedState, rng: np.random.Generator) -> tuple[str, str]:
    return vqa(state, VQA_KINDS[int(rng.integers(0, len(VQA_KINDS)))])
