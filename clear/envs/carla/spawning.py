"""What ``CarlaDriveEnv.reset`` puts into the world: the ego at the route's start, its sensors, the traffic.

Functions of the carla module and world they are handed, so the env keeps only the episode's state; the
traffic draws from the env's ``np_random`` in the env's order (Traffic Manager seed, spawn-point order,
then one blueprint per vehicle), so a seeded reset spawns the same traffic.
"""

from __future__ import annotations

import math
import queue
from collections.abc import Sequence
from typing import Any

import numpy as np

from clear.envs.carla.route_plan import DenseRoute
from clear.envs.carla.route_xml import CarlaRoute


def spawn_ego(carla: Any, world: Any, blueprint_id: str, dense: DenseRoute, route: CarlaRoute | None) -> Any:
    """The ego ("hero") at the dense route's first point, facing its second, 0.5 m above the route."""
    blueprint = world.get_blueprint_library().find(blueprint_id)
    blueprint.set_attribute("role_name", "hero")
    start, ahead = dense.points[0], dense.points[min(1, len(dense.points) - 1)]
    yaw = math.degrees(math.atan2(ahead[1] - start[1], ahead[0] - start[0]))
    z = float(route.waypoints[0][2]) + 0.5 if route is not None else 0.5
    transform = carla.Transform(carla.Location(x=float(start[0]), y=float(start[1]), z=z), carla.Rotation(yaw=yaw))
    return world.spawn_actor(blueprint, transform)


def spawn_sensors(
    carla: Any, world: Any, ego: Any, image_size: tuple[int, int], fov: float, position: Sequence[float]
) -> tuple[list[Any], queue.Queue, list[Any], list[Any]]:
    """The ego's camera (``image_size``: width, height), collision and lane-invasion sensors, listening.

    Returns (the sensors, the camera's image queue, the collision events, the lane-invasion events).
    """
    library = world.get_blueprint_library()
    camera_bp = library.find("sensor.camera.rgb")
    camera_bp.set_attribute("image_size_x", str(image_size[0]))
    camera_bp.set_attribute("image_size_y", str(image_size[1]))
    camera_bp.set_attribute("fov", str(fov))
    x, y, z = position
    mount = carla.Transform(carla.Location(x=x, y=y, z=z), carla.Rotation())
    images: queue.Queue = queue.Queue()
    collisions: list[Any] = []
    invasions: list[Any] = []
    camera = world.spawn_actor(camera_bp, mount, attach_to=ego)
    camera.listen(images.put)
    collision = world.spawn_actor(library.find("sensor.other.collision"), carla.Transform(), attach_to=ego)
    collision.listen(collisions.append)
    invasion = world.spawn_actor(library.find("sensor.other.lane_invasion"), carla.Transform(), attach_to=ego)
    invasion.listen(invasions.append)
    return [camera, collision, invasion], images, collisions, invasions


def spawn_traffic(
    world: Any,
    world_map: Any,
    connection: Any,
    count: int,
    start: np.ndarray,
    np_random: np.random.Generator,
    actors: list[Any],
) -> None:
    """Up to ``count`` autopilot vehicles on spawn points over 10 m from ``start``, appended to ``actors``
    as they spawn (so a failure part-way still leaves every spawned one to be destroyed)."""
    if count == 0:
        return
    manager = connection.client.get_trafficmanager(connection.config.traffic_manager_port)
    manager.set_synchronous_mode(True)
    manager.set_random_device_seed(int(np_random.integers(0, 2**31 - 1)))
    blueprints = [b for b in world.get_blueprint_library().filter("vehicle.*")]
    spawn_points = list(world_map.get_spawn_points())
    spawn_points = [p for p in spawn_points if math.hypot(p.location.x - start[0], p.location.y - start[1]) > 10.0]
    order = np_random.permutation(len(spawn_points))
    for i in order[:count]:
        blueprint = blueprints[int(np_random.integers(0, len(blueprints)))]
        blueprint.set_attribute("role_name", "background")
        vehicle = world.try_spawn_actor(blueprint, spawn_points[int(i)])
        if vehicle is not None:
            vehicle.set_autopilot(True, connection.config.traffic_manager_port)
            actors.append(vehicle)
