"""Moving objects of a world: cars on the roads, pedestrians on the sidewalks and walkways.

A `Mover` is a rigid triangle mesh in its own frame (x forward, z up, origin on the ground
under its centre) that travels along a route in the world frame "map" at a constant speed,
looping past the route's end; its pose is a function of time alone, so the same stamp gives
the same scene in every process. The ray caster places every mover at its pose at the
sweep's reference stamp (motion within a sweep is ignored) and leaves out one that would
contain the sensor. The ground truth stays the sensor's pose: movers are what odometry
must ignore.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbicp_ros.sim import meshes
from dbicp_ros.sim.terrain import path_arc_length


@dataclass(frozen=True)
class Mover:
    """One moving object.

    Attributes:
        material: reflectivity key (dbicp_ros.sim.world.REFLECTIVITY).
        mesh: (vertices (V,3), triangles (F,3)) in the object's frame, metres.
        route: (P, 2) polyline in the world frame, metres.
        route_height: (P,) ground height along the route, metres.
        speed: m/s along the route.
        phase: arc length, metres, at time 0.
        radius: horizontal radius of the object around its origin, metres.
    """

    material: str
    mesh: meshes.Mesh
    route: np.ndarray
    route_height: np.ndarray
    speed: float
    phase: float
    radius: float

    def pose_at(self, t: float) -> tuple[np.ndarray, float]:
        """(position (3,) metres, yaw rad) of the object's origin at time t seconds."""
        s_route = path_arc_length(self.route)
        s = (self.phase + self.speed * float(t)) % s_route[-1]
        x = np.interp(s, s_route, self.route[:, 0])
        y = np.interp(s, s_route, self.route[:, 1])
        z = np.interp(s, s_route, self.route_height)
        segment = min(int(np.searchsorted(s_route, s, side="right")) - 1, len(self.route) - 2)
        direction = self.route[segment + 1] - self.route[segment]
        return np.array([x, y, z]), float(np.arctan2(direction[1], direction[0]))

    def mesh_at(self, t: float) -> meshes.Mesh:
        """The object's mesh in the world frame at time t."""
        position, yaw = self.pose_at(t)
        c, s = np.cos(yaw), np.sin(yaw)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        vertices, triangles = self.mesh
        return vertices @ rotation.T + position, triangles


def car_mesh(rng: np.random.Generator) -> tuple[meshes.Mesh, float]:
    """A car body with its cabin (the parked cars' shape), and its horizontal radius."""
    length = rng.uniform(3.8, 5.0)
    collector = meshes.MeshCollector()
    collector.add("car", meshes.box((0.0, 0.0, 0.65), (length, 1.8, 0.8)))
    collector.add("car", meshes.box((rng.uniform(-0.4, 0.2), 0.0, 1.3), (0.55 * length, 1.6, 0.55)))
    return collector.merged()["car"], float(np.hypot(length / 2, 0.9))


def pedestrian_mesh(rng: np.random.Generator) -> tuple[meshes.Mesh, float]:
    """A standing person (body cylinder and head), 1.55-1.95 m tall, and its radius."""
    height = rng.uniform(1.55, 1.95)
    radius = rng.uniform(0.18, 0.25)
    collector = meshes.MeshCollector()
    collector.add("person", meshes.cylinder((0.0, 0.0, 0.0), radius, 0.86 * height, 8))
    head = 0.07 * height
    collector.add("person", meshes.ellipsoid((0.0, 0.0, height - head), (head, 0.8 * head, head), 3, 6))
    return collector.merged()["person"], float(radius)


def routes_mover(rng: np.random.Generator, material: str, routes: list[tuple[np.ndarray, np.ndarray]],
                 speed_range: tuple[float, float]) -> Mover:
    """A car or pedestrian on a route drawn from `routes` [(route (P,2), heights (P,))], at a
    uniformly random place along it and a speed uniform in speed_range (m/s)."""
    route, heights = routes[int(rng.integers(len(routes)))]
    mesh, radius = car_mesh(rng) if material == "car" else pedestrian_mesh(rng)
    length = float(path_arc_length(route)[-1])
    return Mover(material=material, mesh=mesh, route=route, route_height=heights,
                 speed=float(rng.uniform(*speed_range)), phase=float(rng.uniform(0.0, length)),
                 radius=radius)


def movers_meshes(movers, t: float, sensor_origins: np.ndarray) -> dict[str, list[meshes.Mesh]]:
    """{material: [world-frame meshes]} of the movers at time t, without those whose
    footprint (grown by 0.5 m) holds one of the sensor_origins (K, 3)."""
    lo, hi = sensor_origins[:, :2].min(0), sensor_origins[:, :2].max(0)
    out: dict[str, list[meshes.Mesh]] = {}
    for mover in movers:
        position, _ = mover.pose_at(t)
        gap = np.maximum(np.maximum(lo - position[:2], position[:2] - hi), 0.0)
        if np.hypot(*gap) < mover.radius + 0.5:
            continue
        out.setdefault(mover.material, []).append(mover.mesh_at(t))
    return out
