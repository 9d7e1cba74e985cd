"""Language targets for imitation learning, from the privileged state (SimLingo-style).

- Commentary: why the expert acts as it does (the expert's decision, e.g. braking for a lead vehicle,
  merging, yielding), one sentence.
- VQA: templated question/answer pairs from ground truth (lead vehicle distance, the ego's lane, the
  speed limit, the route command).
"""

from __future__ import annotations

import numpy as np

COMMENTARY = {
    "follow": "Following the lane at a steady speed.",
    "brake for lead": "Braking to keep a safe distance to the vehicle ahead.",
    "slow for limit": "Slowing down for the lower speed limit ahead.",
    "overtake": "Changing lanes to overtake the slower vehicle ahead.",
    "merge": "Merging left because the current lane ends.",
    "exit lane": "Moving right to reach the exit.",
    "wait for gap": "Waiting for a gap before changing lanes.",
    "give way": "Yielding to the crossing traffic before entering the intersection.",
}
VQA_KINDS = ("lead_distance", "lane", "speed_limit", "command")


def commentary(reason: str) -> str:
    return COMMENTARY.get(reason, COMMENTARY["follow"])


def vqa(env, kind: str) -> tuple[str, str]:
    """One templated (question, answer) about the env's current ground truth."""
    ego = env.ego
    if kind == "lead_distance":
        front, _ = env.road.neighbour_vehicles(ego, ego.lane_index)
        question = "How far ahead is the next vehicle in the ego lane?"
        if front is None:
            return question, "There is no vehicle ahead in the ego lane."
        gap = max(ego.lane_distance_to(front) - ego.LENGTH, 0.0)
        return question, f"The next vehicle is {gap:.0f} meters ahead."
    if kind == "lane":
        lanes = len(env.geometry.network.graph[ego.lane_index[0]][ego.lane_index[1]])
        return "Which lane is the ego vehicle in?", f"Lane {ego.lane_index[2] + 1} of {lanes}, counted from the left."
    if kind == "speed_limit":
        limit = env.geometry.speed_limit_at(env.progress)
        return "What is the speed limit?", f"The speed limit is {limit * 3.6:.0f} km/h."
    if kind == "command":
        from clear.envs.drive_env import COMMANDS

        return "What does the route ask for next?", f"The route says: {COMMANDS[env.command()]}."
    raise ValueError(f"unknown VQA kind {kind!r}; choose one of {VQA_KINDS}")


def random_vqa(env, rng: np.random.Generator) -> tuple[str, str]:
    return vqa(env, VQA_KINDS[int(rng.integers(0, len(VQA_KINDS)))])
