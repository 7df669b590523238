"""Deterministic structured scenes for unit tests: points sampled on surfaces, seen from poses.

A test fixture, not a simulator: points are drawn uniformly (by area) on the surfaces of a
scene made of planar rectangles (ground, walls, box faces) and vertical cylinders (poles),
with no occlusion and no beam pattern. Every scan draws fresh surface samples (as a LiDAR
never hits the same spot twice) and adds isotropic Gaussian noise, then expresses the
points in the sensor frame of its pose.

Frames and units: the scene is built in a fixed `world` frame (metres, z up); a sensor pose
`T_world_sensor` (4x4) maps sensor points into the world; scans are returned in the sensor
frame. For a pair of scans (i, i+1), `T` maps points of scan i+1 into the frame of scan i,
the convention of docs/architecture.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from dbicp_ros import se3


@dataclass(frozen=True)
class Rectangle:
    """A planar rectangle `origin + u * edge_u + v * edge_v`, u, v in [0, 1] (metres)."""

    origin: tuple[float, float, float]
    edge_u: tuple[float, float, float]
    edge_v: tuple[float, float, float]

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.edge_u, self.edge_v)))

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        uv = rng.random((count, 2))
        return (np.asarray(self.origin) + uv[:, :1] * np.asarray(self.edge_u)
                + uv[:, 1:] * np.asarray(self.edge_v))


@dataclass(frozen=True)
class Cylinder:
    """The side of a vertical cylinder: axis through (x, y) from z_min to z_max (metres)."""

    center_xy: tuple[float, float]
    radius: float
    z_min: float
    z_max: float

    @property
    def area(self) -> float:
        return 2.0 * np.pi * self.radius * (self.z_max - self.z_min)

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        angle = rng.uniform(0.0, 2.0 * np.pi, count)
        z = rng.uniform(self.z_min, self.z_max, count)
        return np.column_stack([self.center_xy[0] + self.radius * np.cos(angle),
                                self.center_xy[1] + self.radius * np.sin(angle), z])


def box_faces(center: tuple[float, float, float], size: tuple[float, float, float],
              yaw: float = 0.0) -> list[Rectangle]:
    """The five visible faces (four sides and the top) of a box resting on its bottom face.

    `center` is the centre of the bottom face, `size` (length x, width y, height z) in
    metres, `yaw` the rotation about z in radians."""
    rotation = Rotation.from_euler("z", yaw).as_matrix()
    lx, ly, lz = size
    corner = np.asarray(center) + rotation @ np.array([-lx / 2, -ly / 2, 0.0])
    ex, ey, ez = rotation @ np.array([lx, 0, 0]), rotation @ np.array([0, ly, 0]), np.array([0, 0, lz])
    faces = [(corner, ex, ez), (corner, ey, ez), (corner + ex, ey, ez), (corner + ey, ex, ez),
             (corner + ez, ex, ey)]
    return [Rectangle(tuple(o), tuple(u), tuple(v)) for o, u, v in faces]


@dataclass(frozen=True)
class Scene:
    """A set of surfaces sampled uniformly by area."""

    surfaces: tuple = field(default_factory=tuple)

    def sample(self, num_points: int, rng: np.random.Generator) -> np.ndarray:
        """`num_points` points (world frame, metres), drawn by area over all surfaces."""
        areas = np.array([s.area for s in self.surfaces])
        counts = rng.multinomial(num_points, areas / areas.sum())
        return np.concatenate([s.sample(int(c), rng) for s, c in zip(self.surfaces, counts)])


def structured_scene() -> Scene:
    """A 40 m x 40 m walled yard: ground, four walls 4 m high, six boxes and five poles."""
    half, height = 20.0, 4.0
    surfaces: list = [
        Rectangle((-half, -half, 0.0), (2 * half, 0, 0), (0, 2 * half, 0)),
        Rectangle((-half, -half, 0.0), (2 * half, 0, 0), (0, 0, height)),
        Rectangle((-half, half, 0.0), (2 * half, 0, 0), (0, 0, height)),
        Rectangle((-half, -half, 0.0), (0, 2 * half, 0), (0, 0, height)),
        Rectangle((half, -half, 0.0), (0, 2 * half, 0), (0, 0, height)),
    ]
    boxes = [((6.0, 4.0, 0.0), (2.0, 1.5, 1.2), 0.3), ((-5.0, 7.0, 0.0), (3.0, 2.0, 2.5), -0.5),
             ((9.0, -6.0, 0.0), (1.0, 4.0, 1.0), 0.9), ((-8.0, -9.0, 0.0), (2.5, 2.5, 3.0), 0.1),
             ((14.0, 12.0, 0.0), (4.0, 1.0, 2.0), 1.2), ((-13.0, 2.0, 0.0), (1.5, 3.0, 1.8), 2.0)]
    for center, size, yaw in boxes:
        surfaces.extend(box_faces(center, size, yaw))
    for xy in [(3.0, -3.0), (-3.0, -5.0), (11.0, 3.0), (-10.0, 12.0), (2.0, 14.0)]:
        surfaces.append(Cylinder(xy, 0.15, 0.0, 5.0))
    return Scene(tuple(surfaces))


def room_scene() -> Scene:
    """A 16 m x 12 m room, walls 3 m high, with four boxes and two poles (no ceiling)."""
    lx, ly, height = 16.0, 12.0, 3.0
    x0, y0 = -lx / 2, -ly / 2
    surfaces: list = [
        Rectangle((x0, y0, 0.0), (lx, 0, 0), (0, ly, 0)),
        Rectangle((x0, y0, 0.0), (lx, 0, 0), (0, 0, height)),
        Rectangle((x0, -y0, 0.0), (lx, 0, 0), (0, 0, height)),
        Rectangle((x0, y0, 0.0), (0, ly, 0), (0, 0, height)),
        Rectangle((-x0, y0, 0.0), (0, ly, 0), (0, 0, height)),
    ]
    for center, size, yaw in [((3.0, 2.0, 0.0), (1.5, 1.0, 1.0), 0.4), ((-4.0, 3.0, 0.0), (2.0, 1.5, 2.0), -0.3),
                              ((4.5, -3.5, 0.0), (1.0, 2.5, 1.5), 1.0), ((-3.0, -3.0, 0.0), (1.2, 1.2, 0.8), 0.2)]:
        surfaces.extend(box_faces(center, size, yaw))
    for xy in [(1.0, -2.0), (-1.5, 4.0)]:
        surfaces.append(Cylinder(xy, 0.2, 0.0, 3.0))
    return Scene(tuple(surfaces))


def corridor_scene(length: float = 100.0, half_width: float = 2.0, height: float = 3.0) -> Scene:
    """Two parallel walls (y = +-half_width) and a floor, along x: nothing constrains x."""
    x0 = -length / 2
    return Scene((
        Rectangle((x0, -half_width, 0.0), (length, 0, 0), (0, 2 * half_width, 0)),
        Rectangle((x0, -half_width, 0.0), (length, 0, 0), (0, 0, height)),
        Rectangle((x0, half_width, 0.0), (length, 0, 0), (0, 0, height)),
    ))


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0,
         pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """A 4x4 pose from a translation (metres) and z-y-x Euler angles (radians)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def scan_from_pose(scene: Scene, T_world_sensor: np.ndarray, num_points: int,
                   noise_std: float, rng: np.random.Generator) -> np.ndarray:
    """Fresh surface samples with isotropic noise (std metres), in the sensor frame (N, 3),
    ordered by azimuth about the sensor's z axis as a spinning LiDAR delivers its returns."""
    points_world = scene.sample(num_points, rng)
    points_world = points_world + rng.normal(0.0, noise_std, points_world.shape)
    T_sensor_world = se3.inverse(T_world_sensor)
    points = points_world @ T_sensor_world[:3, :3].T + T_sensor_world[:3, 3]
    return points[np.argsort(np.arctan2(points[:, 1], points[:, 0]), kind="stable")]


def scan_pair(scene: Scene, T_world_sensor_i: np.ndarray, T_world_sensor_j: np.ndarray,
              num_points: int, noise_std: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scans i and j = i+1 of `scene` and the true `T` mapping scan j into scan i.

    Returns (points_i (N,3), points_j (N,3), T (4,4)); the same seed gives the same pair."""
    rng = np.random.default_rng(seed)
    points_i = scan_from_pose(scene, T_world_sensor_i, num_points, noise_std, rng)
    points_j = scan_from_pose(scene, T_world_sensor_j, num_points, noise_std, rng)
    return points_i, points_j, se3.inverse(T_world_sensor_i) @ T_world_sensor_j
