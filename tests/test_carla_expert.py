"""The route expert (``clear.envs.route_expert``) on the CARLA env against the fake ``carla`` module.

What is checked: the rules (follow the route's centreline, keep an IDM gap to the lead, stop at red
lights and amber ones it can still stop for, stop once at a stop sign) and that driving by them scores
no infraction on the fake world. Not checked: its driving on a real CARLA map (no server here).
"""

from __future__ import annotations

import fake_carla  # tests/fake_carla.py
import numpy as np
import pytest
from test_carla_env import make

from clear.envs.route_expert import RouteView, anchors_on_path, longitudinal, must_stop_for_amber

ANCHORS = np.array([5.0, 10.0, 15.0, 20.0])


def drive_expert(env, limit=600, every_step=None):
    """Drive ``env`` by its expert until the episode ends: (final info, reasons seen, steps)."""
    reasons = []
    for step in range(limit):
        action = env.expert_action()
        assert env.action_space.contains(action)
        reasons.append(env.expert_reason)
        if every_step is not None:
            every_step(step, env)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info, reasons, step + 1
    raise AssertionError("the episode did not end")


def with_light(tmp_path, state: str, protocol: str = "leaderboard"):
    """A fresh env whose route has a light at x = 90 guarding a junction at 100-110 (stop line x = 99.5)."""
    server = fake_carla.FakeServer()
    light = server.world.add_traffic_light(90.0, junction=(100.0, 110.0), state=state)
    env, _ = make(tmp_path, server=server, protocol=protocol)
    env.reset(seed=0, options={"route_id": 0})
    return env, light


def prep_drive(env, tmp_path):
    """prep's episode on route 0 of ``env``'s route file: (rows, record, the prep config)."""
    from clear.config import load_config
    from clear.envs.expert_driving import drive_route
    from pipelines import prep

    routes = env.backend.route_files["longest6"]
    config = load_config(
        prep.PrepConfig,
        prep.DEFAULT_CONFIG,
        ["env.backend=carla", f"env.carla.route_files.train={routes}", "num_routes=2", f"runs_root={tmp_path}"],
    )
    rows, record = drive_route(env, 0, config)
    return rows, record, config


def infractions(info) -> dict[str, int]:
    return {k: v for k, v in info["episode_metrics"]["infractions"].items() if v}


def test_anchors_follow_the_path_and_a_turn_keeps_the_last_point_ahead():
    straight = np.stack([np.arange(0.0, 40.0), np.full(40, 1.5)], axis=1)
    assert anchors_on_path(straight, ANCHORS, 8.0) == pytest.approx([1.5] * 4)
    # A left turn of radius 8 m: x never passes 8, the path folds back; the far anchors take the offset
    # of the farthest point ahead (8 m left), not the folded part's.
    angle = np.linspace(0.0, np.pi, 60)
    turn = np.stack([8.0 * np.sin(angle), 8.0 * (1.0 - np.cos(angle))], axis=1)
    lateral = anchors_on_path(turn, ANCHORS, 6.0)
    assert lateral[0] == pytest.approx(8.0 * (1.0 - np.cos(np.arcsin(5.0 / 8.0))), abs=0.1)
    assert lateral[1:] == pytest.approx([6.0] * 3)  # clipped to the action space's bound
    assert anchors_on_path(np.array([[-3.0, 0.0]]), ANCHORS, 8.0) == pytest.approx([0.0] * 4)  # all behind


def test_the_stop_line_and_the_lead_are_standing_and_moving_idm_obstacles():
    free = RouteView(np.zeros((2, 2)), speed=10.0, speed_limit=10.0, lead_gap=None, lead_speed=0.0, stop_distance=None)
    assert longitudinal(free) == (pytest.approx(0.0, abs=1e-9), "follow")
    near_line = RouteView(np.zeros((2, 2)), 10.0, 14.0, None, 0.0, stop_distance=15.0, stop_reason="red light")
    accel, reason = longitudinal(near_line)
    assert accel < -3.0 and reason == "red light"
    behind_slow = RouteView(np.zeros((2, 2)), 10.0, 14.0, lead_gap=8.0, lead_speed=2.0, stop_distance=80.0)
    assert longitudinal(behind_slow)[1] == "brake for lead"  # the nearer obstacle decides
    assert must_stop_for_amber(distance=40.0, speed=10.0) and not must_stop_for_amber(distance=10.0, speed=10.0)


def test_the_expert_completes_a_clean_route_at_the_limit_in_both_action_spaces(tmp_path):
    for action_space in ("waypoint", "control"):
        env, _ = make(tmp_path, protocol="leaderboard", action_space=action_space)
        env.reset(seed=0, options={"route_id": 0})
        info, reasons, _ = drive_expert(env)
        metrics = info["episode_metrics"]
        assert metrics["termination"] == "route_completed" and not infractions(info), action_space
        assert set(reasons) == {"follow"}
        assert env._pose()[2] == pytest.approx(50.0 / 3.6, abs=1.0)  # cruising at the 50 km/h limit


def test_the_expert_waits_at_a_red_light_and_goes_on_green(tmp_path):
    env, light = with_light(tmp_path, "Red")
    fronts = []

    def switch(step, env):
        fronts.append(env._pose()[0][0] + fake_carla.VEHICLE_HALF_LENGTH)
        if step == 120:
            light.state = "Green"

    info, reasons, steps = drive_expert(env, every_step=switch)
    assert info["episode_metrics"]["termination"] == "route_completed" and not infractions(info)
    assert "red light" in reasons and reasons[-1] == "follow" and steps > 120
    assert 94.0 < max(fronts[:120]) < 99.5  # waited before the stop line at x = 99.5, close to it


def test_an_amber_light_stops_the_expert_only_where_it_can_stop(tmp_path):
    env, _ = with_light(tmp_path, "Yellow")
    reasons = []
    for _ in range(100):  # the light stays amber: the expert halts before the line and waits
        env.step(env.expert_action())
        reasons.append(env.expert_reason)
    assert "amber light" in reasons and env._pose()[2] < 0.1
    assert env._pose()[0][0] + fake_carla.VEHICLE_HALF_LENGTH < 99.5 and not env.metrics.infractions["red_light"]
    env, light = with_light(tmp_path, "Green")

    def amber_when_close(step, env):
        if env.progress > 90.0:  # at ~14 m/s with 7 m to the line: too late to stop comfortably
            light.state = "Yellow"

    info, reasons, _ = drive_expert(env, every_step=amber_when_close)
    assert "amber light" not in reasons and info["episode_metrics"]["termination"] == "route_completed"


def test_the_expert_keeps_its_distance_to_a_slower_lead(tmp_path):
    env, server = make(tmp_path, protocol="leaderboard", carla={"background_vehicles": 3})
    env.reset(seed=0, options={"route_id": 0})
    for actor in env._others():
        actor.speed = 3.0  # the Traffic Manager's cars crawl ahead of the ego
    gaps = []
    info, reasons, _ = drive_expert(env, limit=200, every_step=lambda s, e: gaps.append(e.privileged_state().lead_gap))
    seen = [g for g in gaps if g is not None]
    assert "brake for lead" in reasons and min(seen) > 3.0  # IDM's jam gap, never closer


def test_the_expert_steers_back_onto_the_route(tmp_path):
    env, _ = make(tmp_path, protocol="leaderboard")
    env.reset(seed=0, options={"route_id": 0})
    env.ego.transform.location.y = 1.2  # CARLA's +y: 1.2 m right of the route
    action = env.expert_action()
    assert action[:4] == pytest.approx([1.2] * 4, abs=1e-6)  # the route is 1.2 m to the ego's left
    for _ in range(40):
        env.step(env.expert_action())
    assert abs(env.ego.get_transform().location.y) < 0.2


def test_prep_labels_a_carla_route_driven_by_the_route_expert(tmp_path, monkeypatch):
    from clear.envs.expert_driving import MAX_LOGGED_VEHICLES

    crawl = fake_carla.Actor.set_autopilot

    def slow_autopilot(actor, enabled, port):  # the Traffic Manager's cars crawl: the ego catches up
        crawl(actor, enabled, port)
        actor.speed = 3.0

    monkeypatch.setattr(fake_carla.Actor, "set_autopilot", slow_autopilot)

    env, _ = make(tmp_path, protocol="train", carla={"background_vehicles": 3})  # prep drives the train protocol
    rows, record, config = prep_drive(env, tmp_path)
    assert record["termination"] == "route_completed" and not record["failed"] and record["samples"] == len(rows)
    assert len(rows) == (record["steps"] + config.sample_every - 1) // config.sample_every
    first = rows[0]
    path = np.array(first["path"]).reshape(-1, 2)
    assert np.abs(path[:, 1]).max() < 0.1 and np.all(np.diff(path[:, 0]) > 0)  # straight ahead, 1 m apart
    later = np.array(rows[len(rows) // 2]["speed_waypoints"])
    assert later.max() > 5.0  # cruising: the speed labels come from the driven trajectory
    futures = [np.array(r["vehicles_future"]).reshape(MAX_LOGGED_VEHICLES, -1, 2)[0] for r in rows]
    tracked = [f for f in futures if np.isfinite(f).all()]  # the nearest car within 50 m, at every horizon
    assert tracked and all(f[0, 0] > 0 for f in tracked)  # ahead of the ego: tracked by actor id over steps
    assert {r["commentary"] for r in rows} <= {
        "Following the lane at a steady speed.",
        "Braking to keep a safe distance to the vehicle ahead.",
    }
    assert all(r["question"] and r["answer"] for r in rows)


def test_the_expert_stops_once_at_each_stop_sign_and_overlapping_ones_never_block(tmp_path):
    server = fake_carla.FakeServer()
    server.world.add_stop_sign(40.0)
    server.world.add_stop_sign(80.0)
    env, _ = make(tmp_path, server=server, protocol="leaderboard")
    env.reset(seed=0, options={"route_id": 0})
    speeds = []
    info, reasons, _ = drive_expert(env, every_step=lambda step, env: speeds.append(env._pose()[2]))
    assert info["episode_metrics"]["termination"] == "route_completed" and not infractions(info)
    assert "stop sign" in reasons and reasons[-1] == "follow"
    # one standstill below the rule's 0.1 m/s per sign, then on
    assert sum(1 for a, b in zip(speeds, speeds[1:], strict=False) if a >= 0.1 > b) == 2
    # Overlapping areas: the rule targets one sign at a time, so the second is judged only once the ego
    # has left the first's influence, inside the second's area. The expert must not wait for it while
    # the first is still the target (it would stand there for good: blocked).
    server = fake_carla.FakeServer()
    server.world.add_stop_sign(60.0)
    server.world.add_stop_sign(62.0)
    env, _ = make(tmp_path, server=server, protocol="leaderboard")
    env.reset(seed=0, options={"route_id": 0})
    info, _, _ = drive_expert(env)
    assert info["episode_metrics"]["termination"] == "route_completed"
    assert info["episode_metrics"]["infractions"]["stop_sign"] <= 1  # the second needs a halt inside its area


def test_a_red_light_too_close_to_stop_for_is_driven_through_not_braked_into(tmp_path):
    env, light = with_light(tmp_path, "Green")
    seen = []

    def red_at_the_line(step, env):
        front = env._pose()[0][0] + fake_carla.VEHICLE_HALF_LENGTH
        if front > 95.0:  # 4.5 m to the line at ~14 m/s: full braking needs ~12 m
            light.state = "Red"
            seen.append(env.expert_reason)

    info, _, _ = drive_expert(env, every_step=red_at_the_line)
    assert seen and "red light" not in seen  # no emergency stop inside the junction
    assert info["episode_metrics"]["infractions"]["red_light"] == 1  # the unavoidable run is counted


def test_prep_drops_the_samples_whose_labels_run_a_red_light(tmp_path, monkeypatch):
    server = fake_carla.FakeServer()
    server.world.add_traffic_light(90.0, junction=(100.0, 110.0), state="Red")
    env, _ = make(tmp_path, server=server, protocol="train")
    monkeypatch.setattr(env, "expert_action", lambda: np.array([0.0, 0.0, 0.0, 0.0, 10.0], dtype=np.float32))
    rows, record, _ = prep_drive(env, tmp_path)
    assert record["failed"] and record["termination"] == "red_light"
    assert record["samples_dropped"] > 0 and len(rows) == record["samples"]
