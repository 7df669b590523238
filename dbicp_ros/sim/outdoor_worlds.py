"""Procedural outdoor worlds for walking platforms: "campus" and "construction" (built by
dbicp_ros.sim.worlds.make_world, returned as dbicp_ros.sim.world.World).

World frame "map": metres, z up, the path starts at the origin heading +x.

- "campus": rolling lawns with a paved walkway along a winding path, spaced buildings, trees,
  benches and lamp posts; its walkways are the routes of the moving pedestrians
  (`moving_objects`) and its lawns take vegetation clutter;
- "construction": uneven ground along a haul road among stacked shipping containers, gravel
  piles, material stacks, site fences, excavators and a tower crane.
Their dimensions are in docs/architecture.md.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dbicp_ros.sim import meshes
from dbicp_ros.sim.terrain import Terrain, curvy_path, path_arc_length, resample_polyline
from dbicp_ros.sim.world import World, away_from, ground_mesh


class _Placer:
    """Footprint circles kept `clearance` metres from a path and from each other."""

    def __init__(self, path: np.ndarray, clearance: float) -> None:
        self.tree = cKDTree(path)
        self.clearance = clearance
        self.circles: list[tuple[float, float, float]] = []

    def fits(self, x: float, y: float, radius: float) -> bool:
        if self.tree.query([x, y])[0] < self.clearance + radius:
            return False
        return all(np.hypot(x - cx, y - cy) > radius + r for cx, cy, r in self.circles)

    def take(self, x: float, y: float, radius: float) -> None:
        self.circles.append((x, y, radius))


def _beside_path(rng, path, heading, distance_range):
    """A point at a random arc position of the path, `distance_range` metres to its left or
    right, and the path's heading there."""
    k = int(rng.integers(len(path)))
    side = rng.choice([-1.0, 1.0])
    normal = np.array([-np.sin(heading[k]), np.cos(heading[k])])
    return path[k] + side * rng.uniform(*distance_range) * normal, float(heading[k])


def _tree(rng, collector, x, y, z) -> None:
    """A broadleaf tree: trunk of 2-5 m and an ellipsoid crown."""
    trunk = rng.uniform(2.0, 5.0)
    collector.add("trunk", meshes.cylinder((x, y, z - 0.2), rng.uniform(0.12, 0.35), trunk + 1.2, 8))
    radius = rng.uniform(1.5, 4.0)
    collector.add("canopy", meshes.ellipsoid((x, y, z + trunk + 0.8 * radius), (radius, radius, 0.8 * radius), 4, 8))


def _heading(path):
    return np.unwrap(np.arctan2(*np.gradient(path, axis=0).T[::-1]))


def campus(rng: np.random.Generator, seed: int, length: float) -> World:
    terrain = Terrain.random(rng, (0.05, 0.4), (60.0, 200.0), 4)
    path = curvy_path(rng, length, max_curvature=1.0 / 15.0)
    heading = _heading(path)
    walk_half = rng.uniform(1.25, 2.0)
    collector = meshes.MeshCollector()
    collector.add("ground", ground_mesh(path, terrain, spacing=2.5, margin=100.0))
    coarse = resample_polyline(path, 1.0)
    collector.add("sidewalk", meshes.ribbon(coarse, walk_half, terrain(coarse[:, 0], coarse[:, 1]) + 0.05))
    placer = _Placer(path, walk_half)
    routes = [_walk_loop(path, terrain, walk_half)]
    path_length = path_arc_length(path)[-1]
    for _ in range(int(path_length / 12.0)):
        centre, yaw = _beside_path(rng, path, heading, (16.0, 45.0))
        size = np.array([rng.uniform(12.0, 40.0), rng.uniform(10.0, 25.0)])
        radius = 0.5 * np.linalg.norm(size)
        if (not placer.fits(*centre, radius - 0.5 * size.min() + 8.0)
                or not placer.fits(*centre, 0.5 * size.min() + 6.0)):
            continue
        if any(np.hypot(*(centre - c[:2])) < radius + c[2] + 6.0 for c in placer.circles):
            continue
        yaw += rng.normal(0.0, 0.2)
        floor = float(terrain(*centre)) - 0.5
        building_height = rng.uniform(6.0, 25.0)
        collector.add("building", meshes.box((*centre, floor + building_height / 2), (*size, building_height), yaw))
        if rng.random() < 0.3:  # an L-shaped wing
            along = np.array([np.cos(yaw), np.sin(yaw)])
            wing = centre + along * size[0] * 0.35 + np.array([-along[1], along[0]]) * size[1] * 0.6
            wing_height = rng.uniform(4.0, building_height)
            collector.add("building", meshes.box((*wing, floor + wing_height / 2),
                                                 (0.3 * size[0], 0.6 * size[1], wing_height), yaw))
        placer.take(*centre, radius + 2.0)
        # A straight walkway from the main walkway to the building.
        nearest = path[placer.tree.query(centre)[1]]
        link = resample_polyline(np.array([nearest, centre]), 1.0)
        link = link[np.linalg.norm(link - centre, axis=1) > 0.5 * size.min() - 0.5]
        if len(link) >= 2:
            collector.add("sidewalk", meshes.ribbon(link, 1.0, terrain(link[:, 0], link[:, 1]) + 0.04))
    # Trees along the walkway, benches at its edge, lamp posts.
    s = path_arc_length(path)
    for u in np.arange(rng.uniform(3.0, 10.0), s[-1], rng.uniform(8.0, 20.0)):
        k = int(np.searchsorted(s, u))
        normal = np.array([-np.sin(heading[k]), np.cos(heading[k])])
        xy = path[k] + rng.choice([-1.0, 1.0]) * (walk_half + rng.uniform(2.5, 5.0)) * normal
        if placer.fits(*xy, 1.0):
            _tree(rng, collector, *xy, float(terrain(*xy)))
            placer.take(*xy, 1.0)
    for u in np.arange(rng.uniform(5.0, 20.0), s[-1], rng.uniform(20.0, 60.0)):
        k = int(np.searchsorted(s, u))
        side = rng.choice([-1.0, 1.0])
        normal = np.array([-np.sin(heading[k]), np.cos(heading[k])])
        xy = path[k] + side * (walk_half + 0.7) * normal
        _bench(collector, xy, heading[k] + (np.pi if side > 0 else 0.0), float(terrain(*xy)))
    for u in np.arange(rng.uniform(5.0, 15.0), s[-1], rng.uniform(25.0, 35.0)):
        k = int(np.searchsorted(s, u))
        normal = np.array([-np.sin(heading[k]), np.cos(heading[k])])
        xy = path[k] - (walk_half + 0.4) * normal
        collector.add("pole", meshes.cylinder((*xy, float(terrain(*xy)) - 0.2), 0.07, 4.2, 8))
    lo, hi = path.min(0) - 80.0, path.max(0) + 80.0
    for x, y in away_from(rng.uniform(lo, hi, size=(rng.poisson(np.prod(hi - lo) / 500.0), 2)), path, walk_half + 3.0):
        if placer.fits(x, y, 1.5):
            _tree(rng, collector, x, y, float(terrain(x, y)))
            placer.take(x, y, 1.5)
    return World("campus", seed, path, terrain, collector.merged(), lane_half_width=min(0.5, walk_half - 0.7),
                 max_curvature=1.0 / 15.0, mover_routes={"person": routes},
                 clutter_free_half_width=walk_half + 0.3)


def _walk_loop(path, terrain, walk_half) -> tuple[np.ndarray, np.ndarray]:
    """The pedestrians' loop: along the walkway on its right-hand side, back on the other."""
    coarse = resample_polyline(path, 1.0)
    tangent = np.gradient(coarse, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    offset = walk_half - 0.5
    loop = np.concatenate([coarse - offset * left, (coarse + offset * left)[::-1], coarse[:1] - offset * left[:1]])
    return loop, terrain(loop[:, 0], loop[:, 1]) + 0.05


def _bench(collector, xy, yaw, z) -> None:
    """A park bench facing `yaw` + pi/2: seat, backrest and two legs, 1.8 m long."""
    c, s = np.cos(yaw), np.sin(yaw)
    back = np.array([s, -c]) * 0.25
    for centre, size in (((*xy, z + 0.45), (1.8, 0.45, 0.06)), ((*(xy + back), z + 0.75), (1.8, 0.05, 0.45)),
                         ((*(xy + 0.8 * np.array([c, s])), z + 0.22), (0.06, 0.45, 0.45)),
                         ((*(xy - 0.8 * np.array([c, s])), z + 0.22), (0.06, 0.45, 0.45))):
        collector.add("furniture", meshes.box(centre, size, yaw))


def construction(rng: np.random.Generator, seed: int, length: float) -> World:
    terrain = Terrain.combine(Terrain.random(rng, (0.2, 0.8), (20.0, 60.0), 3),
                              Terrain.random(rng, (0.05, 0.15), (5.0, 12.0), 5))
    path = curvy_path(rng, length, max_curvature=1.0 / 20.0)
    heading = _heading(path)
    collector = meshes.MeshCollector()
    collector.add("ground", ground_mesh(path, terrain, spacing=1.5, margin=80.0))
    placer = _Placer(path, 4.0)
    path_length = path_arc_length(path)[-1]

    def ground_under(centre, size, yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        half_extents = np.array([[a * size[0] / 2, b * size[1] / 2] for a in (-1, 1) for b in (-1, 1)])
        corners = centre + half_extents @ np.array([[c, s], [-s, c]])
        return float(terrain(corners[:, 0], corners[:, 1]).min()) - 0.05

    for _ in range(int(path_length / 8.0)):  # container rows
        centre, yaw = _beside_path(rng, path, heading, (6.0, 30.0))
        yaw += rng.choice([0.0, np.pi / 2]) + rng.normal(0.0, 0.1)
        long = rng.random() < 0.4
        size = np.array([12.19 if long else 6.06, 2.44])
        count = int(rng.integers(1, 5))
        across = np.array([-np.sin(yaw), np.cos(yaw)])
        radius = 0.5 * np.hypot(size[0], count * (size[1] + 0.3))
        middle = centre + across * (count - 1) * (size[1] + 0.3) / 2
        if not placer.fits(*middle, radius):
            continue
        placer.take(*middle, radius)
        for i in range(count):
            xy = centre + across * i * (size[1] + 0.3)
            z = ground_under(xy, size, yaw)
            for _level in range(int(rng.integers(1, 4))):
                height = 2.59 if rng.random() < 0.7 else 2.9
                collector.add("container", meshes.box((*xy, z + height / 2), (*size, height),
                                                      yaw + rng.normal(0.0, 0.01)))
                z += height
    for _ in range(int(path_length / 12.0)):  # gravel and sand piles
        centre, _ = _beside_path(rng, path, heading, (6.0, 35.0))
        radius, height = rng.uniform(2.0, 6.0), rng.uniform(1.0, 3.5)
        if not placer.fits(*centre, radius):
            continue
        placer.take(*centre, radius)
        vertices, triangles = meshes.cone((*centre, float(terrain(*centre)) - 0.3), radius, height, 14)
        vertices = vertices.copy()
        wobble = rng.uniform(0.75, 1.25, size=14)
        vertices[:14, :2] = centre + (vertices[:14, :2] - centre) * wobble[:, None]
        vertices[14, :2] += rng.normal(0.0, 0.15 * radius, size=2)
        collector.add("gravel", (vertices, triangles))
    for _ in range(int(path_length / 10.0)):  # stacks of material and pipes
        centre, yaw = _beside_path(rng, path, heading, (5.0, 30.0))
        yaw += rng.uniform(0.0, np.pi)
        if not placer.fits(*centre, 3.5):
            continue
        placer.take(*centre, 3.5)
        z = float(terrain(*centre))
        if rng.random() < 0.5:
            size = (rng.uniform(3.0, 6.0), rng.uniform(1.0, 2.0), rng.uniform(0.4, 1.2))
            collector.add("rock", meshes.box((*centre, z + size[2] / 2 - 0.05), size, yaw))
        else:
            pipe_radius, pipe_length = rng.uniform(0.2, 0.6), rng.uniform(4.0, 6.0)
            across = np.array([-np.sin(yaw), np.cos(yaw)])
            for i in range(int(rng.integers(2, 5))):
                _pipe(collector, centre + across * i * 2.1 * pipe_radius, z + pipe_radius - 0.05,
                      pipe_radius, pipe_length, yaw)
    for _ in range(int(path_length / 30.0) + 1):  # site fences
        start, yaw = _beside_path(rng, path, heading, (6.0, 15.0))
        yaw += rng.normal(0.0, 0.1)
        along = np.array([np.cos(yaw), np.sin(yaw)])
        solid = rng.random() < 0.5
        for i in range(int(rng.integers(5, 25))):
            xy = start + along * i * 3.6
            if placer.tree.query(xy)[0] < 4.0:
                break
            z = float(terrain(*xy))
            if solid:
                collector.add("fence", meshes.box((*(xy + along * 1.75), z + 1.0), (3.5, 0.05, 2.0), yaw))
            else:
                collector.add("fence", meshes.cylinder((*xy, z - 0.1), 0.03, 2.1, 6))
                for rail in (0.5, 1.9):
                    collector.add("fence", meshes.box((*(xy + along * 1.8), z + rail), (3.6, 0.04, 0.04), yaw))
            collector.add("concrete", meshes.box((*xy, z + 0.05), (0.6, 0.2, 0.2), yaw))
    for _ in range(int(path_length / 40.0) + 1):  # excavators
        centre, yaw = _beside_path(rng, path, heading, (7.0, 25.0))
        yaw += rng.uniform(0.0, 2.0 * np.pi)
        if not placer.fits(*centre, 5.0):
            continue
        placer.take(*centre, 5.0)
        _excavator(rng, collector, centre, yaw, float(terrain(*centre)))
    centre, _ = _beside_path(rng, path, heading, (12.0, 30.0))
    if placer.fits(*centre, 3.0):  # one tower crane
        z = float(terrain(*centre))
        mast = rng.uniform(25.0, 40.0)
        collector.add("machine", meshes.box((*centre, z + mast / 2), (1.6, 1.6, mast)))
        jib_yaw = rng.uniform(0.0, 2.0 * np.pi)
        along = np.array([np.cos(jib_yaw), np.sin(jib_yaw)])
        collector.add("machine", meshes.box((*(centre + along * 12.0), z + mast + 0.8), (45.0, 1.2, 1.6), jib_yaw))
    return World("construction", seed, path, terrain, collector.merged(), lane_half_width=1.0,
                 max_curvature=1.0 / 20.0)


def _pipe(collector, xy, z, radius, pipe_length, yaw) -> None:
    """A pipe lying on the ground along `yaw`, its axis `z` metres up."""
    vertices, triangles = meshes.cylinder((0.0, 0.0, -pipe_length / 2), radius, pipe_length, 10)
    c, s = np.cos(yaw), np.sin(yaw)
    # cylinder axis z -> horizontal direction (c, s, 0)
    rotation = np.array([[0.0, -s, c], [0.0, c, s], [-1.0, 0.0, 0.0]])
    collector.add("rock", (vertices @ rotation.T + np.array([*xy, z]), triangles))


def _excavator(rng, collector, centre, yaw, z) -> None:
    """Tracks, turning body, cab and a raised boom and arm."""
    c, s = np.cos(yaw), np.sin(yaw)
    side = np.array([-s, c])
    for sign in (-1.0, 1.0):
        collector.add("machine", meshes.box((*(centre + sign * 1.3 * side), z + 0.45), (4.5, 0.6, 0.9), yaw))
    swing = yaw + rng.uniform(-np.pi, np.pi)
    cs, ss = np.cos(swing), np.sin(swing)
    forward, left = np.array([cs, ss]), np.array([-ss, cs])
    collector.add("machine", meshes.box((*centre, z + 1.5), (3.2, 2.6, 1.2), swing))
    collector.add("machine", meshes.box((*(centre + 0.6 * forward + 0.7 * left), z + 2.9), (1.0, 0.95, 1.6), swing))
    joint = np.array([*(centre + 1.2 * forward), z + 2.0])
    for angle, segment in ((rng.uniform(0.4, 0.8), 5.5), (-rng.uniform(0.6, 1.2), 3.0)):  # boom, arm
        direction = np.array([cs * np.cos(angle), ss * np.cos(angle), np.sin(angle)])
        axis_y = np.array([-ss, cs, 0.0])
        rotation = np.column_stack([direction, axis_y, np.cross(direction, axis_y)])
        collector.add("machine", meshes.oriented_box(joint + 0.5 * segment * direction, (segment, 0.5, 0.6), rotation))
        joint = joint + segment * direction
