"""The controller g tracks waypoint paths within stated tolerances."""

import numpy as np

from clear.envs import make_env
from clear.envs.controller import ego_to_world, world_to_ego


def test_frame_conversions_round_trip_and_signs():
    pts = np.array([[3.0, 1.0], [10.0, -2.0]])
    world = ego_to_world(pts, np.array([5.0, 2.0]), 0.3)
    assert np.allclose(world_to_ego(world, np.array([5.0, 2.0]), 0.3), pts)
    # Heading 0: ego-frame left (+y) is world -y (highway-env's y axis points down the screen).
    assert np.allclose(ego_to_world(np.array([0.0, 1.0]), np.zeros(2), 0.0), [0.0, -1.0])


def _env():
    env = make_env(suite="bench2drive", route_id=40, highway={"traffic_density_scale": 0.0})  # straight, empty road
    env.reset(seed=0)
    return env


def _lane_offset(env, lane_index):
    return env.road.network.get_lane(lane_index).local_coordinates(env.ego.position)[1]


def test_tracks_a_straight_path():
    env = _env()
    lane = env.ego.lane_index
    errors, speeds = [], []
    for _ in range(50):  # 10 s
        env.step(np.array([0.0, 0.0, 0.0, 0.0, 20.0]))
        errors.append(abs(_lane_offset(env, (env.ego.lane_index[0], env.ego.lane_index[1], lane[2]))))
        speeds.append(env.ego.speed)
    assert max(errors) < 0.05  # m off the lane centre
    assert abs(speeds[-1] - 20.0) < 0.1  # m/s speed error after 10 s


def test_tracks_a_lane_change_path():
    env = _env()
    start = env.ego.lane_index
    target_id = start[2] - 1 if start[2] > 0 else start[2] + 1
    offsets = []
    for _ in range(30):  # 6 s
        edge = env.ego.lane_index[:2]
        # The planned path: from the ego's offset to the target lane centre, blended over 30 m,
        # expressed at the anchors in the (rotating) ego frame.
        lane = env.road.network.get_lane(edge + (target_id,))
        s, offset = lane.local_coordinates(env.ego.position)
        blend = np.clip(env.anchors_x / 30.0, 0, 1)
        world = np.array([lane.position(s + x, offset * (1 - b)) for x, b in zip(env.anchors_x, blend, strict=True)])
        lateral = world_to_ego(world, env.ego.position, env.ego.heading)[:, 1]
        env.step(np.concatenate([lateral, [15.0]]))
        offsets.append(_lane_offset(env, env.ego.lane_index[:2] + (target_id,)))
    offsets = np.array(offsets) * np.sign(offsets[0])  # positive = not there yet
    assert abs(offsets[-1]) < 0.2  # within 0.2 m of the target lane centre after 6 s
    assert np.all(offsets[15:] < 1.0)  # within 1 m after 3 s
    assert offsets.min() > -0.3  # overshoot below 0.3 m
    assert env.ego.lane_index[2] == target_id
