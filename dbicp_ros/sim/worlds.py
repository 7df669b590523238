"""Procedural, seeded worlds of triangle meshes for the ray caster.

World frame ("map"): metres, z up, the drivable centre line (`World.path`) starts at the
origin heading +x. Four kinds:

- "corridor": a straight tunnel or corridor along +x (rectangular or arched cross-section,
  4-8 m wide), perfectly smooth walls, floor and ceiling: no feature along the axis, so
  ICP is under-constrained there.
- "plain": a wide, gently undulating plain (waves of 0.05-0.3 m over 60-250 m) with a few
  sparse objects (posts, rocks, bushes), one every few thousand square metres.
- "street": a Manhattan grid of city blocks: roads, raised sidewalks with kerbs, building
  rows with facade pilasters and gaps (urban edges: facades at the sidewalk; residential
  edges: front yards with hedges and bushes), parked cars, street lights and trees; the path
  drives through the grid with 90-degree turns.
- "forest": an off-road track through uneven ground (waves of 0.3-1.5 m over 50-150 m
  plus 0.05-0.2 m bumps) among conifer and broadleaf trees.

Each world is generated from (kind, seed, length) alone and is large enough for the path
of `length` metres plus the sensor's range on every side of it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from dbicp_ros.errors import ConfigError
from dbicp_ros.sim import meshes
from dbicp_ros.sim.terrain import (Terrain, curvy_path, path_arc_length, rounded_polyline,
                                   straight_path)

WORLD_KINDS = ("corridor", "plain", "street", "forest")

# Diffuse reflectivity per material, in [0, 1]; scales the simulated intensity.
REFLECTIVITY = {
    "ground": 0.25, "road": 0.12, "sidewalk": 0.35, "building": 0.45, "wall": 0.40,
    "car": 0.70, "pole": 0.50, "trunk": 0.30, "canopy": 0.18, "rock": 0.35,
}

# How far from the path, metres, the world is filled with geometry.
_MARGIN = 130.0


@dataclass
class World:
    """A ray-castable world.

    Attributes:
        kind: one of WORLD_KINDS.
        seed: the generator seed.
        path: (K, 2) drivable centre line in the world frame, points 0.5 m apart.
        terrain: ground height under the path (the vehicle drives on it).
        meshes: {material: (vertices (V,3), triangles (F,3))} in the world frame.
        lane_half_width: how far, metres, a trajectory may wander sideways off the path.
        max_curvature: largest path curvature, 1/m (for speed limits in turns).
    """

    kind: str
    seed: int
    path: np.ndarray
    terrain: Terrain
    meshes: dict[str, meshes.Mesh]
    lane_half_width: float
    max_curvature: float
    _scene: object = field(default=None, repr=False, compare=False)
    _materials: tuple = field(default=(), repr=False, compare=False)

    @property
    def path_length(self) -> float:
        """Length of the drivable centre line, metres."""
        return float(path_arc_length(self.path)[-1])

    @property
    def num_triangles(self) -> int:
        return int(sum(len(t) for _, t in self.meshes.values()))

    def scene(self):
        """The open3d RaycastingScene of all meshes (built once, one geometry per material)."""
        if self._scene is None:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            materials = []
            for material, (vertices, triangles) in self.meshes.items():
                geometry_id = scene.add_triangles(
                    o3d.core.Tensor(vertices.astype(np.float32)),
                    o3d.core.Tensor(triangles.astype(np.uint32)))
                if geometry_id != len(materials):
                    raise RuntimeError("open3d returned non-consecutive geometry ids")
                materials.append(material)
            self._scene, self._materials = scene, tuple(materials)
        return self._scene

    def reflectivity(self, geometry_ids: np.ndarray) -> np.ndarray:
        """Reflectivity of the material hit, per geometry id of a ray-cast result."""
        self.scene()
        table = np.array([REFLECTIVITY[m] for m in self._materials] + [0.0])
        ids = np.asarray(geometry_ids).astype(np.int64)
        ids = np.where((ids >= 0) & (ids < len(self._materials)), ids, len(self._materials))
        return table[ids]

    def __getstate__(self):
        # The open3d scene does not pickle; worker processes rebuild it on first use.
        state = self.__dict__.copy()
        state["_scene"], state["_materials"] = None, ()
        return state


def make_world(kind: str, seed: int, length: float = 600.0) -> World:
    """Generate the world `kind` (one of WORLD_KINDS) from `seed`, with a drivable path
    of at least `length` metres; the same (kind, seed, length) gives the same world."""
    if kind not in WORLD_KINDS:
        raise ConfigError(f"unknown world kind {kind!r}; known: {', '.join(WORLD_KINDS)}")
    if not np.isfinite(length) or length < 20.0:
        raise ConfigError(f"world length must be a finite number >= 20 m, got {length}")
    seed = int(seed)
    rng = np.random.default_rng([seed, WORLD_KINDS.index(kind)])
    builder = {"corridor": _corridor, "plain": _plain, "street": _street, "forest": _forest}[kind]
    return builder(rng, seed, float(length))


def _corridor(rng, seed, length) -> World:
    width = rng.uniform(4.0, 8.0)
    height = rng.uniform(3.0, 5.0)
    half = width / 2.0
    if rng.random() < 0.5:  # rectangular corridor
        profile = np.array([[-half, height], [-half, 0.0], [half, 0.0], [half, height], [-half, height]])
    else:  # tunnel: vertical walls up to 60 % of the height, then a polygonal arch
        wall = 0.6 * height
        angles = np.linspace(0.0, np.pi, 13)
        arch = np.column_stack([half * np.cos(angles), wall + (height - wall) * np.sin(angles)])
        profile = np.vstack([[[-half, wall], [-half, 0.0], [half, 0.0]], arch])
    collector = meshes.MeshCollector()
    collector.add("wall", meshes.extrusion(profile, -_MARGIN, length + _MARGIN, 20.0))
    return World("corridor", seed, straight_path(length), Terrain(), collector.merged(),
                 lane_half_width=0.15 * width, max_curvature=0.0)


def _plain(rng, seed, length) -> World:
    terrain = Terrain.random(rng, (0.05, 0.3), (60.0, 250.0), 4)
    path = curvy_path(rng, length, max_curvature=1.0 / 60.0)
    collector = meshes.MeshCollector()
    collector.add("ground", _ground(path, terrain, spacing=2.0))
    lo, hi = path.min(0) - _MARGIN, path.max(0) + _MARGIN
    count = rng.poisson(np.prod(hi - lo) / 4000.0)
    xy = _away_from(rng.uniform(lo, hi, size=(count, 2)), path, 6.0)
    for x, y in xy:
        z = terrain(x, y) - 0.2
        choice = rng.random()
        if choice < 0.4:
            collector.add("pole", meshes.cylinder((x, y, z), rng.uniform(0.05, 0.15), rng.uniform(1.0, 3.0), 8))
        elif choice < 0.7:
            size = rng.uniform(0.5, 2.0, size=3)
            collector.add("rock", meshes.box((x, y, z + size[2] / 2), size, rng.uniform(0, np.pi)))
        else:
            radius = rng.uniform(0.5, 1.5)
            collector.add("canopy", meshes.ellipsoid((x, y, z + 0.6 * radius), (radius, radius, 0.8 * radius), 4, 8))
    return World("plain", seed, path, terrain, collector.merged(), lane_half_width=2.0,
                 max_curvature=1.0 / 60.0)


def _forest(rng, seed, length) -> World:
    terrain = Terrain.combine(Terrain.random(rng, (0.3, 1.5), (50.0, 150.0), 4),
                              Terrain.random(rng, (0.05, 0.2), (4.0, 15.0), 6))
    path = curvy_path(rng, length, max_curvature=1.0 / 25.0)
    collector = meshes.MeshCollector()
    collector.add("ground", _ground(path, terrain, spacing=1.0, margin=90.0))
    lo, hi = path.min(0) - 70.0, path.max(0) + 70.0
    count = rng.poisson(np.prod(hi - lo) / 30.0)
    xy = _away_from(rng.uniform(lo, hi, size=(count, 2)), path, 3.5)
    distance, _ = cKDTree(path).query(xy)
    xy = xy[distance < 70.0]
    for x, y in xy:
        z = terrain(x, y) - 0.3
        trunk_radius = rng.uniform(0.1, 0.4)
        tree_height = rng.uniform(8.0, 22.0)
        collector.add("trunk", meshes.cylinder((x, y, z), trunk_radius, tree_height, 8))
        crown_base = rng.uniform(2.0, 0.5 * tree_height)
        crown_radius = rng.uniform(1.5, 4.0)
        if rng.random() < 0.5:  # conifer
            collector.add("canopy", meshes.cone((x, y, z + crown_base), crown_radius, tree_height - crown_base + 1.0, 8))
        else:  # broadleaf
            half_height = 0.5 * (tree_height - crown_base)
            collector.add("canopy", meshes.ellipsoid((x, y, z + crown_base + half_height),
                                                     (crown_radius, crown_radius, half_height), 4, 8))
    bushes = _away_from(rng.uniform(lo, hi, size=(rng.poisson(np.prod(hi - lo) / 200.0), 2)), path, 3.0)
    for x, y in bushes:
        radius = rng.uniform(0.3, 1.0)
        collector.add("canopy", meshes.ellipsoid((x, y, terrain(x, y)), (radius, radius, 0.7 * radius), 3, 6))
    return World("forest", seed, path, terrain, collector.merged(), lane_half_width=0.4,
                 max_curvature=1.0 / 25.0)


def _street(rng, seed, length) -> World:
    road_width = rng.uniform(9.0, 13.0)  # kerb to kerb
    sidewalk = rng.uniform(2.5, 4.0)
    kerb = rng.uniform(0.10, 0.18)
    block = rng.uniform(60.0, 110.0, size=2)
    pitch = block + road_width
    turn_radius = 8.0
    corners = _grid_walk(rng, pitch, length + 2.0 * pitch.max())
    path = rounded_polyline(corners, turn_radius)
    tree = cKDTree(path)
    collector = meshes.MeshCollector()
    lo = np.floor((path.min(0) - _MARGIN) / pitch).astype(int)
    hi = np.ceil((path.max(0) + _MARGIN) / pitch).astype(int)
    ground_lo, ground_hi = lo * pitch - road_width, hi * pitch + road_width
    collector.add("road", meshes.heightfield(
        (ground_lo[0], ground_hi[0]), (ground_lo[1], ground_hi[1]), 50.0, lambda x, y: np.zeros_like(x)))
    for i in range(lo[0], hi[0]):
        for j in range(lo[1], hi[1]):
            x0, y0 = i * pitch[0] + road_width / 2, j * pitch[1] + road_width / 2
            x1, y1 = x0 + block[0], y0 + block[1]
            centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
            if tree.query(centre)[0] > _MARGIN + 0.5 * np.linalg.norm(block):
                continue
            _city_block(rng, collector, (x0, y0, x1, y1), sidewalk, kerb)
    return World("street", seed, path, Terrain(), collector.merged(), lane_half_width=1.0,
                 max_curvature=1.0 / turn_radius)


def _grid_walk(rng, pitch, length) -> np.ndarray:
    """Intersections of a random walk on the street grid: straight runs of 1 to 3 blocks,
    then a left or right turn (never back), until `length` metres are covered."""
    corners = [np.zeros(2)]
    heading = np.array([1, 0])
    travelled = 0.0
    while travelled < length:
        blocks = rng.integers(1, 4)
        step = heading * pitch * blocks
        corners.append(corners[-1] + step)
        travelled += float(np.abs(step).sum())
        heading = np.array([-heading[1], heading[0]]) * (1 if rng.random() < 0.5 else -1)
    return np.array(corners)


def _city_block(rng, collector, bounds, sidewalk, kerb) -> None:
    """Sidewalk platform with kerbs, building rows on its four edges, and the trees,
    street lights and parked cars along its kerbs."""
    x0, y0, x1, y1 = bounds
    collector.add("sidewalk", meshes.box(((x0 + x1) / 2, (y0 + y1) / 2, (kerb - 0.5) / 2),
                                         (x1 - x0, y1 - y0, kerb + 0.5)))
    # Each edge: start corner, unit direction along the kerb, inward normal, length.
    edges = [((x0, y0), (1, 0), (0, 1), x1 - x0), ((x1, y1), (-1, 0), (0, -1), x1 - x0),
             ((x1, y0), (0, 1), (-1, 0), y1 - y0), ((x0, y1), (0, -1), (1, 0), y1 - y0)]
    for start, along, inward, edge_length in edges:
        start, along, inward = (np.asarray(v, dtype=float) for v in (start, along, inward))
        yaw = np.arctan2(along[1], along[0])
        _building_row(rng, collector, start + inward * sidewalk, along, inward, edge_length, yaw, kerb)
        _kerb_furniture(rng, collector, start, along, inward, edge_length, yaw, kerb)


def _building_row(rng, collector, start, along, inward, edge_length, yaw, kerb) -> None:
    """Buildings along one block edge, from `start` (the back of the sidewalk). Half the
    edges are urban (facades at the sidewalk), half residential (front yards of 3-8 m
    with hedges or bushes at the sidewalk)."""
    residential = rng.random() < 0.5
    if residential:
        u = rng.uniform(0.0, 2.0)
        while u < edge_length - 2.0:
            length = min(rng.uniform(2.0, 8.0), edge_length - u)
            if rng.random() < 0.5:  # a trimmed hedge
                centre = start + along * (u + length / 2) + inward * 0.5
                height = rng.uniform(0.6, 1.6)
                collector.add("canopy", meshes.box((*centre, kerb + height / 2), (length, 0.8, height), yaw))
            else:  # a few bushes
                for v in np.arange(0.5, length, rng.uniform(1.0, 2.5)):
                    xy = start + along * (u + v) + inward * rng.uniform(0.3, 1.5)
                    radius = rng.uniform(0.4, 1.0)
                    collector.add("canopy", meshes.ellipsoid((*xy, kerb + 0.6 * radius),
                                                             (radius, radius, 0.8 * radius), 3, 6))
            u += length + rng.uniform(1.0, 5.0)
    s = rng.uniform(0.0, 4.0)
    while s < edge_length - 6.0:
        width = min(rng.uniform(8.0, 25.0), edge_length - s)
        if rng.random() < 0.15:  # a gap between buildings
            s += rng.uniform(3.0, 10.0)
            continue
        depth, height = rng.uniform(10.0, 20.0), rng.uniform(5.0, 30.0)
        setback = rng.uniform(3.0, 8.0) if residential else rng.uniform(0.0, 1.5)
        centre = start + along * (s + width / 2) + inward * (setback + depth / 2)
        collector.add("building", meshes.box((*centre, kerb + height / 2 - 0.2), (width, depth, height + 0.4), yaw))
        if rng.random() < 0.6:  # pilasters or columns on the facade
            spacing = rng.uniform(3.0, 6.0)
            for u in np.arange(spacing / 2, width, spacing):
                base = start + along * (s + u) + inward * (setback - 0.15)
                collector.add("building", meshes.box((*base, kerb + height / 2), (0.5, 0.3, height), yaw))
        s += width


def _kerb_furniture(rng, collector, start, along, inward, edge_length, yaw, kerb) -> None:
    # Street lights on the sidewalk, 0.5 m from the kerb.
    for u in np.arange(rng.uniform(5.0, 15.0), edge_length - 5.0, rng.uniform(20.0, 35.0)):
        xy = start + along * u + inward * 0.5
        collector.add("pole", meshes.cylinder((*xy, kerb), rng.uniform(0.08, 0.15), rng.uniform(5.0, 8.0), 8))
    # A row of trees 1.3 m from the kerb on some edges.
    if rng.random() < 0.5:
        for u in np.arange(rng.uniform(4.0, 10.0), edge_length - 4.0, rng.uniform(8.0, 15.0)):
            xy = start + along * u + inward * 1.3
            trunk_height = rng.uniform(2.0, 4.0)
            collector.add("trunk", meshes.cylinder((*xy, kerb), rng.uniform(0.12, 0.25), trunk_height + 1.0, 8))
            radius = rng.uniform(1.5, 3.0)
            collector.add("canopy", meshes.ellipsoid((*xy, kerb + trunk_height + radius * 0.8),
                                                     (radius, radius, radius * 0.8), 4, 8))
    # Parked cars on the road, 1.1 m out from the kerb, clear of the intersections.
    u = 6.0 + rng.uniform(0.0, 4.0)
    while u < edge_length - 10.0:
        car_length = rng.uniform(3.8, 5.0)
        if rng.random() < 0.65:
            centre = start + along * (u + car_length / 2) - inward * 1.1
            collector.add("car", meshes.box((*centre, 0.65), (car_length, 1.8, 0.8), yaw))
            cabin = centre + along * rng.uniform(-0.4, 0.2)
            collector.add("car", meshes.box((*cabin, 1.3), (0.55 * car_length, 1.6, 0.55), yaw))
        u += car_length + rng.uniform(0.8, 6.0)


def _ground(path, terrain, spacing, margin=_MARGIN) -> meshes.Mesh:
    """Terrain mesh over the path's bounding box grown by `margin` metres."""
    lo, hi = path.min(0) - margin, path.max(0) + margin
    return meshes.heightfield((lo[0], hi[0]), (lo[1], hi[1]), spacing, terrain.height)


def _away_from(xy: np.ndarray, path: np.ndarray, clearance: float) -> np.ndarray:
    """The points of xy farther than `clearance` metres from every path point."""
    if len(xy) == 0:
        return xy.reshape(0, 2)
    distance, _ = cKDTree(path).query(xy)
    return xy[distance > clearance]
