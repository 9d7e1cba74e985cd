"""Reward and metrics on hand-built cases, checked against values computed by hand."""

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from clear.envs import make_env
from clear.envs.metrics import EpisodeMetrics, comfort_violations
from clear.envs.reward import RewardConfig, soft_penalties, step_reward


def test_soft_penalties_by_hand():
    cfg = RewardConfig()
    p = soft_penalties(cfg, speed=24.0, speed_limit=20.0, ttc=1.0, lane_center_distance=1.0, comfortable=False)
    assert p.speeding == pytest.approx(1 - 4 / 8)  # 4 m/s over, floor 0 at 8 m/s over
    assert p.ttc == 0.5
    assert p.lane_center == pytest.approx(1 - 0.5 * 0.5)  # half of the 2 m range, floor 0.5
    assert p.comfort == 0.5
    assert step_reward(cfg, 0.01, p, terminal_infraction=False) == pytest.approx(0.01 * 0.5 * 0.5 * 0.75 * 0.5)
    assert step_reward(cfg, 0.01, p, terminal_infraction=True) == pytest.approx(0.01 * 0.09375 - 1.0)
    clean = soft_penalties(cfg, 19.0, 20.0, float("inf"), 0.0, True)
    assert clean.product == 1.0


def test_driving_score_is_rc_times_penalty_product():
    m = EpisodeMetrics(route_length=200.0, dt=0.2)
    m.progress = 150.0
    m.add_infraction("collision_vehicle")
    m.add_infraction("speeding")
    summary = m.summary("collision")
    assert summary["route_completion"] == pytest.approx(75.0)
    assert summary["driving_score_extended"] == pytest.approx(75.0 * 0.6 * 0.8)  # our speeding factor in
    assert summary["driving_score"] == pytest.approx(75.0 * 0.6)  # LB2.0's: no speeding infraction
    assert summary["success"] is False
    with pytest.raises(KeyError, match="unknown infraction"):
        m.add_infraction("jaywalking")


def test_comfort_bounds_detect_a_hard_brake():
    dt = 0.2
    speeds = np.concatenate([np.full(10, 20.0), 20.0 - 6.0 * dt * np.arange(1, 11)])  # -6 m/s^2
    bad = comfort_violations(speeds, np.zeros_like(speeds), dt)
    assert not bad[:8].any() and bad[12:].any()


def _no_traffic_env(route_id, **kw):
    return make_env(suite="bench2drive", route_id=route_id, highway={"traffic_density_scale": 0.0}, **kw)


def _drive(env, action_fn, max_steps=3000):
    rewards, info = [], {}
    for _ in range(max_steps):
        _, reward, terminated, truncated, info = env.step(action_fn())
        rewards.append(reward)
        if terminated or truncated:
            break
    return rewards, info


def test_collision_case():
    env = _no_traffic_env(40)  # traffic sign route, no traffic at all
    env.reset(seed=0)
    lane = env.ego.lane
    s, _ = lane.local_coordinates(env.ego.position)
    wall = Vehicle(env.road, lane.position(s + 40.0, 0.0), lane.heading_at(s + 40.0), 0.0)
    env.road.vehicles.append(wall)
    rewards, info = _drive(env, lambda: np.array([0.0, 0.0, 0.0, 0.0, 20.0]))
    m = info["episode_metrics"]
    assert m["termination"] == "collision"
    assert m["infractions"]["collision_vehicle"] == 1
    rc = 100.0 * env.progress / env.geometry.length
    assert m["route_completion"] == pytest.approx(rc)
    assert m["driving_score"] == pytest.approx(rc * 0.6)  # no traffic: min-speed factor is 1
    assert rewards[-1] < -0.9  # terminal penalty 1 minus at most one step of progress
    assert sum(rewards[:-1]) == pytest.approx(sum(r for r in rewards[:-1] if r >= 0))


def test_off_road_case():
    env = _no_traffic_env(40, action_space="control")
    env.reset(seed=0)
    _, info = _drive(env, lambda: np.array([1.0, 0.3]))  # steer hard left off the road
    m = info["episode_metrics"]
    assert m["termination"] == "off_road"
    assert m["infractions"]["collision_layout"] == 1
    assert m["driving_score"] == pytest.approx(m["route_completion"] * 0.65 * m["outside_route_factor"])


def test_completed_clean_route_case():
    env = _no_traffic_env(20)  # emergency brake route; only the scripted lead is on the road
    env.reset(seed=0)
    rewards, info = _drive(env, env.expert_action)
    m = info["episode_metrics"]
    assert m["termination"] == "route_completed"
    assert m["route_completion"] == pytest.approx(100.0)
    assert m["success"] is True
    assert all(v == 0 for v in m["infractions"].values())
    assert m["driving_score"] == pytest.approx(100.0 * m["min_speed_factor"])
    # The progress term of a clean route sums to (at most) the whole route: 1.
    assert 0.5 < sum(rewards) <= 1.0 + 1e-9


def test_speed_limit_violation_case():
    env = _no_traffic_env(40)
    env.reset(seed=0)
    high = env.spec_route.segments[0].speed_limit
    # Hold the first zone's limit through the slower zone: exactly one speeding infraction.
    _, info = _drive(env, lambda: np.array([0.0, 0.0, 0.0, 0.0, high]))
    m = info["episode_metrics"]
    assert m["termination"] == "route_completed"
    assert m["infractions"]["speeding"] == 1
    assert m["success"] is False
    assert m["driving_score_extended"] == pytest.approx(100.0 * 0.8)
    assert m["driving_score"] == pytest.approx(100.0)  # LB2.0 has no speeding infraction


def test_open_loop_metrics_by_hand():
    from clear.envs.open_loop import open_loop_metrics

    target = np.zeros((2, 12, 2))
    target[:, :, 0] = np.arange(1, 13) * 2.5  # 10 m/s straight ahead
    predicted = target.copy()
    predicted[0, :, 1] += 1.0  # sample 0: 1 m to the left everywhere
    vehicles = np.full((2, 3, 3, 2), np.nan)
    vehicles[1, 0, 1] = [target[1, 7, 0] + 3.0, 0.5]  # a vehicle 3 m ahead of sample 1's 2 s position
    m = open_loop_metrics(predicted, target, vehicles, [1.0, 2.0, 3.0], 0.25)
    assert m["l2_1s"] == pytest.approx(0.5) and m["l2_3s"] == pytest.approx(0.5)
    assert m["collision_rate_2s"] == 0.5 and m["collision_rate_1s"] == 0.0
    assert m["collision_rate"] == 0.5


def test_distance_progress_pays_every_metre_the_same_on_every_route():
    from clear.envs.reward import progress_term

    by_route, by_distance = RewardConfig(), RewardConfig(progress="distance", progress_reference_m=400.0)
    # 2 m of progress on a 400 m and on a 1,600 m route
    assert progress_term(by_route, 2.0 / 400.0, 400.0) == pytest.approx(0.005)
    assert progress_term(by_route, 2.0 / 1600.0, 1600.0) == pytest.approx(0.00125)
    assert progress_term(by_distance, 2.0 / 400.0, 400.0) == progress_term(by_distance, 2.0 / 1600.0, 1600.0)
    assert progress_term(by_distance, 2.0 / 1600.0, 1600.0) == pytest.approx(0.005)


def test_a_clean_route_under_distance_progress_sums_to_its_length_over_the_reference():
    env = _no_traffic_env(20, reward={"progress": "distance", "progress_reference_m": 100.0})
    env.reset(seed=0)
    rewards, info = _drive(env, env.expert_action)
    assert info["episode_metrics"]["termination"] == "route_completed"
    assert sum(rewards) == pytest.approx(env.geometry.length / 100.0, rel=0.3)  # vs <= 1 with delta RC
    assert sum(rewards) > 1.5


def test_an_unknown_progress_term_is_named():
    from clear.config import ConfigError
    from clear.envs import make_env_config

    with pytest.raises(ConfigError, match="'reward.progress'.*'metres'"):
        make_env_config(reward={"progress": "metres"})
    with pytest.raises(ConfigError, match="'reward.progress_reference_m'"):
        make_env_config(reward={"progress_reference_m": 0})
