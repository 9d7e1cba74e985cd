"""``clear/Drive-v0``: highway-env scenarios as route-following driving tasks, like the paper's CARLA setup.

Observation (``Dict``): an RGB camera image around the ego, ego speed, navigation (the next route target
points in the ego frame, a high-level command, the posted speed limit) and a language prompt.
Actions, by config:
- ``waypoint``: the executed waypoint command u_wp = [y^1..y^m, v_cmd] at the fixed longitudinal anchors
  x_anc (ego frame, y left); the controller g turns it into (steer, eta) at every simulation frame.
- ``control``: direct (steer, eta), steer > 0 left, eta in [-1, 1] merging throttle and brake.
Reward: delta RC x soft penalties - terminal penalty (``reward.py``). Episode metrics (``metrics.py``)
are returned in ``info["episode_metrics"]`` at the end of every episode, with Bench2Drive's
``ability_success`` (``DriveEnv.ability_success``). Episode rules by ``protocol``
(``protocol.py``): ``train`` ends an episode on collision / off-road (CaRL); ``leaderboard`` penalises
each collision event and excursion and drives on, as CARLA Leaderboard 2.0 does.
"""

from __future__ import annotations

import string
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from clear.config import ConfigError, config_section, describe_config_error, validate_section
from clear.envs.camera import EGO_COLOR, WAYPOINT_COLORS, BevCamera
from clear.envs.carla.config import CarlaBackendConfig
from clear.envs.controller import (
    ControllerConfig,
    WaypointController,
    eta_to_acceleration,
    steer_to_angle,
    world_to_ego,
)
from clear.envs.metrics import EpisodeMetrics, comfort_violations
from clear.envs.privileged import PrivilegedState
from clear.envs.protocol import PROTOCOLS, CollisionLog, contact_events, resolve_contacts, route_end
from clear.envs.reward import RewardConfig, progress_term, soft_penalties, step_reward
from clear.envs.roads import RouteGeometry
from clear.envs.routes import SUITES, RouteSpec, make_route, suite_size
from clear.envs.scenarios import TrafficConfigView, TrafficManager
from clear.envs.traffic_vehicles import NonReversing

if TYPE_CHECKING:  # for annotations only: expert_action() imports the expert lazily
    from clear.envs.expert import PrivilegedExpert

COMMANDS = ("follow lane", "change left", "change right", "take exit")
FOLLOW_LANE, CHANGE_LEFT, CHANGE_RIGHT, TAKE_EXIT = range(4)
ACTION_SPACES = ("waypoint", "control")
BACKENDS = ("highway", "carla")  # the embedded default (highway-env) | a CARLA server per env (clear.envs.carla)
PROMPT_CHARSET = string.ascii_letters + string.digits + " .,:;?!-/%()'"
PROMPT_MAX_LENGTH = 160
SIGN_PASSED_MARGIN = 8.0  # m past the sign's zone: Bench2Drive's "+ 8 waypoints" (1 m apart) after the junction


@dataclass
class HighwayBackendConfig:
    """highway-env's own knobs (``backend: highway``): its background traffic, off-road and off-route rules. The
    rest of ``DriveEnvConfig`` is the driving task, the same on every backend (CARLA's knobs: ``carla``)."""

    traffic_window_behind: float = 60.0  # background traffic lives in [ego - behind, ego + ahead] [m]
    traffic_window_ahead: float = 160.0
    traffic_density_scale: float = 1.0  # multiplies each route's traffic density
    max_vehicles: int = 24  # cap on simulated vehicles (cost is O(N^2))
    off_road_margin: float = 0.5  # metres beyond the lane edge (vehicle centre) that count as off-road
    route_deviation_distance: float = 4.0  # metres away from every route lane that end the route (CARLA: 30)

    def validate(self) -> None:
        for key in ("traffic_window_ahead", "route_deviation_distance"):
            if not getattr(self, key) > 0:
                raise ConfigError(f"config key '{key}': must be > 0, got {getattr(self, key)}")
        for key in ("traffic_window_behind", "traffic_density_scale", "max_vehicles"):
            if getattr(self, key) < 0:
                raise ConfigError(f"config key '{key}': must be >= 0, got {getattr(self, key)}")


@dataclass
class DriveEnvConfig:
    """Settings of one driving environment (``clear/Drive-v0``): the driving task (action space, anchors,
    bounds, camera, frequencies, route, reward and metric rules), then each backend's own section."""

    backend: str = "highway"  # simulator: highway (embedded, highway-env) | carla (CarlaDriveEnv, section carla)
    suite: str = "train"  # route suite: train | validation | longest6 | bench2drive (carla: a carla.route_files key)
    protocol: str = "train"  # episode rules: train (CaRL: collision/off-road end it) | leaderboard (LB2.0)
    route_id: int | None = None  # fixed route; None draws one from the suite at every reset
    action_space: str = "waypoint"  # waypoint (u_wp + controller g) | control (steer, eta)
    image_width: int = 128  # camera image width [px]
    image_height: int = 64  # camera image height [px]
    pixels_per_metre: float = 2.0  # camera zoom
    simulation_frequency: int = 10  # simulator frames per second
    policy_frequency: int = 5  # policy steps per second (frames per step = sim / policy)
    anchors_x: list[float] = field(default_factory=lambda: [5.0, 10.0, 15.0, 20.0])  # x_anc [m]
    lateral_limit: float = 8.0  # waypoint lateral offsets are clipped to [-y_max, y_max] [m]
    min_speed_command: float = 0.0  # v_min [m/s]
    max_speed_command: float = 35.0  # v_max [m/s]
    target_point_distances: list[float] = field(default_factory=lambda: [20.0, 50.0])  # [m] ahead
    blocked_timeout_s: float = 25.0  # terminate when the route progress stalls this long
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    highway: HighwayBackendConfig = field(default_factory=HighwayBackendConfig)  # read only with backend: highway
    carla: CarlaBackendConfig = field(default_factory=CarlaBackendConfig)  # read only with backend: carla

    def validate(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"config key 'backend': {self.backend!r} is not one of {', '.join(BACKENDS)}")
        validate_section("highway", self.highway)  # each backend's own values, checked on every backend
        validate_section("carla", self.carla)
        validate_section("reward", self.reward)
        if self.backend == "carla":
            with config_section("carla"):
                self.carla.route_file(self.suite)  # names the suite when it has no route file
        elif self.suite not in SUITES:
            raise ConfigError(
                f"config key 'suite': unknown route suite {self.suite!r}; choose one of {', '.join(SUITES)}"
            )
        size = route_count(self, self.suite)
        if self.route_id is not None and not 0 <= self.route_id < size:
            raise ConfigError(
                f"config key 'route_id': {self.route_id} out of range for suite {self.suite!r} (0..{size - 1})"
            )
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"config key 'protocol': {self.protocol!r} is not one of {', '.join(PROTOCOLS)}")
        if self.action_space not in ACTION_SPACES:
            raise ConfigError(f"config key 'action_space': {self.action_space!r} is not one of {ACTION_SPACES}")
        for key in ("simulation_frequency", "policy_frequency"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config key '{key}': must be >= 1, got {getattr(self, key)}")
        if self.simulation_frequency % self.policy_frequency:
            raise ConfigError("config key 'simulation_frequency': must be a multiple of policy_frequency")
        if len(self.anchors_x) < 1 or sorted(self.anchors_x) != list(self.anchors_x) or self.anchors_x[0] <= 0:
            raise ConfigError("config key 'anchors_x': needs increasing positive distances")
        for key in ("image_width", "image_height"):
            if getattr(self, key) < 16:
                raise ConfigError(f"config key '{key}': at least 16 pixels, got {getattr(self, key)}")
        for key in (
            "pixels_per_metre",
            "lateral_limit",
            "max_speed_command",
            "blocked_timeout_s",
        ):
            if not getattr(self, key) > 0:
                raise ConfigError(f"config key '{key}': must be > 0, got {getattr(self, key)}")
        if self.min_speed_command < 0:
            raise ConfigError(f"config key 'min_speed_command': must be >= 0, got {self.min_speed_command}")
        if self.min_speed_command >= self.max_speed_command:
            raise ConfigError(
                f"config key 'min_speed_command': {self.min_speed_command} is not below "
                f"max_speed_command {self.max_speed_command}"
            )


def route_count(config: DriveEnvConfig, suite: str) -> int:
    """How many routes ``suite`` has on this config's backend (carla: the routes in its route file)."""
    if config.backend == "carla":
        from clear.envs.carla.route_xml import load_routes

        with config_section("carla"):
            return len(load_routes(config.carla.route_file(suite)))
    return suite_size(suite)


def drive_spaces(config: DriveEnvConfig) -> tuple[gym.spaces.Box, gym.spaces.Dict]:
    """(action space, observation space) of the driving task, the same on every backend."""
    m = len(config.anchors_x)
    if config.action_space == "waypoint":
        low = np.array([-config.lateral_limit] * m + [config.min_speed_command], dtype=np.float32)
        high = np.array([config.lateral_limit] * m + [config.max_speed_command], dtype=np.float32)
    else:
        low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    n_targets = len(config.target_point_distances)
    observations = gym.spaces.Dict(
        {
            "image": gym.spaces.Box(0, 255, (config.image_height, config.image_width, 3), dtype=np.uint8),
            "speed": gym.spaces.Box(0.0, 60.0, (1,), dtype=np.float32),
            "target_points": gym.spaces.Box(-1e4, 1e4, (n_targets, 2), dtype=np.float32),
            "command": gym.spaces.Discrete(len(COMMANDS)),
            "speed_limit": gym.spaces.Box(0.0, 60.0, (1,), dtype=np.float32),
            "prompt": gym.spaces.Text(PROMPT_MAX_LENGTH, min_length=1, charset=PROMPT_CHARSET),
        }
    )
    return gym.spaces.Box(low, high, dtype=np.float32), observations


def checked_action(action: Any, space: gym.spaces.Box, action_space: str) -> np.ndarray:
    """``action`` as a float array inside ``space``: the wrong shape or a non-finite value is refused."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape != space.shape:
        raise ValueError(
            f"action has shape {array.shape}, expected {space.shape} for the {action_space!r} action space"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action contains NaN or infinite values: {array.tolist()}")
    return np.clip(array, space.low, space.high)


def make_env_config(config: DriveEnvConfig | dict | None = None, **overrides: Any) -> DriveEnvConfig:
    """A validated DriveEnvConfig from a config object, a dict and/or keyword overrides."""
    base = OmegaConf.structured(config if isinstance(config, DriveEnvConfig) else DriveEnvConfig)
    try:
        if isinstance(config, dict):
            base = OmegaConf.merge(base, config)
        if overrides:
            base = OmegaConf.merge(base, overrides)
    except OmegaConfBaseException as error:
        raise ConfigError(describe_config_error(error)) from None
    cfg: DriveEnvConfig = OmegaConf.to_object(base)  # type: ignore[assignment]
    cfg.validate()
    return cfg


class EgoVehicle(NonReversing, Vehicle):
    """The ego: highway-env's kinematic bicycle model, which never rolls backwards."""


class DriveEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, config: DriveEnvConfig | dict | None = None, render_mode: str | None = None, **overrides: Any):
        self.config = make_env_config(config, **overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} not supported (only 'rgb_array')")
        self.render_mode = render_mode
        cfg = self.config
        if cfg.backend != "highway":  # its world, expert and BEV camera are highway-env's
            raise ConfigError(
                f"config key 'backend': DriveEnv is the highway backend, got {cfg.backend!r}; CARLA envs are "
                "built by clear.envs.make_env / DriveEnvFactory"
            )
        self.metadata = {**self.metadata, "render_fps": cfg.policy_frequency}
        self.frames_per_step = cfg.simulation_frequency // cfg.policy_frequency
        self.sim_dt = 1.0 / cfg.simulation_frequency
        self.step_dt = 1.0 / cfg.policy_frequency
        self.anchors_x = np.asarray(cfg.anchors_x, dtype=float)
        self.action_space: gym.spaces.Box
        self.observation_space: gym.spaces.Dict
        self.action_space, self.observation_space = drive_spaces(cfg)
        self.camera = BevCamera(cfg.image_width, cfg.image_height, cfg.pixels_per_metre)
        self.controller = WaypointController(cfg.controller)
        self.spec_route: RouteSpec | None = None
        self._expert: PrivilegedExpert | None = None

    # -- episode setup ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        route_id = options.get("route_id", self.config.route_id)
        if route_id is None:
            route_id = int(self.np_random.integers(0, suite_size(self.config.suite)))
        self.spec_route = make_route(self.config.suite, int(route_id))
        self.geometry = RouteGeometry(self.spec_route)
        traffic_seed = int(self.np_random.integers(0, 2**31 - 1))
        # Connected-lane neighbour search: without it IDM traffic is blind to a vehicle just past
        # the end of its lane segment and rear-ends it at segment boundaries.
        self.road = Road(
            network=self.geometry.network,
            np_random=np.random.RandomState(traffic_seed),
            record_history=False,
            neighbour_vehicles_connected_lanes=True,
        )
        self.ego = self._spawn_ego(self.spec_route)
        self.traffic = TrafficManager(
            self.road,
            self.geometry,
            self.ego,
            np.random.default_rng(traffic_seed),
            TrafficConfigView(
                self.config.highway.traffic_window_behind,
                self.config.highway.traffic_window_ahead,
                self.config.highway.traffic_density_scale,
                self.config.highway.max_vehicles,
            ),
        )
        self.traffic.populate()
        self.controller.reset()
        self.metrics = EpisodeMetrics(route_length=self.geometry.length, dt=self.step_dt, protocol=self.config.protocol)
        self.collision_log = CollisionLog()
        self._collisions_this_step = 0
        self.time = 0.0
        self.progress = self._route_progress() or 0.0
        self.metrics.progress = self.progress
        self._last_progress_gain_time = 0.0
        self.trajectory: list[tuple[float, float, float, float, float]] = []  # (t, x, y, heading, speed)
        self.step_frames: list[int] = []  # trajectory index at each policy step
        self._next_track_id = 0  # other_vehicle_positions' ids, from 0 each episode
        self._record_pose()
        self.step_frames.append(0)
        self.last_command: np.ndarray | None = None
        self.done = False
        self._expert = None  # the expert keeps per-episode state (lane change, crossing commitment)
        obs = self._observation()
        return obs, self._info()

    def _spawn_ego(self, spec: RouteSpec) -> EgoVehicle:
        if spec.start_on_ramp:
            lane_index = self.geometry.route_edges[0] + (0,)
            s = 10.0
        else:
            edge = self.geometry.route_edges[0]
            lane_index = edge + (min(spec.ego_start_lane, len(self.road.network.graph[edge[0]][edge[1]]) - 1),)
            s = 5.0
        lane = self.road.network.get_lane(lane_index)
        ego = EgoVehicle(self.road, lane.position(s, 0.0), lane.heading_at(s), spec.ego_start_speed)
        ego.color = EGO_COLOR
        self.road.vehicles.append(ego)
        return ego

    # -- stepping --------------------------------------------------------------------------------------
    def _validate_action(self, action: Any) -> np.ndarray:
        return checked_action(action, self.action_space, self.config.action_space)

    def step(self, action: Any):
        if self.spec_route is None:
            raise RuntimeError("call reset() before step()")
        if self.done:
            raise RuntimeError("episode is over: call reset() before step()")
        a = self._validate_action(action)
        ego, cfg = self.ego, self.config
        if cfg.action_space == "waypoint":
            self.controller.set_command(self.anchors_x, a[:-1], a[-1], ego.position, ego.heading)
            self.last_command = a.copy()
        start_position = ego.position.copy()
        self._collisions_this_step = 0
        for _ in range(self.frames_per_step):
            if cfg.action_space == "waypoint":
                steer, eta = self.controller.control(ego.position, ego.heading, ego.speed, self.sim_dt)
            else:
                steer, eta = float(a[0]), float(a[1])
            ego.action = {
                "steering": steer_to_angle(steer, cfg.controller),
                "acceleration": eta_to_acceleration(eta, cfg.controller),
            }
            self.road.act()
            self.road.step(self.sim_dt)
            self.time += self.sim_dt
            self._record_pose()
            if cfg.protocol == "leaderboard":
                self.collision_log.tick(self.time, ego.position)
                if ego.crashed:
                    self._collisions_this_step += resolve_contacts(
                        self.road, ego, self.collision_log, self.time, self.sim_dt
                    )
            elif ego.crashed:
                break
        self.step_frames.append(len(self.trajectory) - 1)
        self.traffic.update(self.step_dt)
        return self._transition(start_position)

    def _transition(self, start_position: np.ndarray):
        ego, cfg, geometry, spec = self.ego, self.config, self.geometry, self._route()
        lane_index, lane = ego.lane_index, ego.lane
        s, lateral = lane.local_coordinates(ego.position)
        on_route = geometry.on_route(lane_index)
        previous = self.progress
        current = self._route_progress()
        if current is not None and current > self.progress + 0.01:
            self.progress = current
            self._last_progress_gain_time = self.time
        delta_rc = (self.progress - previous) / geometry.length
        speed_limit = geometry.speed_limit_at(self.progress)
        self.metrics.progress = self.progress
        off_road = lane.distance(ego.position) > lane.width_at(s) / 2 + cfg.highway.off_road_margin
        self.metrics.record_step(
            ego.speed,
            ego.heading,
            float(np.linalg.norm(ego.position - start_position)),
            on_route,
            speed_limit,
            self._traffic_speed(),
            self._background_speed(),
            off_road=off_road,
            speed_zone=geometry.edge_at_progress(self.progress),
        )

        termination, penalised = contact_events(
            cfg.protocol, self.metrics, ego, lane, off_road, self._collisions_this_step
        )
        if off_road and cfg.protocol == "leaderboard":
            self.controller.reset()  # the ego was put back on its lane: no stale steering state
        truncated = False
        if termination is None:  # else (train protocol) the collision / excursion ends the episode
            deviated = not on_route and self._distance_to_route(ego.position) > cfg.highway.route_deviation_distance
            stalled = self.time - self._last_progress_gain_time
            termination, truncated = route_end(
                self.metrics, deviated, stalled, cfg.blocked_timeout_s, self.time, spec.time_limit
            )

        recent = self.metrics
        violations = comfort_violations(np.array(recent.speeds[-5:]), np.array(recent.headings[-5:]), self.step_dt)
        comfortable = not violations[-1:].any()
        penalties = soft_penalties(cfg.reward, ego.speed, speed_limit, self._time_to_collision(), lateral, comfortable)
        reward = step_reward(cfg.reward, progress_term(cfg.reward, delta_rc, geometry.length), penalties, penalised)
        terminated = termination is not None and not truncated
        self.done = terminated or truncated
        info = self._info()
        info["soft_penalties"] = penalties.__dict__.copy()
        info["delta_route_completion"] = delta_rc
        if self.done:
            assert termination is not None  # done means terminated (termination set) or truncated ("timeout")
            metrics = self.metrics.summary(termination)
            # Computed here, where the route geometry is: a simulator actor returns only the metrics.
            metrics["ability_success"] = self.ability_success(metrics)
            info["episode_metrics"] = metrics
        return self._observation(), reward, terminated, bool(truncated), info

    def ability_success(self, metrics: dict) -> bool:
        """Bench2Drive's per-ability pass of this finished route (``metrics``: its episode metrics).

        Success, except that a ``traffic_sign`` route also passes once the ego is ``SIGN_PASSED_MARGIN``
        past the end of its first reduced speed-limit zone without a speeding infraction (Bench2Drive:
        past the first junction + 8 waypoints without red light / stop).
        """
        spec = self._route()
        if metrics["success"] or spec.ability != "traffic_sign":
            return bool(metrics["success"])
        zone_end = self.geometry.reduced_limit_zone_end()
        passed = zone_end is not None and self.progress >= min(zone_end + SIGN_PASSED_MARGIN, self.geometry.length)
        return bool(passed and metrics["infractions"]["speeding"] == 0)

    # -- state queries (also used by the privileged expert) ---------------------------------------
    def _route_progress(self) -> float | None:
        return self.geometry.progress(self.ego.position, self.ego.lane_index)

    def _distance_to_route(self, position: np.ndarray) -> float:
        net = self.geometry.network
        return min(
            lane.distance(position) - lane.width_at(0) / 2
            for a, b in self.geometry.route_edges
            for lane in net.graph[a][b]
        )

    def _traffic_speed(self, radius: float = 50.0) -> float | None:
        speeds = [
            v.speed
            for v in self.road.vehicles
            if v is not self.ego
            and abs(np.cos(v.heading - self.ego.heading)) > 0.7
            and np.linalg.norm(v.position - self.ego.position) < radius
        ]
        return float(np.mean(speeds)) if speeds else None

    def _background_speed(self) -> float | None:
        """Mean speed of all background traffic (LB2.0's minimum-speed reference); None if there is none."""
        speeds = [v.speed for v in self.road.vehicles if getattr(v, "role", None) == "background"]
        return float(np.mean(speeds)) if speeds else None

    def _time_to_collision(self) -> float:
        front, _ = self.road.neighbour_vehicles(self.ego, self.ego.lane_index)
        if front is None:
            return float("inf")
        gap = self.ego.lane_distance_to(front) - Vehicle.LENGTH
        closing = self.ego.speed - front.speed * np.cos(front.heading - self.ego.heading)
        if closing <= 0.1:
            return float("inf")
        return max(gap, 0.0) / closing

    def other_vehicle_positions(self) -> dict[int, np.ndarray]:
        """World (x, y) of every other vehicle, by an id stable over the episode (prep's open-loop collision
        labels). Ids are tagged on the vehicles: Python's id() is reused once traffic is recycled."""
        positions = {}
        for vehicle in self.road.vehicles:
            if vehicle is self.ego:
                continue
            if not hasattr(vehicle, "_clear_track_id"):
                vehicle._clear_track_id = self._next_track_id
                self._next_track_id += 1
            positions[vehicle._clear_track_id] = vehicle.position.copy()
        return positions

    def _record_pose(self) -> None:
        e = self.ego
        self.trajectory.append(
            (self.time, float(e.position[0]), float(e.position[1]), float(e.heading), float(e.speed))
        )

    # -- navigation ---------------------------------------------------------------------------------------
    def target_lane_id(self, edge: tuple[str, str]) -> int:
        """The valid lane of ``edge`` nearest to the ego's current lane id (lane ids persist)."""
        valid = self.geometry.valid_lanes(edge) or (0,)
        current = self.ego.lane_index[2] if self.geometry.on_route(self.ego.lane_index) else valid[0]
        return min(valid, key=lambda i: (abs(i - current), i))

    def target_points(self) -> np.ndarray:
        geometry, points = self.geometry, []
        for distance in self.config.target_point_distances:
            p = min(self.progress + distance, geometry.length)
            edge = geometry.edge_at_progress(p)
            lane = geometry.network.get_lane(edge + (self.target_lane_id(edge),))
            points.append(lane.position(p - geometry.edge_offset[edge], 0.0))
        return world_to_ego(np.array(points), self.ego.position, self.ego.heading)

    def command(self) -> int:
        geometry, ego = self.geometry, self.ego
        lane_index = ego.lane_index
        if not geometry.on_route(lane_index):
            return FOLLOW_LANE
        edge = lane_index[:2]
        if edge[0].startswith("r"):
            return CHANGE_LEFT  # on an on-ramp: merge into the main road
        if edge[1] == "exit":
            return TAKE_EXIT
        valid = geometry.valid_lanes(edge)
        to_end = geometry.edge_end_progress(edge) - self.progress
        if lane_index[2] in valid:
            follows = geometry.route_edges.index(edge) + 1
            if follows < len(geometry.route_edges) and geometry.route_edges[follows][1] == "exit" and to_end < 200:
                return TAKE_EXIT
            return FOLLOW_LANE
        need = min(valid, key=lambda i: abs(i - lane_index[2])) - lane_index[2]
        if to_end < 150.0 * abs(need) + 5.0 * ego.speed:
            return CHANGE_RIGHT if need > 0 else CHANGE_LEFT
        return FOLLOW_LANE

    def prompt(self, command: int, speed_limit: float) -> str:
        return (
            f"Current speed: {self.ego.speed:.1f} m/s. Speed limit: {speed_limit * 3.6:.0f} km/h. "
            f"Command: {COMMANDS[command]}. What should the ego vehicle do next?"
        )

    # -- observation / info / render ---------------------------------------------------------------------
    def _observation(self) -> dict:
        speed_limit = self.geometry.speed_limit_at(self.progress)
        command = self.command()
        return {
            "image": self.camera.render(self.road, self.ego, self.config.simulation_frequency),
            "speed": np.array([self.ego.speed], dtype=np.float32),
            "target_points": self.target_points().astype(np.float32),
            "command": command,
            "speed_limit": np.array([speed_limit], dtype=np.float32),
            "prompt": self.prompt(command, speed_limit),
        }

    def _route(self) -> RouteSpec:
        """The current episode's route; only reset() can set it."""
        if self.spec_route is None:
            raise RuntimeError("call reset() before step()")
        return self.spec_route

    def _info(self) -> dict:
        spec = self._route()
        return {
            "suite": spec.suite,
            "route_id": spec.route_id,
            "ability": spec.ability,
            "route_completion": self.metrics.route_completion,
            "progress": self.progress,
            "time": self.time,
        }

    def render(self) -> np.ndarray | None:
        """The camera image with the executed waypoint command drawn on it (red)."""
        if self.render_mode != "rgb_array" or self.spec_route is None:
            return None
        image = self.camera.render(self.road, self.ego, self.config.simulation_frequency)
        if self.last_command is not None and self.config.action_space == "waypoint":
            points = np.stack([self.anchors_x, self.last_command[:-1]], axis=-1)
            image = self.camera.draw_waypoints(image, self.ego, points, WAYPOINT_COLORS["plan"])
        return image

    # -- privileged state and expert (clear.envs.privileged) ---------------------------------------------
    def privileged_state(self) -> PrivilegedState:
        """The ground truth language targets talk about, from highway-env's lane graph."""
        ego = self.ego
        front, _ = self.road.neighbour_vehicles(ego, ego.lane_index)
        lanes = len(self.geometry.network.graph[ego.lane_index[0]][ego.lane_index[1]])
        return PrivilegedState(
            lead_gap=None if front is None else float(ego.lane_distance_to(front) - ego.LENGTH),
            lane=int(ego.lane_index[2]) + 1,
            lane_count=lanes,
            speed_limit=float(self.geometry.speed_limit_at(self.progress)),
            command=self.command(),
        )

    def expert_action(self) -> np.ndarray:
        """The privileged expert's action for the current state, in this env's action space."""
        from clear.envs.expert import PrivilegedExpert

        if self._expert is None:
            self._expert = PrivilegedExpert(self)
        return self._expert.act()

    @property
    def expert_reason(self) -> str:
        """Why the expert chose its last action (e.g. "overtake", "give way"): IL commentary."""
        return self._expert.reason if self._expert is not None else "follow"
