"""Leaderboard 2.0 evaluation rules versus CaRL training rules, on hand-computed cases."""

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from clear.config import ConfigError
from clear.envs import DriveEnvFactory, make_env, make_env_config
from clear.envs.metrics import EpisodeMetrics, min_speed_factor
from clear.envs.protocol import LB20_BLOCKED_TIME, CollisionLog, RouteClock
from clear.eval.aggregate import summarize
from clear.eval.policies import ExpertPolicy
from clear.rollout.episode_runner import EpisodeJob, run_in_process

KEEP_SPEED = np.array([0.0, 0.0, 0.0, 0.0, 20.0])  # waypoint command: straight on at 20 m/s


def test_min_speed_factor_reproduces_lb20_examples():
    # LB2.0's example: two segments at 93.39 % and 19.75 % -> 0.9802 * 0.75925.
    assert min_speed_factor([93.39, 19.75]) == pytest.approx(0.744, abs=5e-4)
    # A recorded LB2.0 result (PDM-Lite, score_penalty 0.82774): one segment at 42.58 %.
    assert min_speed_factor([42.58]) == pytest.approx(0.82774, abs=1e-5)
    assert min_speed_factor([100.0, 130.0]) == 1.0  # at or above traffic speed: no infraction


def _step(m: EpisodeMetrics, progress: float, speed: float, background: float | None) -> None:
    m.progress = progress
    m.record_step(speed, 0.0, 1.0, True, 30.0, None, background)


def test_min_speed_segments_by_hand():
    m = EpisodeMetrics(route_length=400.0, dt=0.2)
    for p in range(0, 100, 10):  # segment 0 (0-100 m): ego 5 m/s, traffic 10 m/s -> 50 %
        _step(m, p, 5.0, 10.0)
    for p in range(100, 200, 10):  # segment 1: no background traffic -> 100 %
        _step(m, p, 5.0, None)
    for p in range(200, 300, 10):  # segment 2: ego as fast as traffic -> 100 %
        _step(m, p, 12.0, 12.0)
    _step(m, 300, 3.0, 12.0)  # segment 3 opened (25 %), route not past 95 %: it does not count yet
    assert m.min_speed_segments == [50.0, 100.0, 100.0]
    assert m.summary("blocked")["min_speed_factor"] == pytest.approx(0.85)
    assert m.summary("blocked")["infractions"]["min_speed"] == 1
    _step(m, 399.8, 3.0, 12.0)  # past 95 %: the last segment counts, (3 + 3) / (12 + 12) = 25 %
    summary = m.summary("route_completed")
    assert summary["min_speed_segments"] == [50.0, 100.0, 100.0, 25.0]
    assert summary["min_speed_factor"] == pytest.approx(0.85 * 0.775)
    assert summary["infractions"]["min_speed"] == 2
    assert summary["success"] is True  # minimum speed is the one infraction Bench2Drive allows


def test_speeding_counts_once_per_zone():
    m = EpisodeMetrics(route_length=1000.0, dt=0.2)

    def drive(speed: float, steps: int, zone: str) -> None:
        for _ in range(steps):
            m.record_step(speed, 0.0, 1.0, True, 20.0, None, speed_zone=zone)

    drive(25.0, 10, "a")  # 2 s at 25 % over the limit
    drive(15.0, 2, "a")
    drive(25.0, 10, "a")  # again in the same zone: the sign was already broken there
    assert m.infractions["speeding"] == 1
    drive(15.0, 2, "b")
    drive(25.0, 4, "b")  # 0.8 s: not sustained long enough
    assert m.infractions["speeding"] == 1
    drive(25.0, 2, "b")
    assert m.infractions["speeding"] == 2
    assert m.summary("route_completed")["driving_score_extended"] == pytest.approx(0.0)  # RC 0 here
    m.progress = 1000.0
    summary = m.summary("route_completed")
    assert summary["driving_score_extended"] == pytest.approx(100.0 * 0.8**2)
    assert summary["driving_score"] == pytest.approx(100.0)  # LB2.0 has no speeding infraction


def test_collision_log_follows_lb20_deduplication():
    log = CollisionLog()
    a, b = object(), object()
    here = np.zeros(2)
    assert log.register(a, 0.0, here, ego_speed=10.0)
    log.tick(1.0, here + [3.0, 0.0])
    assert not log.register(a, 1.0, here + [3.0, 0.0], 10.0)  # same vehicle within 5 s
    assert not log.register(b, 1.0, here + [3.0, 0.0], 10.0)  # another one within 5 m: a pile-up
    log.tick(2.0, here + [20.0, 0.0])  # 20 m on: the place is forgotten, the vehicle not yet
    assert not log.register(a, 2.0, here + [20.0, 0.0], 10.0)
    assert log.register(b, 2.0, here + [20.0, 0.0], 10.0)
    log.tick(8.0, here + [60.0, 0.0])  # > 5 s after the last event and far away
    assert log.register(a, 8.0, here + [60.0, 0.0], 10.0)
    log.tick(20.0, here + [200.0, 0.0])
    assert not log.register(b, 20.0, here + [200.0, 0.0], ego_speed=0.05)  # the ego stood: not its fault


def _no_traffic(route_id: int, protocol: str, **kw):
    return make_env(
        suite="bench2drive", route_id=route_id, highway={"traffic_density_scale": 0.0}, protocol=protocol, **kw
    )


def _park(env, ahead: float, lateral: float = 0.0) -> Vehicle:
    lane = env.ego.lane
    s, _ = lane.local_coordinates(env.ego.position)
    car = Vehicle(env.road, lane.position(s + ahead, lateral), lane.heading_at(s + ahead), 0.0)
    env.road.vehicles.append(car)
    return car


def _drive(env, action_fn, max_steps=3000):
    info, terminations = {}, []
    for _ in range(max_steps):
        _, _, terminated, truncated, info = env.step(action_fn())
        terminations.append(terminated or truncated)
        if terminated or truncated:
            break
    return info, terminations


def test_train_protocol_ends_the_episode_at_the_collision():
    env = _no_traffic(40, "train")
    env.reset(seed=0)
    _park(env, 40.0)
    info, _ = _drive(env, lambda: KEEP_SPEED)
    m = info["episode_metrics"]
    assert m["protocol"] == "train" and m["termination"] == "collision"
    assert m["infractions"]["collision_vehicle"] == 1 and m["route_completion"] < 50.0


def test_leaderboard_collision_is_one_event_and_the_route_goes_on():
    env = _no_traffic(40, "leaderboard")
    env.reset(seed=0)
    # Two parked cars 1 m apart side by side: the ego (2 m wide, on the lane centre) touches both in
    # the same frame and place, which LB2.0 counts as one event (the 5 m radius).
    _park(env, 40.0, lateral=-1.5)
    _park(env, 40.0, lateral=1.5)
    info, _ = _drive(env, lambda: KEEP_SPEED)
    m = info["episode_metrics"]
    assert m["termination"] == "route_completed" and m["route_completion"] == pytest.approx(100.0)
    assert m["infractions"]["collision_vehicle"] == 1
    assert m["success"] is False
    # 20 m/s through the route's slower zone is one speeding infraction; no background traffic, so no
    # minimum-speed segment below 100 %.
    assert m["infractions"]["speeding"] == 1 and m["min_speed_factor"] == 1.0
    assert m["driving_score_extended"] == pytest.approx(100.0 * 0.6 * 0.8)
    assert m["driving_score"] == pytest.approx(60.0)


def test_leaderboard_two_separate_collisions_count_twice():
    env = _no_traffic(40, "leaderboard")
    env.reset(seed=0)
    _park(env, 40.0)
    _park(env, 140.0)
    info, _ = _drive(env, lambda: KEEP_SPEED)
    m = info["episode_metrics"]
    assert m["termination"] == "route_completed"
    assert m["infractions"]["collision_vehicle"] == 2
    assert m["driving_score"] == pytest.approx(100.0 * 0.6**2)


def test_leaderboard_excursion_off_road_counts_once():
    env = _no_traffic(40, "leaderboard", action_space="control")
    env.reset(seed=0)
    steps_left = 0

    def action() -> np.ndarray:
        nonlocal steps_left
        if env.metrics.infractions["collision_layout"] == 0:
            return np.array([1.0, 0.3])  # steer hard left until the ego leaves the road
        steps_left += 1
        return np.array([0.0, 0.4])  # back on its lane: straight on

    info, terminations = _drive(env, action)
    m = info["episode_metrics"]
    assert steps_left > 0 and not any(terminations[:-1])
    assert m["termination"] == "route_completed"
    assert m["infractions"]["collision_layout"] == 1
    assert m["outside_route_factor"] == 1.0  # the off-road metres are not also outside-route metres
    assert m["driving_score"] == pytest.approx(100.0 * 0.65)


def test_lb20_route_clock_buys_time_per_metre_and_blocks_only_a_standing_ego():
    clock = RouteClock.for_route("leaderboard", "lb20", deviation_m=4.0, blocked_s=25.0, time_limit_s=60.0)
    assert (clock.deviation_m, clock.blocked_s, clock.time_limit) == (30.0, 180.0, 300.0)
    clock.tick(10.0, gained_progress_m=100.0, speed=10.0, speed_limit=25.0)
    assert clock.time_limit == pytest.approx(300.0 + 100.0 / 2.5)  # each metre at 10 % of 25 m/s
    clock.tick(200.0, gained_progress_m=0.0, speed=0.2, speed_limit=25.0)  # creeping without progress
    assert clock.stalled_s(200.0) == 0.0  # LB2.0's ActorBlockedTest looks at speed, not progress
    clock.tick(300.0, gained_progress_m=0.0, speed=0.05, speed_limit=25.0)
    assert clock.stalled_s(300.0) == pytest.approx(100.0)
    short = RouteClock.for_route("leaderboard", "short", deviation_m=4.0, blocked_s=25.0, time_limit_s=60.0)
    short.tick(10.0, 0.0, speed=5.0, speed_limit=25.0)
    assert (short.deviation_m, short.blocked_s, short.time_limit, short.stalled_s(10.0)) == (4.0, 25.0, 60.0, 10.0)
    # Training episodes keep the short limits whatever route_limits says.
    assert not RouteClock.for_route("train", "lb20", 4.0, 25.0, 60.0).lb20


@pytest.mark.parametrize("route_limits, ends_after_s", [("short", 25.0), ("lb20", LB20_BLOCKED_TIME)])
def test_a_standing_ego_is_blocked_after_the_rule_sets_own_time(route_limits, ends_after_s):
    env = make_env(
        suite="bench2drive",
        route_id=40,
        protocol="leaderboard",
        route_limits=route_limits,
        highway={"traffic_density_scale": 0.0, "camera": False},  # nothing to see: the ego stands
    )
    env.reset(seed=0)
    info, _ = _drive(env, lambda: np.array([0.0, 0.0, 0.0, 0.0, 0.0]), max_steps=2000)  # stop and stay
    m = info["episode_metrics"]
    assert m["termination"] == "blocked" and m["infractions"]["blocked"] == 1
    # It ends at the first step past the limit, counted from the last moving (lb20) or progressing step.
    assert ends_after_s < m["duration_s"] < ends_after_s + 10.0


def test_route_limits_key_is_validated_with_its_name():
    with pytest.raises(ConfigError, match=r"route_limits'.*'lb10'"):
        make_env(protocol="leaderboard", route_limits="lb10")


def test_protocol_key_is_validated_with_its_name():
    with pytest.raises(ConfigError, match=r"protocol'.*'race'"):
        make_env(protocol="race")


def test_traffic_sign_ability_rule():
    env = _no_traffic(40, "leaderboard")
    env.reset(seed=0)
    segments = env.spec_route.segments
    zone_end = env.geometry.reduced_limit_zone_end()
    assert segments[1].speed_limit < segments[0].speed_limit
    assert zone_end == pytest.approx(segments[0].length + segments[1].length)
    failed = {"success": False, "infractions": {"speeding": 0}}
    env.progress = zone_end + 9.0
    assert env.ability_success(failed)
    assert not env.ability_success({"success": False, "infractions": {"speeding": 1}})
    env.progress = zone_end + 5.0
    assert not env.ability_success(failed)


def test_suite_evaluation_uses_the_leaderboard_protocol():
    env = DriveEnvFactory(make_env_config(suite="bench2drive", protocol="leaderboard"))  # as evaluation drives it
    results = run_in_process(env, ExpertPolicy(), [EpisodeJob("bench2drive", 20, 20)], policy_name="expert")
    summary = summarize(results)
    assert results[0].metrics["protocol"] == "leaderboard"
    assert "ability_success_rate" in summary and "driving_score_extended" in summary


def test_off_road_metres_are_not_outside_route_metres():
    m = EpisodeMetrics(route_length=100.0, dt=0.2)
    m.record_step(10.0, 0.0, 2.0, on_route=False, speed_limit=20.0, traffic_speed=None, off_road=True)
    assert m.outside_route_distance == 0.0  # the excursion pays its layout collision only
    m.record_step(10.0, 0.0, 2.0, on_route=False, speed_limit=20.0, traffic_speed=None)
    assert m.outside_route_distance == 2.0 and m.outside_route_factor() == pytest.approx(0.5)
