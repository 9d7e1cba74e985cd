"""The Intelligent Driver Model (Treiber et al., 2000): the longitudinal rule of both experts.

Why a module of its own: the highway-env expert (``clear.envs.expert``), its scripted traffic
(``clear.envs.scenarios``) and the CARLA route expert (``clear.envs.route_expert``) brake and accelerate by
the same rule, and this one needs no simulator.
"""

from __future__ import annotations

import math

A_MAX = 2.5  # comfortable acceleration [m/s^2]
B_COMFORT = 3.0  # comfortable deceleration [m/s^2]
B_MAX = 8.0  # emergency braking [m/s^2]
TIME_GAP = 1.3  # IDM desired time headway [s]
JAM_GAP = 4.0  # IDM jam distance (bumper to bumper) [m]


def idm_acceleration(speed: float, desired_speed: float, gap: float | None, lead_speed: float) -> float:
    """IDM acceleration towards ``desired_speed`` behind a lead ``gap`` metres ahead (None: free road)."""
    free = 1.0 - (speed / max(desired_speed, 0.1)) ** 4
    if gap is None:
        return A_MAX * free
    dv = speed - lead_speed
    desired_gap = JAM_GAP + max(0.0, speed * TIME_GAP + speed * dv / (2 * math.sqrt(A_MAX * B_COMFORT)))
    return A_MAX * (free - (desired_gap / max(gap, 0.1)) ** 2)


def idm_stop_acceleration(
    speed: float, distance: float, a_max: float = 3.0, b: float = 5.0, time_gap: float = 1.0, jam: float = 2.0
) -> float:
    """IDM acceleration towards a standing obstacle ``distance`` metres ahead (a stop line, a lane end)."""
    desired = jam + speed * time_gap + speed * speed / (2 * math.sqrt(a_max * b))
    return float(-a_max * (desired / max(distance, 0.1)) ** 2)
