"""CarlaDriveEnv against a fake ``carla`` module (tests/fake_carla.py): the env's own logic, no server.

What a real server adds (physics, the map's lanes, sensors' timing, the Traffic Manager) is not checked
here: see the README's CARLA section for the commands that check it against a server.
"""

from __future__ import annotations

import fake_carla  # tests/fake_carla.py (pytest puts tests/ on sys.path)
import numpy as np
import pytest

from clear.config import ConfigError
from clear.envs import DriveEnv, DriveEnvFactory, make_env_config, route_count
from clear.envs.carla.connection import CarlaConnection
from clear.envs.carla.env import CarlaDriveEnv
from clear.sim_link import SimulatorLost

ROUTES = """<routes>
  <route id="7" town="Town01"><waypoint x="0" y="0" z="0"/><waypoint x="120" y="0" z="0"/></route>
  <route id="8" town="Town02"><waypoint x="0" y="0" z="0"/><waypoint x="60" y="0" z="0"/></route>
</routes>"""
CRUISE = np.array([0.0, 0.0, 0.0, 0.0, 10.0])  # stay on the base lane centre at 10 m/s


def carla_config(tmp_path, **overrides):
    routes = tmp_path / "routes.xml"
    routes.write_text(ROUTES)
    carla = {"route_files": {"longest6": str(routes)}, **overrides.pop("carla", {})}
    return make_env_config(backend="carla", suite="longest6", carla=carla, **overrides)


def make(tmp_path, server=None, **overrides):
    server = server or fake_carla.FakeServer()
    config = carla_config(tmp_path, **overrides)
    connection = CarlaConnection(config.carla.connection_for(0), client_factory=server.client)
    env = CarlaDriveEnv(
        config,
        0,
        carla_module=fake_carla.module(),
        route_planner=fake_carla.straight_route_planner,
        connection=connection,
    )
    return env, server


def drive(env, action, limit=2000):
    for _ in range(limit):
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return obs, reward, terminated, truncated, info
    raise AssertionError("the episode did not end")


def test_a_clean_route_is_completed_and_scored_by_the_shared_metrics(tmp_path):
    env, server = make(tmp_path, protocol="leaderboard")
    obs, info = env.reset(seed=0, options={"route_id": 0})
    assert env.observation_space.contains(obs)
    assert obs["image"].shape == (64, 128, 3) and obs["image"][0, 0].tolist() == [30, 20, 10]  # BGRA -> RGB
    assert info["route_id"] == 0 and server.world.settings.synchronous_mode
    assert env.ticks_per_step == 4  # 20 Hz physics, 5 Hz policy
    rewards = []
    while True:
        obs, reward, terminated, truncated, info = env.step(CRUISE)
        rewards.append(reward)
        if terminated or truncated:
            break
    metrics = info["episode_metrics"]
    assert terminated and not truncated and metrics["termination"] == "route_completed"
    assert metrics["route_completion"] == pytest.approx(100.0) and metrics["success"]
    assert metrics["driving_score"] == pytest.approx(100.0 * metrics["min_speed_factor"])
    assert sum(rewards) == pytest.approx(1.0, abs=0.05)  # delta RC sums to the route, no penalty on this drive
    assert abs(obs["target_points"][0, 1]) < 0.5  # the route is straight ahead


def test_a_collision_ends_a_training_episode_with_the_terminal_penalty(tmp_path):
    env, server = make(tmp_path, protocol="train")
    env.reset(seed=0, options={"route_id": 0})
    server.world.collide_at(server.world.frame + 10, "vehicle.audi.a2", 99)
    _, reward, terminated, _, info = drive(env, CRUISE)
    assert terminated and info["episode_metrics"]["termination"] == "collision"
    assert info["episode_metrics"]["infractions"]["collision_vehicle"] == 1
    assert reward < -0.9  # - P


def test_the_leaderboard_counts_a_collision_and_drives_on(tmp_path):
    env, server = make(tmp_path, protocol="leaderboard")
    env.reset(seed=0, options={"route_id": 0})
    server.world.collide_at(server.world.frame + 10, "static.prop.streetbarrier", 0)
    penalised = []
    while True:
        _, reward, terminated, truncated, info = env.step(CRUISE)
        penalised.append(reward < 0)
        if terminated or truncated:
            break
    metrics = info["episode_metrics"]
    assert metrics["termination"] == "route_completed" and sum(penalised) == 1
    assert metrics["infractions"]["collision_layout"] == 1 and not metrics["success"]
    assert metrics["driving_score"] == pytest.approx(100.0 * 0.65 * metrics["min_speed_factor"])


def drive_through_a_light(tmp_path, protocol: str, state: str):
    server = fake_carla.FakeServer()
    light = server.world.add_traffic_light(90.0, junction=(100.0, 110.0), state=state)
    env, _ = make(tmp_path, server=server, protocol=protocol)
    env.reset(seed=0, options={"route_id": 0})
    rewards = []
    while True:
        _, reward, terminated, truncated, info = env.step(CRUISE)
        rewards.append(reward)
        if terminated or truncated:
            return info["episode_metrics"], rewards, env, light


def test_the_leaderboard_counts_a_red_light_once_and_drives_on(tmp_path):
    metrics, rewards, env, light = drive_through_a_light(tmp_path, "leaderboard", "Red")
    assert metrics["termination"] == "route_completed" and metrics["infractions"]["red_light"] == 1
    assert not metrics["success"] and sum(r < 0 for r in rewards) == 1
    assert metrics["driving_score"] == pytest.approx(100.0 * 0.7 * metrics["min_speed_factor"])  # LB2.0's 0.7
    (stops,) = env.red_lights.lights  # the stop line: the last base-lane waypoint before the junction
    assert stops.light is light and [(s.road_id, s.lane_id) for s in stops.stops] == [(1, -1)]
    assert stops.stops[0].left == pytest.approx((99.5, -1.4)) and stops.stops[0].right == pytest.approx((99.5, 1.4))


def test_a_green_light_is_no_infraction(tmp_path):
    metrics, _, _, _ = drive_through_a_light(tmp_path, "leaderboard", "Green")
    assert metrics["infractions"]["red_light"] == 0 and metrics["success"]


def test_a_red_light_ends_a_training_episode_with_the_terminal_penalty(tmp_path):
    metrics, rewards, env, _ = drive_through_a_light(tmp_path, "train", "Red")
    assert metrics["termination"] == "red_light" and metrics["infractions"]["red_light"] == 1
    assert rewards[-1] < -0.9  # - P, as CaRL's hard penalty
    assert 101.4 < env.progress < 104.0  # right after the tail crossed the line at x = 99.5


def test_a_red_light_for_the_other_lane_or_a_car_driving_away_is_not_run(tmp_path):
    from clear.envs.carla.red_lights import RedLightCriterion

    world = fake_carla.FakeServer().world
    world.add_traffic_light(90.0, junction=(100.0, 110.0))
    criterion = RedLightCriterion(world, world.map, "Red")
    ego = world.spawn_actor(fake_carla.Blueprint("vehicle.lincoln.mkz_2020"), fake_carla.Transform())

    def crossing(y: float, yaw: float, xs) -> list[bool]:
        results = []
        for x in xs:
            ego.transform = fake_carla.Transform(fake_carla.Location(x, y, 0.0), fake_carla.Rotation(yaw=yaw))
            results.append(criterion.update(ego))
        return results

    xs = [98.0 + 0.5 * i for i in range(12)]
    assert not any(crossing(fake_carla.LANE_WIDTH, 0.0, xs))  # the neighbouring lane has no light here
    # Heading against the lane: its tail (towards +x) sweeps over the line at x = 99.5 but the way is wrong.
    assert not any(crossing(0.0, 180.0, [x - 4.0 for x in xs]))
    assert sum(crossing(0.0, 0.0, xs)) == 1  # counted on the tick the tail crosses, once
    assert criterion.last_run_id is not None


def test_a_stop_sign_is_run_unless_the_ego_stops_in_its_area(tmp_path):
    from clear.envs.carla.stop_signs import StopSignCriterion

    world = fake_carla.FakeServer().world
    world.add_stop_sign(60.0)
    ego = world.spawn_actor(fake_carla.Blueprint("vehicle.lincoln.mkz_2020"), fake_carla.Transform())

    def drive_by(criterion, speeds) -> list[bool]:
        ran = []
        for x, speed in speeds:
            ego.transform = fake_carla.Transform(fake_carla.Location(x, 0.0, 0.0))
            ego.speed = speed
            ran.append(criterion.update(ego))
        return ran

    through = [(float(x), 10.0) for x in range(20, 100)]
    ran = drive_by(StopSignCriterion(world, world.map), through)
    assert sum(ran) == 1 and ran.index(True) == 63 - 20  # counted once, as the ego leaves the sign's area
    halted = [(float(x), 10.0) for x in range(20, 59)] + [(59.0, 0.0)] + [(float(x), 5.0) for x in range(60, 100)]
    assert not any(drive_by(StopSignCriterion(world, world.map), halted))  # stopped inside: no infraction
    short = [(float(x), 10.0) for x in range(20, 57)] + [(57.0, 0.0)] + [(float(x), 5.0) for x in range(58, 100)]
    assert not any(drive_by(StopSignCriterion(world, world.map), short))  # stopped before it (in its influence)


def test_the_leaderboard_counts_a_stop_sign_and_training_ends_on_it(tmp_path):
    for protocol in ("leaderboard", "train"):
        server = fake_carla.FakeServer()
        server.world.add_stop_sign(60.0)
        env, _ = make(tmp_path, server=server, protocol=protocol)
        env.reset(seed=0, options={"route_id": 0})
        _, reward, _, _, info = drive(env, CRUISE)
        metrics = info["episode_metrics"]
        assert metrics["infractions"]["stop_sign"] == 1, protocol
        if protocol == "train":
            assert metrics["termination"] == "stop_sign" and reward < -0.9
        else:
            assert metrics["termination"] == "route_completed"
            assert metrics["driving_score"] == pytest.approx(100.0 * 0.8 * metrics["min_speed_factor"])


def test_lane_invasion_events_are_reported_per_step_and_count_toward_no_infraction(tmp_path):
    """The Leaderboard judges lanes from the map (OutsideRouteLanesTest), not from lane-invasion events: a
    curb crossed while the ego's centre stays on its lane is a per-step hint, not an infraction."""
    env, server = make(tmp_path, protocol="leaderboard")
    env.reset(seed=0, options={"route_id": 0})
    crossing = server.world.frame + 10  # inside the 3rd policy step (4 ticks per step)
    server.world.invade_at(crossing, "Curb")
    server.world.invade_at(crossing + 8, "Broken")  # a lane line, not the road's edge
    flags = []
    while True:
        *_, terminated, truncated, info = env.step(CRUISE)
        flags.append(info["crossed_road_edge"])
        if terminated or truncated:
            break
    assert flags[:4] == [False, False, True, False] and sum(flags) == 1
    metrics = info["episode_metrics"]
    assert metrics["termination"] == "route_completed" and metrics["success"]
    assert not any(metrics["infractions"].values())
    assert metrics["driving_score"] == pytest.approx(100.0 * metrics["min_speed_factor"])


def test_leaving_the_road_ends_a_training_episode_as_a_layout_collision(tmp_path):
    env, _ = make(tmp_path, protocol="train", action_space="control")
    env.reset(seed=0, options={"route_id": 0})
    _, reward, terminated, _, info = drive(env, np.array([0.3, 0.6]))  # steer left (-y in CARLA) off the lane
    assert terminated and info["episode_metrics"]["termination"] == "off_road"
    assert info["episode_metrics"]["infractions"]["collision_layout"] == 1 and reward < -0.9


def test_a_stopped_ego_is_blocked_and_the_route_times_out_by_its_length(tmp_path):
    env, _ = make(tmp_path, protocol="leaderboard", route_limits="short", blocked_timeout_s=3.0)
    env.reset(seed=0, options={"route_id": 0})
    *_, info = drive(env, np.array([0.0, 0.0, 0.0, 0.0, 0.0]))
    assert info["episode_metrics"]["termination"] == "blocked"
    assert env.route_clock.time_limit == pytest.approx(0.8 * 119.0 + 5.0, abs=1.0)  # LB1.0: 0.8 s/m + 5 s


def test_under_lb20_limits_the_route_clock_is_lb20_s(tmp_path):
    env, _ = make(tmp_path, protocol="leaderboard", blocked_timeout_s=3.0)  # route_limits: lb20, the default
    env.reset(seed=0, options={"route_id": 0})
    clock = env.route_clock
    assert (clock.deviation_m, clock.blocked_s, clock.time_limit) == (30.0, 180.0, 300.0)


def test_a_route_in_another_town_loads_that_map_once_keeping_synchronous_mode(tmp_path):
    env, server = make(tmp_path)
    env.reset(seed=0, options={"route_id": "8"})  # a string picks the route by its id
    env.reset(seed=1, options={"route_id": 1})
    assert server.loads == ["Town02"] and server.world.settings.synchronous_mode


def test_a_tick_time_out_is_a_lost_simulator(tmp_path):
    env, server = make(tmp_path)
    env.reset(seed=0, options={"route_id": 0})
    server.tick_timeout_at = server.world.frame + 2
    with pytest.raises(SimulatorLost):
        drive(env, CRUISE)


def test_close_destroys_every_actor_and_gives_the_server_its_settings_back(tmp_path):
    env, server = make(tmp_path, carla={"background_vehicles": 2})
    env.reset(seed=0, options={"route_id": 0})
    spawned = list(server.world.actors)
    assert len(spawned) == 6  # ego, camera, collision, lane invasion, 2 background vehicles
    assert server.traffic_manager.synchronous and sum(a.autopilot for a in spawned) == 2
    env.step(CRUISE)
    env.close()
    assert server.world.actors == [] and set(server.destroyed) == set(spawned)
    assert not server.world.settings.synchronous_mode


def test_each_server_of_a_host_has_its_own_server_and_traffic_manager_port(tmp_path):
    config = carla_config(tmp_path, carla={"servers_per_host": 4})
    ports = [(c.port, c.traffic_manager_port) for c in map(config.carla.connection_for, range(4))]
    assert ports == [(2000, 8000), (2004, 8004), (2008, 8008), (2012, 8012)]
    with pytest.raises(ValueError, match="slot 4 out of range"):
        config.carla.connection_for(4)


def test_envs_of_one_host_claim_distinct_servers_whatever_their_global_index(tmp_path):
    # Actors 0 and 4 of a pool with 2 envs each on one 4-server host: env indices 0 and 8 are equal mod 4.
    config = carla_config(tmp_path, carla={"servers_per_host": 4, "slot_lock_dir": str(tmp_path / "slots")})
    first, second = (CarlaDriveEnv(config, i, carla_module=fake_carla.module()) for i in (0, 8))
    assert (first.connection.config.port, second.connection.config.port) == (2000, 2004)
    first.close()  # its server is free again: the next env asking for slot 0 gets it
    third = CarlaDriveEnv(config, 4, carla_module=fake_carla.module())
    assert third.connection.config.port == 2000
    second.close()
    third.close()


def test_backend_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="carla.route_files.*'bench2drive'"):
        make_env_config(backend="carla", suite="bench2drive")
    with pytest.raises(ConfigError, match="'backend'"):
        make_env_config(backend="sumo")
    with pytest.raises(ConfigError, match=r"'route_id': must be >= 0 and < 2 \(suite 'longest6' has 2 routes\), got 2"):
        carla_config(tmp_path, route_id=2)
    with pytest.raises(ConfigError, match="'backend'.*highway"):
        DriveEnv(carla_config(tmp_path))
    assert route_count(carla_config(tmp_path), "longest6") == 2


def test_the_env_factory_builds_the_carla_env_and_says_what_to_install(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "carla", None)  # as on a machine without the CARLA client
    with pytest.raises(ImportError, match=r"clear-rl\[carla\]"):
        DriveEnvFactory(carla_config(tmp_path))(0)


def test_stages_refuse_what_only_the_highway_backend_has(tmp_path):
    from clear.config import load_config
    from pipelines import evaluate, prep

    routes = tmp_path / "routes.xml"
    routes.write_text(ROUTES)  # two routes
    carla = ["env.backend=carla", f"env.carla.route_files.longest6={routes}", f"env.carla.route_files.train={routes}"]
    with pytest.raises(ConfigError, match="'num_routes': 16 routes asked, env.carla.route_files.train has 2"):
        load_config(prep.PrepConfig, prep.DEFAULT_CONFIG, carla)
    assert load_config(prep.PrepConfig, prep.DEFAULT_CONFIG, [*carla, "num_routes=2"]).env.backend == "carla"
    with pytest.raises(ConfigError, match="'video.routes'"):
        load_config(evaluate.EvaluateConfig, evaluate.DEFAULT_CONFIG, [*carla, "suites=[longest6]"])
    with pytest.raises(ConfigError, match="'env.carla.route_files'.*'bench2drive'"):
        load_config(evaluate.EvaluateConfig, evaluate.DEFAULT_CONFIG, [*carla, "video.routes=[]"])
    ok = load_config(
        evaluate.EvaluateConfig,
        evaluate.DEFAULT_CONFIG,
        [*carla, "suites=[longest6]", "video.routes=[]", "route_limit=1"],
    )
    assert ok.route_ids("longest6") == [0] and ok.policies["expert"] == "expert"  # the CARLA route expert's row


def test_privileged_state_reads_lane_lead_limit_and_command_from_the_map(tmp_path):
    from clear.envs.language import vqa
    from clear.envs.privileged import Privileged

    env, _ = make(tmp_path, carla={"background_vehicles": 3})  # at the spawn points x = 60, 120, 400
    env.reset(seed=0, options={"route_id": 0})
    state = env.privileged_state()
    assert (state.lane, state.lane_count) == (1, 2)  # the base lane, left of the second one
    assert state.lead_gap == pytest.approx(60.0 - 2 * fake_carla.VEHICLE_HALF_LENGTH, abs=1.0)  # moved 0.4 m
    assert state.speed_limit == pytest.approx(50.0 / 3.6) and state.command == 0
    assert vqa(state, "lane")[1] == "Lane 1 of 2, counted from the left."
    assert vqa(state, "speed_limit")[1] == "The speed limit is 50 km/h."
    assert isinstance(env, Privileged)
    # A lead past a road boundary (road 1 -> 2 at x = 30) is still the lead, as on highway-env's lanes.
    env.map.road_split = 30.0
    assert env.privileged_state().lead_gap == pytest.approx(state.lead_gap)
    env.map.road_split = 61.0  # the lead's road is the ego's own again, the next car is past 100 m
    assert env.privileged_state().lead_gap == pytest.approx(state.lead_gap)


def test_lb20_weather_keys_change_the_servers_weather_along_the_route(tmp_path):
    routes = tmp_path / "lb20.xml"
    routes.write_text(
        """<routes><route id="0" town="Town01">
          <weathers><weather route_percentage="0" cloudiness="0"/><weather route_percentage="100" cloudiness="100"/>
          </weathers><waypoints><position x="0" y="0" z="0"/><position x="120" y="0" z="0"/></waypoints>
        </route></routes>"""
    )
    config = make_env_config(
        backend="carla", suite="longest6", protocol="leaderboard", carla={"route_files": {"longest6": str(routes)}}
    )
    server = fake_carla.FakeServer()
    env = CarlaDriveEnv(
        config,
        0,
        carla_module=fake_carla.module(),
        route_planner=fake_carla.straight_route_planner,
        connection=CarlaConnection(config.carla.connection_for(0), client_factory=server.client),
    )
    env.reset(seed=0, options={"route_id": 0})
    assert server.world.weather.values == {"cloudiness": 0.0}
    clouds = []
    while True:
        *_, terminated, truncated, _ = env.step(CRUISE)
        clouds.append(server.world.weather.values["cloudiness"])
        if terminated or truncated:
            break
    assert clouds == sorted(clouds) and len(set(clouds)) > 20  # rising with the progress, step by step
    assert clouds[-1] == int(100.0 * env.progress / env.dense.length) >= 99  # whole percents of the route
