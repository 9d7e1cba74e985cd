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
deviation (farther than ``route_deviation_distance`` from the route, LB's ``InRouteTest``), when blocked
(no progress for ``blocked_timeout_s``) and at the route's time limit (``seconds_per_metre`` x length +
``initial_seconds``: Leaderboard 1.0's route timeout, 0.8 s/m + 5 s). Red lights are the Leaderboard's
rule (``red_lights.RedLightCriterion``): a penalty under ``leaderboard``, the episode's end (with -P) under
``train``; stop signs likewise by scenario_runner's ``RunningStopTest`` rule (``stop_signs``).

The expert (prep's labels, evaluate's expert row): ``expert_action()`` drives by the route expert
(``clear.envs.route_expert``) on ``route_view()``: the dense route ahead, the lead in the ego's lane, the
next red or amber light's stop line and the next stop sign not yet stopped at.

Not verified here (no CARLA server on the development machine): everything that talks to a server. The
tests drive this env against a fake ``carla`` module that implements the calls it makes.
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
from clear.envs.carla.stop_signs import PROXIMITY, StopSign, StopSignCriterion, inside_box
from clear.envs.carla.transforms import eta_to_pedals, steer_angle_to_carla, world_to_ego
from clear.envs.controller import WaypointController
from clear.envs.metrics import comfort_violations
from clear.envs.privileged import PrivilegedState
from clear.envs.protocol import route_end
from clear.envs.reward import progress_term, soft_penalties, step_reward
from clear.envs.route_expert import RouteView, must_stop_for_amber, must_stop_for_red, plan

log = logging.getLogger(__name__)

SENSOR_WAIT_S = 10.0  # longest wait for the camera frame of a tick [s]
LEAD_HALF_WIDTH = 1.8  # a vehicle ahead within this lateral distance [m] is the lead for the TTC factor
LEAD_LOOKAHEAD_M, LEAD_LOOKAHEAD_STEP_M = 100.0, 5.0  # the privileged lead: this far along the lane ahead
EXPERT_PATH_M = 40.0  # the route expert sees the route this far ahead (past the last anchor, 20 m)
# Stop lines up to 60 m + 4 s of driving ahead are the expert's: past IDM's desired gap to a standing
# obstacle (about 100 m at 20 m/s), so a red light comes into view before it needs more than comfortable braking.
EXPERT_STOP_LOOKAHEAD_M, EXPERT_STOP_LOOKAHEAD_S = 60.0, 4.0
STOP_LINE_ON_ROUTE_M = 2.5  # a stop line's centre this close to the route is on it


def import_carla() -> Any:
    try:
        return importlib.import_module("carla")
    except ImportError as error:
        raise ImportError("env.backend 'carla' needs the CARLA client: pip install 'clear-rl[carla]'") from error


class CarlaDriveEnv(gym.Env):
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
        # DriveEnv's spaces and action check, shared (imported here: drive_env imports this module)
        from clear.envs.drive_env import checked_action, drive_spaces

        self._checked_action = checked_action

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
        self.ego = self._spawn_ego(world)
        self._spawn_sensors(world)
        self._spawn_traffic(world)
        self.red_lights = RedLightCriterion(world, self.map, self.carla.TrafficLightState.Red)
        self.stop_signs = StopSignCriterion(world, self.map)
        self.max_steer_deg = float(self.ego.get_physics_control().wheels[0].max_steer_angle)
        self.time = 0.0
        self.progress = 0.0
        self._last_progress_gain_time = 0.0
        self.time_limit = self.backend.seconds_per_metre * self.dense.length + self.backend.initial_seconds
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

    def _spawn_ego(self, world: Any) -> Any:
        carla = self.carla
        blueprint = world.get_blueprint_library().find(self.backend.ego_blueprint)
        blueprint.set_attribute("role_name", "hero")
        start, ahead = self.dense.points[0], self.dense.points[min(1, len(self.dense.points) - 1)]
        yaw = math.degrees(math.atan2(ahead[1] - start[1], ahead[0] - start[0]))
        z = float(self.route.waypoints[0][2]) + 0.5 if self.route is not None else 0.5
        transform = carla.Transform(carla.Location(x=float(start[0]), y=float(start[1]), z=z), carla.Rotation(yaw=yaw))
        ego = world.spawn_actor(blueprint, transform)
        self._actors.append(ego)
        return ego

    def _spawn_sensors(self, world: Any) -> None:
        carla, cfg = self.carla, self.config
        library = world.get_blueprint_library()
        camera_bp = library.find("sensor.camera.rgb")
        camera_bp.set_attribute("image_size_x", str(cfg.image_width))
        camera_bp.set_attribute("image_size_y", str(cfg.image_height))
        camera_bp.set_attribute("fov", str(self.backend.camera_fov))
        x, y, z = self.backend.camera_position
        mount = carla.Transform(carla.Location(x=x, y=y, z=z), carla.Rotation())
        self._images: queue.Queue = queue.Queue()
        self._collisions: list[Any] = []
        self._invasions: list[Any] = []
        camera = world.spawn_actor(camera_bp, mount, attach_to=self.ego)
        camera.listen(self._images.put)
        collision = world.spawn_actor(library.find("sensor.other.collision"), carla.Transform(), attach_to=self.ego)
        collision.listen(self._collisions.append)
        invasion = world.spawn_actor(library.find("sensor.other.lane_invasion"), carla.Transform(), attach_to=self.ego)
        invasion.listen(self._invasions.append)
        self._sensors = [camera, collision, invasion]

    def _spawn_traffic(self, world: Any) -> None:
        count = self.backend.background_vehicles
        if count == 0:
            return
        manager = self.connection.client.get_trafficmanager(self.connection.config.traffic_manager_port)
        manager.set_synchronous_mode(True)
        manager.set_random_device_seed(int(self.np_random.integers(0, 2**31 - 1)))
        blueprints = [b for b in world.get_blueprint_library().filter("vehicle.*")]
        spawn_points = list(self.map.get_spawn_points())
        start = self.dense.points[0]
        spawn_points = [p for p in spawn_points if math.hypot(p.location.x - start[0], p.location.y - start[1]) > 10.0]
        order = self.np_random.permutation(len(spawn_points))
        for i in order[:count]:
            blueprint = blueprints[int(self.np_random.integers(0, len(blueprints)))]
            blueprint.set_attribute("role_name", "background")
            vehicle = world.try_spawn_actor(blueprint, spawn_points[int(i)])
            if vehicle is not None:
                vehicle.set_autopilot(True, self.connection.config.traffic_manager_port)
                self._actors.append(vehicle)

    # -- stepping ---------------------------------------------------------------------------------------
    def step(self, action: Any):
        if self.route is None:
            raise RuntimeError("call reset() before step()")
        if self.done:
            raise RuntimeError("episode is over: call reset() before step()")
        a = self._checked_action(action, self.action_space, self.config.action_space)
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
        cfg, backend = self.config, self.backend
        position, heading, speed = self._pose()
        candidate, off_route = self.dense.project(position, self.progress)
        previous = self.progress
        if candidate > self.progress + 0.01:
            self.progress = min(candidate, self.dense.length)
            self._last_progress_gain_time = self.time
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
            deviated = off_route > backend.route_deviation_distance
            stalled = self.time - self._last_progress_gain_time
            termination, truncated = route_end(
                self.metrics, deviated, stalled, cfg.blocked_timeout_s, self.time, self.time_limit
            )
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

    # -- state -----------------------------------------------------------------------------------------
    def _pose(self) -> tuple[np.ndarray, float, float]:
        """(world x, y), heading [rad] (= radians(yaw): ``transforms``), speed [m/s] of the ego."""
        transform = self.ego.get_transform()
        velocity = self.ego.get_velocity()
        position = np.array([transform.location.x, transform.location.y], dtype=float)
        speed = math.sqrt(velocity.x**2 + velocity.y**2 + velocity.z**2)
        return position, math.radians(transform.rotation.yaw), speed

    def _record_pose(self) -> None:
        position, heading, speed = self._pose()
        self.trajectory.append((self.time, float(position[0]), float(position[1]), heading, speed))

    def other_vehicle_positions(self) -> dict[int, np.ndarray]:
        """World (x, y) of every other vehicle, by actor id (prep's open-loop collision labels)."""
        positions = {}
        for other in self._others():
            location = other.get_transform().location
            positions[int(other.id)] = np.array([location.x, location.y], dtype=float)
        return positions

    def _location(self) -> np.ndarray:
        location = self.ego.get_transform().location
        return np.array([location.x, location.y, location.z], dtype=float)

    def _speed_limit(self) -> float:
        """The posted limit where the ego is [m/s] (CARLA gives km/h)."""
        return float(self.ego.get_speed_limit()) / 3.6

    def _ego_lane(self) -> Any:
        """The driving lane nearest the ego (projected onto the road), None where the map has none."""
        return self.map.get_waypoint(
            self._carla_location(), project_to_road=True, lane_type=self.carla.LaneType.Driving
        )

    def _carla_location(self) -> Any:
        return self.ego.get_transform().location

    def _lane_centre_offset(self, lane: Any, position: np.ndarray) -> float:
        centre = lane.transform.location
        relative = world_to_ego(np.array([[centre.x, centre.y]]), position, lane.transform.rotation.yaw)
        return float(relative[0, 1])

    def _others(self) -> list[Any]:
        return [a for a in self._actors if a is not self.ego]

    def _traffic_speeds(self, position: np.ndarray, heading: float) -> tuple[float | None, float | None]:
        nearby, every = [], []
        for other in self._others():
            location, velocity = other.get_transform().location, other.get_velocity()
            speed = math.hypot(velocity.x, velocity.y)
            every.append(speed)
            yaw = math.radians(other.get_transform().rotation.yaw)
            if (
                math.hypot(location.x - position[0], location.y - position[1]) < 50.0
                and abs(math.cos(yaw - heading)) > 0.7
            ):
                nearby.append(speed)
        return (float(np.mean(nearby)) if nearby else None), (float(np.mean(every)) if every else None)

    def _time_to_collision(self, position: np.ndarray, heading: float, speed: float) -> float:
        best = math.inf
        for other in self._others():
            transform, velocity = other.get_transform(), other.get_velocity()
            relative = world_to_ego(
                np.array([[transform.location.x, transform.location.y]]), position, math.degrees(heading)
            )[0]
            if relative[0] <= 0 or abs(relative[1]) > LEAD_HALF_WIDTH:
                continue
            closing = speed - (velocity.x * math.cos(heading) + velocity.y * math.sin(heading))
            if closing > 0.1:
                best = min(best, max(relative[0] - 4.5, 0.0) / closing)  # minus about one car length
        return best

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

    # -- privileged state (clear.envs.privileged) ----------------------------------------------------------
    def privileged_state(self) -> PrivilegedState:
        """The ground truth language targets talk about, from CARLA's map and actors."""
        if self.route is None:
            raise RuntimeError("call reset() before privileged_state()")
        position, heading, _ = self._pose()
        lane = self._ego_lane()
        if lane is None:  # no driving lane anywhere near (project_to_road found none)
            raise RuntimeError("privileged_state(): the ego is on no driving lane of the map")
        left = self._same_way_lanes(lane, "get_left_lane")
        right = self._same_way_lanes(lane, "get_right_lane")
        return PrivilegedState(
            lead_gap=self._lead_gap(lane, position, heading),
            lane=left + 1,
            lane_count=left + 1 + right,
            speed_limit=self._speed_limit(),
            command=int(self.dense.commands[self.dense.index_at(self.progress)]),
        )

    def _same_way_lanes(self, lane: Any, step: str) -> int:
        """Driving lanes beside ``lane`` on one side that run its way (CARLA: lane ids of the same sign)."""
        count, current = 0, lane
        for _ in range(16):  # no road has more; a map loop must not hang the env
            current = getattr(current, step)()
            if current is None or current.lane_type != self.carla.LaneType.Driving:
                break
            if (current.lane_id > 0) != (lane.lane_id > 0):
                break
            count += 1
        return count

    def _lanes_ahead(self, lane: Any) -> set[tuple[int, int]]:
        """(road, lane) ids of the ego's lane and its continuations up to LEAD_LOOKAHEAD_M ahead (every branch
        at a junction), so a lead just past a road boundary is still in the ego's lane, as on highway-env."""
        found = {(lane.road_id, lane.lane_id)}
        frontier = [lane]
        for _ in range(int(LEAD_LOOKAHEAD_M / LEAD_LOOKAHEAD_STEP_M)):
            frontier = [ahead for w in frontier for ahead in (w.next(LEAD_LOOKAHEAD_STEP_M) or [])][:8]
            found |= {(w.road_id, w.lane_id) for w in frontier}
        return found

    def _lead(
        self, lane: Any, position: np.ndarray, heading: float, lanes: set[tuple[int, int]] | None = None
    ) -> tuple[float, Any] | None:
        """(bumper-to-bumper gap, actor) of the nearest vehicle ahead in ``lanes`` (default: the ego's lane and
        every continuation of it, ``_lanes_ahead``), None if there is none."""
        best: tuple[float, Any] | None = None
        ego_half = float(self.ego.bounding_box.extent.x)
        lanes = self._lanes_ahead(lane) if lanes is None else lanes
        for other in self._others():
            location = other.get_transform().location
            relative = world_to_ego(np.array([[location.x, location.y]]), position, math.degrees(heading))[0]
            if not 0 < relative[0] <= LEAD_LOOKAHEAD_M:
                continue
            their = self.map.get_waypoint(location, project_to_road=True, lane_type=self.carla.LaneType.Driving)
            if their is None or (their.road_id, their.lane_id) not in lanes:
                continue
            gap = float(relative[0]) - ego_half - float(other.bounding_box.extent.x)
            if best is None or gap < best[0]:
                best = (gap, other)
        return best

    def _lead_gap(self, lane: Any, position: np.ndarray, heading: float) -> float | None:
        lead = self._lead(lane, position, heading)
        return None if lead is None else lead[0]

    # -- the route expert (clear.envs.route_expert) ------------------------------------------------------
    def route_view(self) -> RouteView:
        """The route expert's inputs, from the dense route, the map, the actors and the lights."""
        if self.route is None:
            raise RuntimeError("call reset() before route_view()")
        position, heading, speed = self._pose()
        first = self.dense.index_at(self.progress)
        last = self.dense.index_at(self.progress + EXPERT_PATH_M) + 2
        path = world_to_ego(self.dense.points[first:last], position, math.degrees(heading))
        lane = self._ego_lane()
        lead = None
        if lane is not None:  # the ego lane's continuations the route takes (not a junction's other branches)
            on_route = self.dense.lanes_near(self.progress, LEAD_LOOKAHEAD_M) | {(lane.road_id, lane.lane_id)}
            lead = self._lead(lane, position, heading, self._lanes_ahead(lane) & on_route)
        lead_speed = 0.0
        if lead is not None:
            velocity = lead[1].get_velocity()
            lead_speed = max(0.0, velocity.x * math.cos(heading) + velocity.y * math.sin(heading))
        stop_distance, stop_reason = self._stop_ahead(speed)
        return RouteView(
            path=path,
            speed=speed,
            speed_limit=self._speed_limit(),
            lead_gap=None if lead is None else lead[0],
            lead_speed=lead_speed,
            stop_distance=stop_distance,
            stop_reason=stop_reason,
        )

    def _along_route(self, point: tuple[float, float], lookahead: float) -> float | None:
        """Metres along the route from the ego's front bumper to ``point``, None if it is not on the route
        within ``lookahead`` ahead."""
        s, distance = self.dense.project(np.asarray(point, dtype=float), self.progress, lookahead / 2)
        if distance > STOP_LINE_ON_ROUTE_M or s > self.progress + lookahead:
            return None
        return s - self.progress - float(self.ego.bounding_box.extent.x)

    def _to_stop_sign(self, sign: StopSign, lookahead: float) -> float | None:
        """Metres along the route from the ego's front bumper to where the route enters the sign's trigger
        volume (the box ``StopSignCriterion`` tests), None if the route does not within ``lookahead``."""
        first = self.dense.index_at(self.progress)
        last = self.dense.index_at(self.progress + lookahead) + 1
        for k in range(first, last):
            if inside_box(tuple(self.dense.points[k]), sign.centre, sign.extent):
                return float(self.dense.cumulative[k]) - self.progress - float(self.ego.bounding_box.extent.x)
        return None

    def _stop_sign_ahead(self, lookahead: float) -> list[tuple[float, str]]:
        """The next stop sign's stop, as ``StopSignCriterion`` judges it: a sign is obeyed once the ego stood
        still while the criterion targeted it. The criterion targets one sign at a time, so while its target
        is obeyed no other sign can be, and the expert drives on until the target clears."""
        signs = self.stop_signs
        if signs.target is not None and signs.stopped:
            self._obeyed_stop_signs.add(int(signs.target.actor.id))
            return []
        location = self._carla_location()
        stops = []
        for sign in signs.signs:
            sign_id = int(sign.actor.id)
            if math.hypot(sign.location[0] - location.x, sign.location[1] - location.y) > PROXIMITY:
                self._obeyed_stop_signs.discard(sign_id)  # a route that comes back stops there again
                continue
            to_sign = self._to_stop_sign(sign, lookahead) if sign_id not in self._obeyed_stop_signs else None
            if to_sign is not None:
                stops.append((to_sign, "stop sign"))
        return stops

    def _stop_ahead(self, speed: float) -> tuple[float | None, str]:
        """(distance, reason) to the nearest stop line the ego must stop at (see ``clear.envs.route_expert``)."""
        stops: list[tuple[float, str]] = []
        lights = self.carla.TrafficLightState
        lookahead = EXPERT_STOP_LOOKAHEAD_M + EXPERT_STOP_LOOKAHEAD_S * speed
        route_lanes = self.dense.lanes_near(self.progress, lookahead)
        for entry in self.red_lights.lights:
            state, light_id = entry.light.state, int(entry.light.id)
            if state != lights.Yellow:
                self._amber_choices.pop(light_id, None)  # the next amber phase is decided afresh
            if state not in (lights.Red, lights.Yellow):
                continue
            for line in entry.stops:
                if (line.road_id, line.lane_id) not in route_lanes:
                    continue
                centre = ((line.left[0] + line.right[0]) / 2, (line.left[1] + line.right[1]) / 2)
                distance = self._along_route(centre, lookahead)
                if distance is None:
                    continue
                if state == lights.Red:
                    stop = must_stop_for_red(distance, speed)
                else:
                    stop = self._amber_choices.setdefault(light_id, must_stop_for_amber(distance, speed))
                if stop:
                    stops.append((distance, "red light" if state == lights.Red else "amber light"))
        stops.extend(self._stop_sign_ahead(lookahead))
        if not stops:
            return None, ""
        return min(stops)

    def expert_action(self) -> np.ndarray:
        """The route expert's action for the current state, in this env's action space."""
        cfg = self.config
        view = self.route_view()
        lateral, v_cmd, self._expert_reason = plan(view, self.anchors_x, cfg.lateral_limit, cfg.controller.speed_kp)
        v_cmd = float(np.clip(v_cmd, cfg.min_speed_command, cfg.max_speed_command))
        if cfg.action_space == "waypoint":
            return np.concatenate([lateral, [v_cmd]]).astype(np.float32)
        position, heading, speed = self._pose()
        self._expert_controller.set_command(self.anchors_x, lateral, v_cmd, position, heading)
        steer, eta = self._expert_controller.control(position, heading, speed, self.step_dt)
        return np.array([steer, eta], dtype=np.float32)

    @property
    def expert_reason(self) -> str:
        """Why the expert chose its last action ("follow", "brake for lead", "red light", ...): IL commentary."""
        return self._expert_reason

    # -- observation / info ------------------------------------------------------------------------------
    def target_points(self, position: np.ndarray, heading: float) -> np.ndarray:
        points = np.array([self.dense.point_at(self.progress + d) for d in self.config.target_point_distances])
        return world_to_ego(points, position, math.degrees(heading))

    def _observation(self) -> dict:
        from clear.envs.drive_env import drive_prompt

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
