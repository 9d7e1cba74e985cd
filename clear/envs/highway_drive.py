"""``clear/Drive-v0`` on highway-env: its scenarios as route-following driving tasks, like the paper's CARLA setup.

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
each collision event and excursion and drives on, as CARLA Leaderboard 2.0 does. The config, spaces
and action check, shared with the CARLA backend, are in ``clear.envs.drive_env``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from clear.config import ConfigError
from clear.envs.camera import EGO_COLOR, WAYPOINT_COLORS, BevCamera
from clear.envs.controller import WaypointController, eta_to_acceleration, steer_to_angle
from clear.envs.drive_env import DriveEnvConfig, checked_action, drive_prompt, drive_spaces, make_env_config
from clear.envs.fast_highway import engine_types
from clear.envs.metrics import EpisodeMetrics, comfort_violations
from clear.envs.navigation import route_command, route_target_points
from clear.envs.privileged import PrivilegedState
from clear.envs.protocol import CollisionLog, RouteClock, contact_events, resolve_contacts, route_end
from clear.envs.reward import progress_term, soft_penalties, step_reward
from clear.envs.roads import RouteGeometry
from clear.envs.routes import RouteSpec, make_route, suite_size
from clear.envs.scenarios import TrafficConfigView, TrafficManager
from clear.envs.traffic_vehicles import NonReversing

SIGN_PASSED_MARGIN = 8.0  # m past the sign's zone: Bench2Drive's "+ 8 waypoints" (1 m apart) after the junction

if TYPE_CHECKING:  # for annotations only: expert_action() imports the expert lazily
    from clear.envs.expert import PrivilegedExpert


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
        lane_type, road_type = engine_types(self.config.highway.engine)  # fast: bit-identical, memoised
        self.geometry = RouteGeometry(self.spec_route, lane_type)
        traffic_seed = int(self.np_random.integers(0, 2**31 - 1))
        # Connected-lane neighbour search: without it IDM traffic is blind to a vehicle just past
        # the end of its lane segment and rear-ends it at segment boundaries.
        self.road = road_type(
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
        cfg = self.config
        self.route_clock = RouteClock.for_route(
            cfg.protocol,
            cfg.route_limits,
            cfg.highway.route_deviation_distance,
            cfg.blocked_timeout_s,
            self._route().time_limit,
        )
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
        ego, cfg, geometry = self.ego, self.config, self.geometry
        lane_index, lane = ego.lane_index, ego.lane
        s, lateral = lane.local_coordinates(ego.position)
        on_route = geometry.on_route(lane_index)
        previous = self.progress
        current = self._route_progress()
        if current is not None and current > self.progress + 0.01:
            self.progress = current
        delta_rc = (self.progress - previous) / geometry.length
        speed_limit = geometry.speed_limit_at(self.progress)
        self.route_clock.tick(self.time, self.progress - previous, float(ego.speed), speed_limit)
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
            clock = self.route_clock
            deviated = not on_route and self._distance_to_route(ego.position) > clock.deviation_m
            termination, truncated = route_end(self.metrics, deviated, clock, self.time)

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

    # -- navigation (clear.envs.navigation) --------------------------------------------------------------
    def command(self) -> int:
        """The route's high-level command (a ``COMMANDS`` index) at the ego's lane and progress."""
        return route_command(self.geometry, self.ego.lane_index, self.progress, self.ego.speed)

    # -- observation / info / render ---------------------------------------------------------------------
    def _observation(self) -> dict:
        speed_limit = self.geometry.speed_limit_at(self.progress)
        command = self.command()
        return {
            "image": self._camera_image(),
            "speed": np.array([self.ego.speed], dtype=np.float32),
            "target_points": route_target_points(
                self.geometry, self.ego, self.progress, self.config.target_point_distances
            ).astype(np.float32),
            "command": command,
            "speed_limit": np.array([speed_limit], dtype=np.float32),
            "prompt": drive_prompt(self.ego.speed, speed_limit, command),
        }

    def _camera_image(self) -> np.ndarray:
        """The camera's view, or with ``highway.camera`` off the same-shaped black image (nothing drawn)."""
        if self.config.highway.camera:
            return self.camera.render(self.road, self.ego, self.config.simulation_frequency)
        return np.zeros((self.config.image_height, self.config.image_width, 3), dtype=np.uint8)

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
