"""A fake ``carla`` module for ``CarlaDriveEnv``'s tests: the calls the env makes, on a kinematic world.

The world is one straight road along +x (CARLA's frame: y to the right): a driving lane of width
``LANE_WIDTH`` centred on y = 0 (road 1, lane -1) and one beside it at y = +LANE_WIDTH (road 1,
lane -2), grass beyond. The ego is a kinematic bicycle (throttle / brake accelerate it, steer turns it,
CARLA's signs: steer > 0 turns right). Sensors deliver as CARLA's do in synchronous mode: the camera
once per tick with the tick's frame, the collision sensor whenever a test schedules a contact with
``world.collide_at(frame, type_id, actor_id)``. Nothing here is CARLA's code; the names follow the
CARLA 0.9.15 Python API that the env calls.
"""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

LANE_WIDTH = 3.5
ROAD_LENGTH = 2000.0
ACCEL, DECEL, MAX_STEER_DEG, WHEELBASE = 4.0, 8.0, 70.0, 2.9


@dataclass
class Location:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass
class Rotation:
    pitch: float = 0.0
    yaw: float = 0.0
    roll: float = 0.0


@dataclass
class Transform:
    location: Location = field(default_factory=Location)
    rotation: Rotation = field(default_factory=Rotation)


@dataclass
class Vector3D:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass
class VehicleControl:
    throttle: float = 0.0
    steer: float = 0.0
    brake: float = 0.0


class WeatherParameters:
    def __init__(self, **values: float):
        self.values = values


LaneType = SimpleNamespace(Driving="Driving")
TrafficLightState = SimpleNamespace(Red="Red", Yellow="Yellow", Green="Green")
VEHICLE_HALF_LENGTH = 2.45  # the Lincoln MKZ's bounding_box.extent.x
command = SimpleNamespace(DestroyActor=lambda actor: ("destroy", actor))


@dataclass
class Settings:
    synchronous_mode: bool = False
    fixed_delta_seconds: float | None = None


class Blueprint:
    def __init__(self, id: str):
        self.id = id
        self.attributes: dict[str, str] = {}

    def set_attribute(self, key: str, value: str) -> None:
        self.attributes[key] = value


class Library:
    IDS = (
        "vehicle.lincoln.mkz_2020",
        "vehicle.audi.a2",
        "sensor.camera.rgb",
        "sensor.other.collision",
        "sensor.other.lane_invasion",
    )

    def find(self, id: str) -> Blueprint:
        if id not in self.IDS:
            raise IndexError(f"blueprint {id!r} not found")
        return Blueprint(id)

    def filter(self, pattern: str) -> list[Blueprint]:
        prefix = pattern.rstrip("*")
        return [Blueprint(i) for i in self.IDS if i.startswith(prefix)]


class Actor:
    def __init__(self, world: FakeWorld, blueprint: Blueprint, transform: Transform, parent: Actor | None):
        world.next_id += 1
        self.id, self.type_id, self.world, self.parent = world.next_id, blueprint.id, world, parent
        self.attributes = dict(blueprint.attributes)
        self.transform = Transform(Location(**transform.location.__dict__), Rotation(**transform.rotation.__dict__))
        self.speed = 0.0
        self.control = VehicleControl()
        self.callback: Any = None
        self.autopilot = False
        self.bounding_box = SimpleNamespace(extent=Vector3D(VEHICLE_HALF_LENGTH, 0.9, 0.75))

    # vehicles
    def get_transform(self) -> Transform:
        return self.parent.get_transform() if self.parent is not None else self.transform

    def get_velocity(self) -> Vector3D:
        yaw = math.radians(self.transform.rotation.yaw)
        return Vector3D(self.speed * math.cos(yaw), self.speed * math.sin(yaw), 0.0)

    def get_speed_limit(self) -> float:
        return 50.0  # km/h

    def get_physics_control(self) -> Any:
        return SimpleNamespace(wheels=[SimpleNamespace(max_steer_angle=MAX_STEER_DEG)])

    def apply_control(self, control: VehicleControl) -> None:
        self.control = control

    def set_autopilot(self, enabled: bool, port: int) -> None:
        self.autopilot, self.world.tm_ports = enabled, {*self.world.tm_ports, port}
        self.speed = 8.0

    # sensors
    def listen(self, callback: Any) -> None:
        self.callback = callback

    def stop(self) -> None:
        self.callback = None

    def physics(self, dt: float) -> None:
        if self.parent is not None or not self.type_id.startswith("vehicle."):
            return
        c = self.control
        self.speed = max(0.0, self.speed + (ACCEL * c.throttle - DECEL * c.brake) * dt)
        yaw = math.radians(self.transform.rotation.yaw)
        wheel = math.radians(c.steer * MAX_STEER_DEG)  # CARLA: steer > 0 turns right, i.e. toward +y
        self.transform.location.x += self.speed * math.cos(yaw) * dt
        self.transform.location.y += self.speed * math.sin(yaw) * dt
        self.transform.rotation.yaw = math.degrees(yaw + self.speed / WHEELBASE * math.tan(wheel) * dt)


class Waypoint:
    def __init__(self, x: float, y: float, lane_id: int = -1, junctions: tuple = (), road_split: float = ROAD_LENGTH):
        self.transform = Transform(Location(x, y, 0.0), Rotation(yaw=0.0))
        # Road 1 up to road_split, road 2 after it (a road boundary on the straight, as between OpenDRIVE roads).
        self.road_id, self.lane_id, self.lane_width = (1 if x < road_split else 2), lane_id, LANE_WIDTH
        self.junctions, self.road_split = junctions, road_split
        self.is_intersection = any(start <= x <= end for start, end in junctions)

    lane_type = "Driving"

    def get_left_lane(self) -> Waypoint | None:  # lane -2 (y = +LANE_WIDTH) is right of lane -1
        y = self.transform.location.y - LANE_WIDTH
        x = self.transform.location.x
        return Waypoint(x, y, self.lane_id + 1, self.junctions, self.road_split) if self.lane_id < -1 else None

    def get_right_lane(self) -> Waypoint | None:
        y = self.transform.location.y + LANE_WIDTH
        x = self.transform.location.x
        return Waypoint(x, y, self.lane_id - 1, self.junctions, self.road_split) if self.lane_id > -2 else None

    def next(self, distance: float) -> list[Waypoint]:
        x = self.transform.location.x + distance
        if x > ROAD_LENGTH:
            return []
        return [Waypoint(x, self.transform.location.y, self.lane_id, self.junctions, self.road_split)]


@dataclass
class TrafficLight:
    """A light beside the road: its trigger volume (relative to it, x along the light's yaw) and state."""

    id: int
    transform: Transform
    trigger_volume: Any
    state: str = "Red"
    type_id: str = "traffic.traffic_light"

    def get_transform(self) -> Transform:
        return self.transform


class ActorList(list):
    def filter(self, pattern: str) -> ActorList:
        return ActorList(a for a in self if fnmatch.fnmatch(a.type_id, pattern))


class FakeMap:
    def __init__(self, town: str):
        self.name = f"Carla/Maps/{town}"
        self.junctions: tuple[tuple[float, float], ...] = ()  # (start x, end x) of each junction
        self.road_split = ROAD_LENGTH  # where road 1 ends and road 2 begins

    def get_waypoint(self, location: Location, project_to_road: bool = True, lane_type: Any = None) -> Any:
        lane = round(location.y / LANE_WIDTH)
        if lane not in (0, 1) or not 0.0 <= location.x <= ROAD_LENGTH:
            return None  # off the driving lanes (project_to_road=False)
        return Waypoint(location.x, lane * LANE_WIDTH, -1 - lane, self.junctions, self.road_split)

    def get_spawn_points(self) -> list[Transform]:
        return [Transform(Location(x, 0.0, 0.3)) for x in (60.0, 120.0, 400.0)]


class FakeWorld:
    def __init__(self, server: FakeServer, town: str):
        self.server, self.map, self.settings = server, FakeMap(town), Settings()
        self.frame, self.next_id, self.weather = 0, 0, None
        self.actors: list[Actor] = []
        self.tm_ports: set[int] = set()
        self.collisions: dict[int, tuple[str, int]] = {}
        self.invasions: dict[int, tuple[str, ...]] = {}  # frame -> the lane-marking type names crossed
        self.traffic_lights: list[TrafficLight] = []

    def add_traffic_light(self, x: float, junction: tuple[float, float], state: str = "Red") -> TrafficLight:
        """A light at x whose trigger volume spans the base lane (yaw 90: its x axis across the road),
        guarding the junction ``junction`` ahead; the map gets that junction."""
        self.map.junctions = (*self.map.junctions, junction)
        self.next_id += 1
        volume = SimpleNamespace(location=Location(0.0, 0.0, 0.0), extent=Vector3D(1.5, 2.0, 2.0))
        light = TrafficLight(self.next_id, Transform(Location(x, 0.0, 0.0), Rotation(yaw=90.0)), volume, state)
        self.traffic_lights.append(light)
        return light

    def add_stop_sign(self, x: float) -> TrafficLight:
        """A stop sign on the base lane at x; its trigger volume is the 5 m x 3 m box around it."""
        self.next_id += 1
        volume = SimpleNamespace(location=Location(0.0, 0.0, 0.0), extent=Vector3D(2.5, 1.5, 2.0))
        sign = TrafficLight(self.next_id, Transform(Location(x, 0.0, 0.0)), volume, "", type_id="traffic.stop")
        self.traffic_lights.append(sign)
        return sign

    def get_actors(self) -> ActorList:
        return ActorList([*self.actors, *self.traffic_lights])

    def get_map(self) -> FakeMap:
        return self.map

    def get_settings(self) -> Settings:
        return Settings(self.settings.synchronous_mode, self.settings.fixed_delta_seconds)

    def apply_settings(self, settings: Settings) -> None:
        self.settings = Settings(settings.synchronous_mode, settings.fixed_delta_seconds)

    def set_weather(self, weather: WeatherParameters) -> None:
        self.weather = weather

    def get_blueprint_library(self) -> Library:
        return Library()

    def spawn_actor(self, blueprint: Blueprint, transform: Transform, attach_to: Actor | None = None) -> Actor:
        actor = Actor(self, blueprint, transform, attach_to)
        self.actors.append(actor)
        return actor

    def try_spawn_actor(self, blueprint: Blueprint, transform: Transform) -> Actor | None:
        return self.spawn_actor(blueprint, transform)

    def collide_at(self, frame: int, type_id: str, actor_id: int) -> None:
        self.collisions[frame] = (type_id, actor_id)

    def invade_at(self, frame: int, *marking_types: str) -> None:
        """A LaneInvasionEvent at ``frame`` crossing markings of these ``carla.LaneMarkingType`` names."""
        self.invasions[frame] = marking_types

    def tick(self, timeout: float | None = None) -> int:
        if self.server.tick_timeout_at == self.frame + 1:
            raise RuntimeError("time-out of 10000ms while waiting for the simulator, make sure it is up")
        assert self.settings.synchronous_mode, "the env must tick a synchronous world"
        dt = float(self.settings.fixed_delta_seconds or 0.05)
        for actor in self.actors:
            actor.physics(dt)
        self.frame += 1
        for sensor in [a for a in self.actors if a.callback is not None]:
            if sensor.type_id == "sensor.camera.rgb":
                w, h = int(sensor.attributes["image_size_x"]), int(sensor.attributes["image_size_y"])
                raw = bytes([10, 20, 30, 255]) * (w * h)  # BGRA
                sensor.callback(SimpleNamespace(frame=self.frame, width=w, height=h, raw_data=raw))
            elif sensor.type_id == "sensor.other.collision" and self.frame in self.collisions:
                type_id, actor_id = self.collisions[self.frame]
                sensor.callback(
                    SimpleNamespace(frame=self.frame, other_actor=SimpleNamespace(id=actor_id, type_id=type_id))
                )
            elif sensor.type_id == "sensor.other.lane_invasion" and self.frame in self.invasions:
                markings = [SimpleNamespace(type=SimpleNamespace(name=n)) for n in self.invasions[self.frame]]
                sensor.callback(SimpleNamespace(frame=self.frame, crossed_lane_markings=markings))
        return self.frame


class FakeTrafficManager:
    def __init__(self) -> None:
        self.synchronous = False
        self.seed: int | None = None

    def set_synchronous_mode(self, enabled: bool) -> None:
        self.synchronous = enabled

    def set_random_device_seed(self, seed: int) -> None:
        self.seed = seed


class FakeServer:
    """One server: its world, the client calls it got, and a scheduled tick time-out."""

    def __init__(self, town: str = "Town01"):
        self.world = FakeWorld(self, town)
        self.loads: list[str] = []
        self.destroyed: list[Actor] = []
        self.traffic_manager = FakeTrafficManager()
        self.tick_timeout_at: int | None = None

    def client(self, host: str, port: int, timeout_s: float) -> FakeClient:
        return FakeClient(self)


class FakeClient:
    def __init__(self, server: FakeServer):
        self.server = server

    def get_world(self) -> FakeWorld:
        return self.server.world

    def load_world(self, town: str, reset_settings: bool = True) -> FakeWorld:
        self.server.loads.append(town)
        settings = self.server.world.settings
        self.server.world = FakeWorld(self.server, town)
        if not reset_settings:
            self.server.world.settings = settings
        return self.server.world

    def get_trafficmanager(self, port: int) -> FakeTrafficManager:
        return self.server.traffic_manager

    def apply_batch_sync(self, commands: list, due_tick_cue: bool = False) -> list:
        for _, actor in commands:
            self.server.destroyed.append(actor)
            self.server.world.actors.remove(actor)
        return []


def straight_route_planner(world_map: Any, keypoints: Any, resolution: float) -> list:
    """The route planner's trace along the fake road: a waypoint every ``resolution`` m, lane following."""
    start, end = float(keypoints[0][0]), float(keypoints[-1][0])
    count = int((end - start) / resolution) + 1
    follow = SimpleNamespace(name="LANEFOLLOW")
    return [(Waypoint(start + i * resolution, 0.0), follow) for i in range(count)]


def module() -> SimpleNamespace:
    """The fake as the ``carla`` module the env expects."""
    return SimpleNamespace(
        Location=Location,
        Rotation=Rotation,
        Transform=Transform,
        VehicleControl=VehicleControl,
        WeatherParameters=WeatherParameters,
        LaneType=LaneType,
        TrafficLightState=TrafficLightState,
        command=command,
    )
