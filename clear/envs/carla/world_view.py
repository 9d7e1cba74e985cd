"""What a ``CarlaDriveEnv`` reads of its CARLA world: the ego's pose, the traffic, the lead, the stop lines.

``CarlaWorldView`` is the env's side that only looks: the reward's traffic speeds and time to collision,
the privileged state (``clear.envs.privileged``) and the route expert's ``route_view()`` with the red
lights, amber decisions and stop signs ahead (``clear.envs.route_expert``). ``CarlaDriveEnv``
(``clear.envs.carla.env``) sets the attributes declared here in its ``reset`` and drives the world.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from clear.envs.carla.red_lights import RedLightCriterion
from clear.envs.carla.route_plan import DenseRoute
from clear.envs.carla.route_xml import CarlaRoute
from clear.envs.carla.stop_signs import PROXIMITY, StopSign, StopSignCriterion, inside_box
from clear.envs.carla.transforms import world_to_ego
from clear.envs.controller import WaypointController
from clear.envs.privileged import PrivilegedState
from clear.envs.route_expert import RouteView, must_stop_for_amber, must_stop_for_red, plan

LEAD_HALF_WIDTH = 1.8  # a vehicle ahead within this lateral distance [m] is the lead for the TTC factor
LEAD_LOOKAHEAD_M, LEAD_LOOKAHEAD_STEP_M = 100.0, 5.0  # the privileged lead: this far along the lane ahead
EXPERT_PATH_M = 40.0  # the route expert sees the route this far ahead (past the last anchor, 20 m)
# Stop lines up to 60 m + 4 s of driving ahead are the expert's: past IDM's desired gap to a standing
# obstacle (about 100 m at 20 m/s), so a red light comes into view before it needs more than comfortable braking.
EXPERT_STOP_LOOKAHEAD_M, EXPERT_STOP_LOOKAHEAD_S = 60.0, 4.0
STOP_LINE_ON_ROUTE_M = 2.5  # a stop line's centre this close to the route is on it


class CarlaWorldView:
    """The looking half of ``CarlaDriveEnv``: queries of the ego, the traffic and the route ahead."""

    carla: Any  # the carla module
    config: Any  # the env's DriveEnvConfig
    anchors_x: np.ndarray
    step_dt: float
    map: Any  # carla.Map of the episode's town
    ego: Any  # the ego's carla.Vehicle
    route: CarlaRoute | None
    dense: DenseRoute
    progress: float
    red_lights: RedLightCriterion
    stop_signs: StopSignCriterion
    _actors: list[Any]
    _expert_controller: WaypointController
    _expert_reason: str
    _obeyed_stop_signs: set[int]
    _amber_choices: dict[int, bool]

    # -- the ego and the traffic ----------------------------------------------------------------------------
    def _pose(self) -> tuple[np.ndarray, float, float]:
        """(world x, y), heading [rad] (= radians(yaw): ``transforms``), speed [m/s] of the ego."""
        transform = self.ego.get_transform()
        velocity = self.ego.get_velocity()
        position = np.array([transform.location.x, transform.location.y], dtype=float)
        speed = math.sqrt(velocity.x**2 + velocity.y**2 + velocity.z**2)
        return position, math.radians(transform.rotation.yaw), speed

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
