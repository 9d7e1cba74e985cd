"""The paper's reward (after CaRL): r_t = delta RC_t * prod_i p_t^i - P.

delta RC_t is the route completion gained this step (a fraction of the route, so a full clean route sums
to 1); it counts only on route lanes. Each soft penalty p^i in [floor, 1] scales the progress down:
speeding over the posted limit, time-to-collision below a threshold, distance from the lane centre and
discomfort. P is the terminal penalty on collision and on leaving the road, which also end the episode.

``progress: distance`` (a deviation from the paper, off by default) replaces delta RC_t by the metres
gained over ``progress_reference_m``. Why it is there: with delta RC a metre is worth 1 / route length, so
one 0.2 s step at the route's speed limit earns 0.0029 on the median longest6 route (1,778 m, ~26 m/s)
and 0.012 on the median training route (358 m, ~21 m/s) against the same P. On long routes a crash then
costs ~345 steps of progress, so the policy is pushed hardest towards caution exactly where IL already
times out (results/rl_diagnosis.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clear.config import ConfigError, check

PROGRESS_TERMS = ("route", "distance")


@dataclass
class RewardConfig:
    """Weights of the CaRL-style reward."""

    terminal_penalty: float = 1.0  # P, subtracted on collision / off-road
    speeding_range: float = 8.0  # m/s over the limit at which the speeding factor hits its floor
    speeding_floor: float = 0.0
    ttc_threshold: float = 2.0  # s; a closer time-to-collision with the lead triggers the TTC factor
    ttc_floor: float = 0.5
    lane_center_range: float = 2.0  # m from the lane centre at which the centring factor hits its floor
    lane_center_floor: float = 0.5
    comfort_floor: float = 0.5  # factor applied on a step that breaks a comfort bound
    # Progress term: route (delta RC, the paper's) | distance (metres / progress_reference_m; module doc).
    progress: str = "route"
    progress_reference_m: float = 358.0  # the median training route: there both terms are equal

    def validate(self) -> None:
        if self.progress not in PROGRESS_TERMS:
            raise ConfigError(
                f"config key 'progress': must be one of {', '.join(PROGRESS_TERMS)}, got {self.progress!r}"
            )
        check(self, "progress_reference_m", gt=0)


@dataclass(frozen=True)
class SoftPenalties:
    speeding: float
    ttc: float
    lane_center: float
    comfort: float

    @property
    def product(self) -> float:
        return self.speeding * self.ttc * self.lane_center * self.comfort


def _scaled(severity: float, floor: float) -> float:
    return 1.0 - (1.0 - floor) * float(np.clip(severity, 0.0, 1.0))


def soft_penalties(
    config: RewardConfig, speed: float, speed_limit: float, ttc: float, lane_center_distance: float, comfortable: bool
) -> SoftPenalties:
    return SoftPenalties(
        speeding=_scaled(max(speed - speed_limit, 0.0) / config.speeding_range, config.speeding_floor),
        ttc=config.ttc_floor if ttc < config.ttc_threshold else 1.0,
        lane_center=_scaled(abs(lane_center_distance) / config.lane_center_range, config.lane_center_floor),
        comfort=1.0 if comfortable else config.comfort_floor,
    )


def progress_term(config: RewardConfig, delta_route_completion: float, route_length: float) -> float:
    """The progress a step is paid for: delta RC, or (``progress: distance``) metres / reference metres."""
    if config.progress == "route":
        return delta_route_completion
    return delta_route_completion * route_length / config.progress_reference_m


def step_reward(
    config: RewardConfig, delta_route_completion: float, penalties: SoftPenalties, terminal_infraction: bool
) -> float:
    """r_t = delta RC_t * prod p_t - P (P only on a terminal infraction); ``delta_route_completion`` is
    ``progress_term``'s value."""
    reward = max(delta_route_completion, 0.0) * penalties.product
    if terminal_infraction:
        reward -= config.terminal_penalty
    return float(reward)
