"""``CarlaDriveEnv``: the same driving task as ``clear/Drive-v0``, on a CARLA server (the real-scale backend).

Why one task on two simulators: the VLA, the residual policy, the rollout engine and the evaluate stage
read the observation ``Dict`` and write the action ``Box`` that ``DriveEnv`` defines, and score episodes with
``EpisodeMetrics``. This env keeps all of that, so ``env.backend: carla`` switches a stage without a code
change (``clear.envs.DriveEnvFactory``). What is CARLA's here: the world (one server per env, synchronous at
a fixed step, ``CarlaConnection``), the route (a Leaderboard route file, densified along the map's lanes),
the ego's camera, collision and lane-invasion sensors, and the Traffic Manager's background vehicles.

Shared with ``DriveEnv`` unchanged: the observation and action spaces, the waypoint controller g (pure
pursuit + speed PID in the CARLA world, whose handedness matches highway-env's: ``transforms``), the reward
(delta RC x soft penalties - P, ``reward.py``), the episode rules by ``protocol`` and the scoring
(``EpisodeMetrics`` + ``infractions.carla_summary`` for the LB2.0 penalties highway-env lacks).

Episode rules. Progress is the ego's arc length along the dense route (never decreasing); ``train``
(CaRL) ends the episode at a collision or on leaving the driving lanes, ``leaderboard`` counts each
collision event (LB2.0's de-duplication) and drives on. Both end it at route completion, at a route
deviation, when blocked and at the route's time limit (``protocol.RouteClock``): under ``leaderboard``
with ``route_limits: lb20``, LB2.0's own (30 m, 180 s below 0.1 m/s, 300 s + 10 % of the speed limit per
metre); otherwise farther than ``route_deviation_distance`` from the route, no progress for
``blocked_timeout_s``, and ``seconds_per_metre`` x length + ``initial_seconds`` (Leaderboard 1.0's route
timeout, 0.8 s/m + 5 s). Red lights are the Leaderboard's
rule (``red_lights.RedLightCriterion``): a penalty under ``leaderboard``, the episode's end (with -P) under
``train``; stop signs likewise by scenario_runner's ``RunningStopTest`` rule (``stop_signs``).

The expert (prep's labels, evaluate's expert row): ``expert_action()`` drives by the route expert
(``clear.envs.route_expert``) on ``route_view()``: the dense route ahead, the lead in the ego's lane, the
next red or amber light's stop line and the next stop sign not yet stopped at.

Not verified here (no CARLA server on the development machine): everything that talks to a server. The
tests drive this env against a fake ``carla`` module that implements the calls it makes.
The queries that only read the world are ``world_view.CarlaWorldView``'s, the spawning ``spawning``'s.
"""

from __future__ import annotations

import importlib
import logging
import math
import queue
from typing import Any

import gymnasium as gym
import numpy as np

from clear.config import config_section, validate_section
from clear.envs.carla.config import CarlaBackendConfig
from clear.envs.carla.connection import CarlaConnection
from clear.envs.carla.infractions import (
    CarlaInfractions,
    carla_summary,
    crossed_road_edge,
    lane_flags,
    new_episode_metrics,
)
from clear.envs.carla.red_lights import RedLightCriterion
from clear.envs.carla.route_plan import DenseRoute, RoutePlanner, global_route_planner
from clear.envs.carla.route_xml import CarlaRoute, load_routes, route_by_id, weather_at
from clear.envs.carla.server_slots import ServerSlot, claim_server_slot
from clear.envs.carla.spawning import spawn_ego, spawn_sensors, spawn_traffic
from clear.envs.carla.stop_signs import StopSignCriterion
from clear.envs.carla.transforms import eta_to_pedals, steer_angle_to_carla, world_to_ego
from clear.envs.carla.world_view import CarlaWorldView
from clear.envs.controller import WaypointController
from clear.envs.drive_env import checked_action, drive_prompt, drive_spaces  # the task both backends share
from clear.envs.metrics import comfort_violations
from clear.envs.protocol import RouteClock, route_end
from clear.envs.reward import progress_term, soft_penalties, step_reward

log = logging.getLogger(__name__)

SENSOR_WAIT_S = 10.0  # longest wait for the camera frame of a tick [s]


def import_carla() -> Any:
    try:
        return importlib.import_module("carla")
    except ImportError as error:
        raise ImportError("env.backend 'carla' needs the CARLA client: pip install 'clear-rl[carla]'") from error


class CarlaDriveEnv(CarlaWorldView, gym.Env):
    """``DriveEnv``'s task on CARLA. ``config``: a validated ``DriveEnvConfig`` with ``backend: carla``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        config: Any,
        index: int = 0,
        *,
        carla_module: Any = None,
        route_planner: RoutePlanner | None = None,
        connection: CarlaConnection | None = None,
    ):
        self.config = config
        self.backend: CarlaBackendConfig = config.carla
        validate_section("carla", self.backend)
        self.carla = carla_module if carla_module is not None else import_carla()
        self._plan: RoutePlanner = route_planner or self._global_route_planner
        with config_section("carla"):
            self.routes = load_routes(self.backend.route_file(config.suite))
        timing = connection.config if connection is not None else self.backend.connection
        self.ticks_per_step = timing.ticks_per_step(config.policy_frequency)
        self.tick_dt = timing.fixed_delta_seconds
        self.step_dt = 1.0 / config.policy_frequency
        self.anchors_x = np.asarray(config.anchors_x, dtype=float)
        self.action_space: gym.spaces.Box
        self.action_space, self.observation_space = drive_spaces(config)
        self.controller = WaypointController(config.controller)
        # After every check that can refuse the config, so a refused env holds no server of its host.
        self.server_slot: ServerSlot | None = None
        if connection is None:
            with config_section("carla"):
                self.server_slot = claim_server_slot(self.backend, index)
            try:
                connection = CarlaConnection(self.server_slot.connection)
            except BaseException:
                self.server_slot.release()
                raise
        self.connection = connection
        self._actors: list[Any] = []
        self._sensors: list[Any] = []
        self.route: CarlaRoute | None = None
        self.done = False

    def _global_route_planner(self, world_map: Any, keypoints: np.ndarray, resolution: float) -> list:
        return global_route_planner(self.carla, world_map, keypoints, resolution)

    # -- episode setup ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._destroy_actors()
        options = options or {}
        route_id = options.get("route_id", self.config.route_id)
        if route_id is None:
            route = self.routes[int(self.np_random.integers(0, len(self.routes)))]
        else:
            route = self.routes[int(route_id)] if isinstance(route_id, int) else route_by_id(self.routes, route_id)
        self.route = route
        world = self._world_for(route.town)
        # The weather at the route's start; LB1.0 without <weather> drives CARLA's default WeatherParameters(),
        # as the LB1.0 route parser does. LB2.0's keys change it along the route (_follow_weather).
        self._weather_percent = 0
        world.set_weather(self.carla.WeatherParameters(**weather_at(route.weathers, 0.0)))
        self.map = world.get_map()
        self.dense = DenseRoute.from_waypoints(self._plan(self.map, route.waypoints, self.backend.route_resolution))
        self.ego = spawn_ego(self.carla, world, self.backend.ego_blueprint, self.dense, self.route)
        self._actors.append(self.ego)
        size, backend = (self.config.image_width, self.config.image_height), self.backend
        sensors = spawn_sensors(self.carla, world, self.ego, size, backend.camera_fov, backend.camera_position)
        self._sensors, self._images, self._collisions, self._invasions = sensors
        start, rng = self.dense.points[0], self.np_random
        spawn_traffic(world, self.map, self.connection, backend.background_vehicles, start, rng, self._actors)
        self.red_lights = RedLightCriterion(world, self.map, self.carla.TrafficLightState.Red)
        self.stop_signs = StopSignCriterion(world, self.map)
        self.max_steer_deg = float(self.ego.get_physics_control().wheels[0].max_steer_angle)
        self.time = 0.0
        self.progress = 0.0
        self.route_clock = RouteClock.for_route(
            self.config.protocol,
            self.config.route_limits,
            self.backend.route_deviation_distance,
            self.config.blocked_timeout_s,
            self.backend.seconds_per_metre * self.dense.length + self.backend.initial_seconds,
        )
        self.metrics = new_episode_metrics(self.dense.length, self.step_dt, self.config.protocol)
        self.infractions = CarlaInfractions(self.metrics)
        self.controller.reset()
        self.last_command: np.ndarray | None = None
        self.done = False
        self._expert_controller = WaypointController(self.config.controller)  # the control arm's expert
        self._expert_reason = "follow"
        self._obeyed_stop_signs: set[int] = set()  # signs the ego has stopped at (until it is PROXIMITY away)
        self._amber_choices: dict[int, bool] = {}  # light id -> stop? decided once per amber phase
        frame = self.connection.tick()  # sensors deliver from the first tick on
        self.trajectory: list[tuple[float, float, float, float, float]] = []  # (t, x, y, heading, speed) per tick
        self.step_frames: list[int] = [0]  # trajectory index at each policy step (prep's labels)
        self._record_pose()
        self._image = self._camera_image(frame)
        self._drain_events()  # contacts while spawning are not the policy's
        return self._observation(), self._info()

    def _world_for(self, town: str) -> Any:
        world = self.connection.connect()
        name = str(world.get_map().name)
        if name.split("/")[-1] != town:
            world = self.connection.load_world(town)
        return world

    # -- stepping ---------------------------------------------------------------------------------------
    def step(self, action: Any):
        if self.route is None:
            raise RuntimeError("call reset() before step()")
        if self.done:
            raise RuntimeError("episode is over: call reset() before step()")
        a = checked_action(action, self.action_space, self.config.action_space)
        cfg = self.config
        position, heading, _ = self._pose()
        if cfg.action_space == "waypoint":
            self.controller.set_command(self.anchors_x, a[:-1], a[-1], position, heading)
            self.last_command = a.copy()
        start = position.copy()
        collided = False
        broke_rule: str | None = None  # a traffic rule's infraction this step (red light, stop sign)
        frame = 0
        for _ in range(self.ticks_per_step):
            position, heading, speed = self._pose()
            if cfg.action_space == "waypoint":
                steer, eta = self.controller.control(position, heading, speed, self.tick_dt)
            else:
                steer, eta = float(a[0]), float(a[1])
            throttle, brake = eta_to_pedals(eta)
            carla_steer = steer_angle_to_carla(steer * cfg.controller.max_steer, self.max_steer_deg)
            self.ego.apply_control(self.carla.VehicleControl(throttle=throttle, steer=carla_steer, brake=brake))
            frame = self.connection.tick()
            self.time += self.tick_dt
            self._record_pose()
            location = self._location()
            self.infractions.tick(self.time, location)
            collided |= self._count_collisions(location)
            for name, criterion in (("red_light", self.red_lights), ("stop_sign", self.stop_signs)):
                if criterion.update(self.ego):
                    self.infractions.event(name)
                    broke_rule = name
            if (collided or broke_rule) and cfg.protocol == "train":
                break
        self.step_frames.append(len(self.trajectory) - 1)
        self._image = self._camera_image(frame)
        return self._transition(start, collided, broke_rule)

    def _follow_weather(self) -> None:
        """LB2.0's weather keys along the route: set the interpolated weather at each whole percent reached
        (the leaderboard sets it every tick; a percent of a 1 km route is 10 m, a few policy steps, and each
        set is a server call)."""
        route = self.route
        if route is None or len(route.weathers) < 2:
            return
        percent = int(100.0 * self.progress / self.dense.length)
        if percent != self._weather_percent:
            self._weather_percent = percent
            self.connection.world.set_weather(self.carla.WeatherParameters(**weather_at(route.weathers, percent)))

    def _count_collisions(self, location: np.ndarray) -> bool:
        """Count this tick's collision events (LB2.0 de-duplication); True if one was an infraction."""
        events, self._collisions[:] = list(self._collisions), []
        speed = self._pose()[2]
        counted = False
        for event in events:
            other = event.other_actor
            name = self.infractions.collision(int(other.id), str(other.type_id), self.time, location, speed)
            counted |= name is not None
        return counted

    def _transition(self, start: np.ndarray, collided: bool, broke_rule: str | None = None):
        cfg = self.config
        position, heading, speed = self._pose()
        candidate, off_route = self.dense.project(position, self.progress)
        previous = self.progress
        if candidate > self.progress + 0.01:
            self.progress = min(candidate, self.dense.length)
        self.metrics.progress = self.progress
        delta_rc = (self.progress - previous) / self.dense.length
        self._follow_weather()
        lane = self.map.get_waypoint(
            self._carla_location(), project_to_road=False, lane_type=self.carla.LaneType.Driving
        )
        invaded = [m for e in self._invasions for m in e.crossed_lane_markings]
        self._invasions[:] = []
        on_lane = lane is not None
        on_route_lane = on_lane and (int(lane.road_id), int(lane.lane_id)) in self.dense.lanes_near(self.progress)
        on_route, off_road = lane_flags(on_route_lane, on_lane, cfg.protocol)
        speed_limit = self._speed_limit()
        self.route_clock.tick(self.time, self.progress - previous, speed, speed_limit)
        traffic, background = self._traffic_speeds(position, heading)
        self.metrics.record_step(
            speed,
            heading,
            float(np.linalg.norm(position - start)),
            on_route,
            speed_limit,
            traffic,
            background,
            off_road=off_road,
        )
        termination: str | None = None
        penalised = collided or broke_rule is not None
        if cfg.protocol == "train" and collided:
            termination = "collision"
        elif cfg.protocol == "train" and broke_rule is not None:
            termination = broke_rule  # CaRL ends the episode at a red light or stop sign (TRAIN_ENDING)
        elif off_road:  # train only (lane_flags): CaRL ends the episode on leaving the road
            self.metrics.add_infraction("collision_layout")
            termination, penalised = "off_road", True
        truncated = False
        if termination is None:
            clock = self.route_clock
            deviated = off_route > clock.deviation_m
            termination, truncated = route_end(self.metrics, deviated, clock, self.time)
        comfortable = not comfort_violations(
            np.array(self.metrics.speeds[-5:]), np.array(self.metrics.headings[-5:]), self.step_dt
        )[-1:].any()
        lateral = self._lane_centre_offset(lane, position) if lane is not None else 0.0
        penalties = soft_penalties(
            cfg.reward, speed, speed_limit, self._time_to_collision(position, heading, speed), lateral, comfortable
        )
        reward = step_reward(cfg.reward, progress_term(cfg.reward, delta_rc, self.dense.length), penalties, penalised)
        terminated = termination is not None and not truncated
        self.done = terminated or truncated
        info = self._info()
        info["soft_penalties"] = penalties.__dict__.copy()
        info["delta_route_completion"] = delta_rc
        info["crossed_road_edge"] = crossed_road_edge(invaded)
        if self.done:
            assert termination is not None
            metrics = carla_summary(self.metrics, termination)
            metrics["ability_success"] = bool(metrics["success"])  # no per-ability rule on CARLA routes yet
            info["episode_metrics"] = metrics
        return self._observation(), reward, terminated, bool(truncated), info

    # -- state (the queries are CarlaWorldView's) ---------------------------------------------------------
    def _record_pose(self) -> None:
        position, heading, speed = self._pose()
        self.trajectory.append((self.time, float(position[0]), float(position[1]), heading, speed))

    def _camera_image(self, frame: int) -> np.ndarray:
        """The camera's RGB image of ``frame`` (CARLA sends BGRA; older frames in the queue are dropped)."""
        while True:
            try:
                image = self._images.get(timeout=SENSOR_WAIT_S)
            except queue.Empty:
                raise RuntimeError(f"no camera image for frame {frame} within {SENSOR_WAIT_S} s") from None
            if int(image.frame) >= frame:
                break
        bgra = np.frombuffer(bytes(image.raw_data), dtype=np.uint8).reshape(image.height, image.width, 4)
        return np.ascontiguousarray(bgra[:, :, 2::-1])

    def _drain_events(self) -> None:
        self._collisions[:] = []
        self._invasions[:] = []

    # -- observation / info ------------------------------------------------------------------------------
    def target_points(self, position: np.ndarray, heading: float) -> np.ndarray:
        points = np.array([self.dense.point_at(self.progress + d) for d in self.config.target_point_distances])
        return world_to_ego(points, position, math.degrees(heading))

    def _observation(self) -> dict:
        position, heading, speed = self._pose()
        speed_limit = self._speed_limit()
        command = self.dense.commands[self.dense.index_at(self.progress)]
        return {
            "image": self._image,
            "speed": np.array([speed], dtype=np.float32),
            "target_points": self.target_points(position, heading).astype(np.float32),
            "command": command,
            "speed_limit": np.array([speed_limit], dtype=np.float32),
            "prompt": drive_prompt(speed, speed_limit, command),
        }

    def _info(self) -> dict:
        assert self.route is not None
        return {
            "suite": self.config.suite,
            "route_id": self.routes.index(self.route),
            "ability": None,
            "route_completion": self.metrics.route_completion,
            "progress": self.progress,
            "time": self.time,
        }

    def render(self) -> np.ndarray | None:
        return self._image if self.route is not None else None

    # -- teardown ----------------------------------------------------------------------------------------
    def _destroy_actors(self) -> None:
        for sensor in self._sensors:
            sensor.stop()
        actors, self._sensors, self._actors = [*self._sensors, *self._actors], [], []
        if actors and self.connection.connected:
            destroy = self.carla.command.DestroyActor
            self.connection.client.apply_batch_sync([destroy(a) for a in actors], True)

    def close(self) -> None:
        try:
            if self.connection.connected:
                self._destroy_actors()
        finally:
            self.connection.close()
            if self.server_slot is not None:
                self.server_slot.release()
