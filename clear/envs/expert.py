"""The privileged expert: ground-truth state in, the env's own action out (IL data source, baseline).

Longitudinal: IDM towards a desired speed (posted limit, braking early for a lower limit ahead) behind
the nearest vehicle in the ego's planned corridor, including vehicles predicted to cut into it; a stop
line at a lane end it cannot leave yet; gap acceptance at a crossing with priority traffic.
Lateral: mandatory lane changes where the route needs them (lane drops, on-ramp merges, exits),
discretionary MOBIL-style changes to pass slower traffic, both behind a gap check; the lane change is
a smooth curve to the target lane centre, sampled at the waypoint anchors.
The result is a waypoint command u_wp (or, for the control action space, the controller's output for
it), so imitation labels and RL actions live in the same space.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.vehicle.kinematics import Vehicle

from clear.envs.controller import WaypointController, world_to_ego
from clear.envs.idm import A_MAX, B_COMFORT, B_MAX, idm_acceleration, idm_stop_acceleration

CORRIDOR_HALF_WIDTH = 2.6  # a vehicle this close laterally to the planned path is "in the way" [m]


def _smoothstep(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


class PrivilegedExpert:
    def __init__(self, env):
        self.env = env
        self.target_lane: LaneIndex | None = None
        self.controller = WaypointController(env.config.controller)
        self._committed_crossing = False
        self.reason = "follow"

    # -- helpers -------------------------------------------------------------------------------------
    @property
    def ego(self) -> Vehicle:
        return self.env.ego

    def _lane_point(self, lane_index: LaneIndex, s: float, lateral: float) -> np.ndarray:
        """A point ``s`` metres along a lane, continuing onto the route's next lane past its end."""
        geometry = self.env.geometry
        net = geometry.network
        lane = net.get_lane(lane_index)
        edge = lane_index[:2]
        while s > lane.length and edge in geometry.route_edge_set:
            k = geometry.route_edges.index(edge)
            if k + 1 >= len(geometry.route_edges):
                break
            s -= lane.length
            edge = geometry.route_edges[k + 1]
            count = len(net.graph[edge[0]][edge[1]])
            if lane_index[0].startswith("r"):
                lane_id = count - 1  # the on-ramp feeds the acceleration lane
            elif edge[1] == "exit":
                lane_id = 0
            else:
                lane_id = min(lane_index[2], count - 1)
            lane_index = edge + (lane_id,)
            lane = net.get_lane(lane_index)
        return lane.position(s, lateral)

    def _effective_lane(self) -> LaneIndex:
        """The ego's lane; on an on-ramp, the acceleration lane it feeds (where decisions are made)."""
        lane_index = self.ego.lane_index
        geometry = self.env.geometry
        if lane_index[0].startswith("r") and geometry.on_route(lane_index):
            k = geometry.route_edges.index(lane_index[:2])
            nxt = geometry.route_edges[k + 1]
            return nxt + (len(geometry.network.graph[nxt[0]][nxt[1]]) - 1,)
        return lane_index

    def _gap_ok(self, lane_index: LaneIndex) -> bool:
        ego = self.ego
        front, rear = self.env.road.neighbour_vehicles(ego, lane_index)
        if front is not None:
            gap = ego.lane_distance_to(front, self.env.road.network.get_lane(lane_index)) - Vehicle.LENGTH
            needed = max(6.0, 0.5 * ego.speed) + max(0.0, ego.speed - front.speed) * 1.5
            if gap < needed:
                return False
        if rear is not None:
            gap = -ego.lane_distance_to(rear, self.env.road.network.get_lane(lane_index)) - Vehicle.LENGTH
            needed = max(6.0, 0.6 * rear.speed) + max(0.0, rear.speed - ego.speed) * 2.5
            if gap < needed:
                return False
        return True

    def _lead_in_lane(self, lane_index: LaneIndex) -> tuple[float | None, float]:
        front, _ = self.env.road.neighbour_vehicles(self.ego, lane_index)
        if front is None:
            return None, 0.0
        gap = self.ego.lane_distance_to(front, self.env.road.network.get_lane(lane_index)) - Vehicle.LENGTH
        return gap, float(front.speed)

    # -- decisions -------------------------------------------------------------------------------------
    def _choose_target_lane(self, desired_speed: float) -> LaneIndex:
        env, geometry, ego = self.env, self.env.geometry, self.ego
        current = self._effective_lane()
        edge, lane_id = current[:2], current[2]
        count = len(geometry.network.graph[edge[0]][edge[1]])
        # Keep an ongoing lane change until the ego is in the target lane, unless its gap closed.
        if self.target_lane is not None and self.target_lane[:2] == edge and self.target_lane != current:
            offset = geometry.network.get_lane(self.target_lane).local_coordinates(ego.position)[1]
            if self._gap_ok(self.target_lane) or abs(offset) < 2.0:
                return self.target_lane
        if not geometry.on_route(current):
            return current
        valid = geometry.valid_lanes(edge)
        if lane_id not in valid:  # mandatory: the lane ends or leaves the route
            step = 1 if min(valid, key=lambda i: abs(i - lane_id)) > lane_id else -1
            candidate = edge + (lane_id + step,)
            if self._gap_ok(candidate):
                self.reason = "merge" if step < 0 else "exit lane"
                return candidate
            self.reason = "wait for gap"
            return current
        k = geometry.route_edges.index(edge)
        # Discretionary: pass a slower lead if a neighbouring valid lane is clearly faster.
        gap, lead_speed = self._lead_in_lane(current)
        if gap is not None and gap < 60 and lead_speed < desired_speed - 3.0:
            best, best_speed = None, lead_speed + 2.0
            for side in (lane_id - 1, lane_id + 1):
                if not 0 <= side < count or side not in valid:
                    continue
                candidate = edge + (side,)
                to_end = geometry.edge_end_progress(edge) - env.progress
                leaves_route = k + 1 < len(geometry.route_edges) and side not in geometry.valid_lanes(
                    geometry.route_edges[k + 1]
                )
                if leaves_route and to_end < 250:
                    continue
                side_gap, side_speed = self._lead_in_lane(candidate)
                speed = desired_speed if side_gap is None or side_gap > 80 else side_speed
                if speed > best_speed and self._gap_ok(candidate):
                    best, best_speed = candidate, speed
            if best is not None:
                self.reason = "overtake"
                return best
        return current

    def _desired_speed(self) -> float:
        env = self.env
        limit = env.geometry.speed_limit_at(env.progress)
        lane_limit = self.ego.lane.speed_limit or limit
        desired = 0.95 * min(limit, lane_limit)
        lower, distance = env.geometry.next_speed_limit(env.progress, horizon=150.0)
        if lower < limit:  # brake before the sign, not after it
            desired = min(desired, math.sqrt((0.9 * lower) ** 2 + 2 * 1.5 * max(distance - 10.0, 0.0)))
        return desired

    def _corridor_lead(self, path_ego: np.ndarray) -> tuple[float | None, float]:
        """Nearest vehicle ahead in (or predicted to enter within 1 s) the planned corridor."""
        ego = self.ego
        best_gap, best_speed = None, 0.0
        for v in self.env.road.vehicles:
            if v is ego:
                continue
            rel = world_to_ego(v.position, ego.position, ego.heading)
            dx, dy = float(rel[0]), float(rel[1])
            if not 0.0 < dx < 100.0:
                continue
            path_y = float(np.interp(dx, path_ego[:, 0], path_ego[:, 1]))
            rel_heading = v.heading - ego.heading
            if abs(math.cos(rel_heading)) < 0.5:
                continue  # crossing traffic: handled by the give-way logic
            lateral_speed = -v.speed * math.sin(rel_heading)  # ego frame y is left, world y is down
            nose = dy - Vehicle.LENGTH / 2 * math.sin(rel_heading)  # a turning car's front corner leads
            predicted = dy + lateral_speed * 1.0
            # Privileged: the expert reads each vehicle's intended lane (a cut-in is known in advance).
            intends_in = self._intends_to_enter(v)
            if (
                abs(dy - path_y) < CORRIDOR_HALF_WIDTH
                or abs(nose - path_y) < CORRIDOR_HALF_WIDTH - 0.4
                or abs(predicted - path_y) < CORRIDOR_HALF_WIDTH - 0.4
                or intends_in
            ):
                gap = dx - Vehicle.LENGTH
                if best_gap is None or gap < best_gap:
                    best_gap, best_speed = gap, float(v.speed * math.cos(rel_heading))
        return best_gap, best_speed

    def _intends_to_enter(self, vehicle) -> bool:
        target = getattr(vehicle, "target_lane_index", None)
        if target is None or target == vehicle.lane_index:
            return False
        mine = {self.ego.lane_index[2], self.target_lane[2] if self.target_lane else -1}
        return target[:2] == self.ego.lane_index[:2] and target[2] in mine

    def _lane_end_acceleration(self, target: LaneIndex) -> float | None:
        """Stop before the end of a lane that does not continue, while the change out is not possible."""
        ego, geometry = self.ego, self.env.geometry
        current = self._effective_lane()
        if target != current or current[2] in geometry.valid_lanes(current[:2]):
            return None
        lane = geometry.network.get_lane(current)
        remaining = lane.length - lane.local_coordinates(ego.position)[0]
        if ego.lane_index[0].startswith("r"):
            remaining += lane.length
        return idm_stop_acceleration(ego.speed, remaining - 8.0, a_max=A_MAX, b=B_COMFORT)

    def _give_way_acceleration(self) -> float | None:
        env, ego = self.env, self.ego
        crossing = env.geometry.crossing
        if crossing is None:
            return None
        half = Vehicle.LENGTH / 2
        enter_x, exit_x = crossing.conflict_x[0] - half - 0.5, crossing.conflict_x[1] + half + 1.0
        if ego.position[0] > enter_x - 0.5:
            self._committed_crossing = True
        if self._committed_crossing or ego.position[0] > exit_x:
            return None
        distance_to_enter = enter_x - ego.position[0]
        if distance_to_enter > 80:
            return None
        v = max(ego.speed, 0.0)
        target = max(self._desired_speed(), 1.0)
        t_enter = _time_to_cover(distance_to_enter, v, target)
        t_clear = _time_to_cover(exit_x - ego.position[0], v, target)
        y_top, y_bottom = crossing.conflict_y
        for other in env.road.vehicles:
            if other is ego or other.lane_index[:2] != crossing.lane_index[:2]:
                continue
            y, speed = other.position[1], max(other.speed, 0.5)
            if y < y_top - half - 1.0:
                continue  # already through the conflict zone
            t_in = max(0.0, (y - (y_bottom + half + 1.0)) / speed)
            t_out = (y - (y_top - half - 1.0)) / speed
            if t_in < t_clear + 1.5 and t_out > t_enter - 1.0:
                stopping = v * v / (2 * B_MAX)
                if distance_to_enter > stopping - 0.5:
                    self.reason = "give way"
                    return idm_stop_acceleration(v, max(distance_to_enter - 1.0, 0.1), a_max=A_MAX, b=B_COMFORT)
                self._committed_crossing = True  # too late to stop: clear the zone
                return None
        return None

    # -- the plan -------------------------------------------------------------------------------------
    def plan(self) -> tuple[np.ndarray, float]:
        """(lateral offsets at the anchors in the ego frame, commanded speed v_cmd)."""
        env, ego = self.env, self.ego
        self.reason = "follow"
        desired = self._desired_speed()
        target = self._choose_target_lane(desired)
        self.target_lane = target
        # Lateral: a smooth curve from the ego's offset to the target lane centre.
        lane = env.geometry.network.get_lane(target)
        s, lateral = (
            lane.local_coordinates(ego.position)
            if not ego.lane_index[0].startswith("r")
            else env.geometry.network.get_lane(ego.lane_index).local_coordinates(ego.position)
        )
        path_lane = target if not ego.lane_index[0].startswith("r") else ego.lane_index
        change_length = float(np.clip(3.0 * ego.speed, 20.0, 80.0))
        xs = np.asarray(env.anchors_x, dtype=float)
        world = np.array(
            [self._lane_point(path_lane, s + x, lateral * (1.0 - _smoothstep(x / change_length))) for x in xs]
        )
        anchors = world_to_ego(world, ego.position, ego.heading)
        lateral_cmd = anchors[:, 1]
        path_ego = np.concatenate([[[0.0, 0.0]], anchors, [[200.0, anchors[-1, 1]]]])
        # Longitudinal: IDM behind the corridor lead, then the lane-end and give-way constraints.
        gap, lead_speed = self._corridor_lead(path_ego)
        accel = idm_acceleration(ego.speed, desired, gap, lead_speed)
        if self.reason == "follow":  # name the longitudinal reason when no lateral one applies
            limit = env.geometry.speed_limit_at(env.progress)
            if gap is not None and accel < -1.0:
                self.reason = "brake for lead"
            elif desired < 0.9 * limit:
                self.reason = "slow for limit"
        for limit in (self._lane_end_acceleration(target), self._give_way_acceleration()):
            if limit is not None:  # each constraint is an upper bound on the acceleration
                accel = min(accel, limit)
        accel = float(np.clip(accel, -B_MAX, A_MAX + 1.5))
        v_cmd = max(0.0, ego.speed + accel / env.config.controller.speed_kp)
        return lateral_cmd, v_cmd

    def act(self) -> np.ndarray:
        lateral, v_cmd = self.plan()
        env = self.env
        lateral = np.clip(lateral, -env.config.lateral_limit, env.config.lateral_limit)
        v_cmd = float(np.clip(v_cmd, env.config.min_speed_command, env.config.max_speed_command))
        if env.config.action_space == "waypoint":
            return np.concatenate([lateral, [v_cmd]]).astype(np.float32)
        ego = self.ego
        self.controller.set_command(env.anchors_x, lateral, v_cmd, ego.position, ego.heading)
        steer, eta = self.controller.control(ego.position, ego.heading, ego.speed, env.step_dt)
        return np.array([steer, eta], dtype=np.float32)


def _time_to_cover(distance: float, speed: float, top_speed: float) -> float:
    """Seconds to drive ``distance`` from ``speed`` accelerating at A_MAX up to ``top_speed``."""
    if distance <= 0:
        return 0.0
    top_speed = max(top_speed, speed, 0.5)
    t_acc = (top_speed - speed) / A_MAX
    d_acc = speed * t_acc + 0.5 * A_MAX * t_acc * t_acc
    if d_acc >= distance:
        return (-speed + math.sqrt(speed * speed + 2 * A_MAX * distance)) / A_MAX
    return t_acc + (distance - d_acc) / top_speed
