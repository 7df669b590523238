"""Procedural, seeded worlds of triangle meshes for the ray caster: `make_world(kind, seed,
length)` and the builders of "corridor", "plain", "street" and "forest".

World frame ("map"): metres, z up, the drivable centre line (`World.path`) starts at the
origin heading +x. Nine kinds (WORLD_KINDS): these four, "indoor", "stairwell" and "garage"
(dbicp_ros.sim.built_worlds), "campus" and "construction" (dbicp_ros.sim.outdoor_worlds).
Options: moving cars and pedestrians (`moving_objects`, dbicp_ros.sim.movers) and
vegetation clutter (`vegetation`, dbicp_ros.sim.vegetation), both off by default. Each
world is generated from (kind, seed, length, options) alone and is large enough for the
path of `length` metres plus the sensor's range on every side of it; World and the helpers
the builders share are in dbicp_ros.sim.world. The worlds: docs/architecture.md.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dbicp_ros.errors import ConfigError
from dbicp_ros.sim import built_worlds, meshes, outdoor_worlds
from dbicp_ros.sim.terrain import (Terrain, curvy_path, rounded_polyline,
                                   straight_path)
from dbicp_ros.sim.world import WORLD_MARGIN, World, away_from, ground_mesh

WORLD_KINDS = ("corridor", "plain", "street", "forest", "indoor", "stairwell", "garage", "campus",
               "construction")
MOVING_OBJECT_WORLDS = ("street", "campus")
VEGETATION_WORLDS = ("forest", "campus", "plain")

def make_world(kind: str, seed: int, length: float = 600.0, *, moving_objects: int = 0,
               vegetation: int = 0) -> World:
    """Generate the world `kind` (one of WORLD_KINDS) from `seed`, with a drivable path
    of at least `length` metres; the same (kind, seed, length, options) gives the same world.

    moving_objects: cars and pedestrians moving near the path (MOVING_OBJECT_WORLDS only;
        dbicp_ros.sim.movers). vegetation: clumps of grass tufts and small bushes per 100
        square metres within 40 m of the path (VEGETATION_WORLDS only;
        dbicp_ros.sim.vegetation). Both default to 0, which leaves the world exactly as
        without them; each draws from its own generator, so it adds to the world without
        moving anything else.
    """
    if kind not in WORLD_KINDS:
        raise ConfigError(f"unknown world kind {kind!r}; known: {', '.join(WORLD_KINDS)}")
    if not np.isfinite(length) or length < 20.0:
        raise ConfigError(f"world length must be a finite number >= 20 m, got {length}")
    for name, value, worlds in (("moving_objects", moving_objects, MOVING_OBJECT_WORLDS),
                                ("vegetation", vegetation, VEGETATION_WORLDS)):
        if isinstance(value, bool) or int(value) != value or value < 0:
            raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")
        if value and kind not in worlds:
            raise ConfigError(f"{name} is made for the {', '.join(worlds)} worlds, not {kind!r}")
    seed = int(seed)
    index = WORLD_KINDS.index(kind)
    rng = np.random.default_rng([seed, index])
    if kind in ("corridor", "plain", "street", "forest"):
        builder = {"corridor": _corridor, "plain": _plain, "street": _street, "forest": _forest}[kind]
        world = builder(rng, seed, float(length))
    else:
        builder = {"indoor": built_worlds.indoor, "stairwell": built_worlds.stairwell,
                   "garage": built_worlds.garage, "campus": outdoor_worlds.campus,
                   "construction": outdoor_worlds.construction}[kind]
        world = builder(rng, seed, float(length))
    if moving_objects:
        from dbicp_ros.sim.movers import routes_mover

        mover_rng = np.random.default_rng([seed, index, 101])
        routes = world.mover_routes
        world.movers = tuple(routes_mover(mover_rng, material, routes[material], speeds)
                             for material, speeds in _mover_kinds(kind, int(moving_objects), mover_rng))
    if vegetation:
        from dbicp_ros.sim.vegetation import add_vegetation

        add_vegetation(world, np.random.default_rng([seed, index, 102]), int(vegetation))
    return world


def _mover_kinds(kind: str, count: int, rng) -> list[tuple[str, tuple[float, float]]]:
    """(material, speed range m/s) of each mover: the street half cars (4-12 m/s), half
    pedestrians (0.8-1.6 m/s); the campus pedestrians only."""
    cars = (count + 1) // 2 if kind == "street" else 0
    return [("car", (4.0, 12.0))] * cars + [("person", (0.8, 1.6))] * (count - cars)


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
    collector.add("wall", meshes.extrusion(profile, -WORLD_MARGIN, length + WORLD_MARGIN, 20.0))
    return World("corridor", seed, straight_path(length), Terrain(), collector.merged(),
                 lane_half_width=0.15 * width, max_curvature=0.0)


def _plain(rng, seed, length) -> World:
    terrain = Terrain.random(rng, (0.05, 0.3), (60.0, 250.0), 4)
    path = curvy_path(rng, length, max_curvature=1.0 / 60.0)
    collector = meshes.MeshCollector()
    collector.add("ground", ground_mesh(path, terrain, spacing=2.0))
    lo, hi = path.min(0) - WORLD_MARGIN, path.max(0) + WORLD_MARGIN
    count = rng.poisson(np.prod(hi - lo) / 4000.0)
    xy = away_from(rng.uniform(lo, hi, size=(count, 2)), path, 6.0)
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
    collector.add("ground", ground_mesh(path, terrain, spacing=1.0, margin=90.0))
    lo, hi = path.min(0) - 70.0, path.max(0) + 70.0
    count = rng.poisson(np.prod(hi - lo) / 30.0)
    xy = away_from(rng.uniform(lo, hi, size=(count, 2)), path, 3.5)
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
            collector.add("canopy", meshes.cone((x, y, z + crown_base), crown_radius,
                                                tree_height - crown_base + 1.0, 8))
        else:  # broadleaf
            half_height = 0.5 * (tree_height - crown_base)
            collector.add("canopy", meshes.ellipsoid((x, y, z + crown_base + half_height),
                                                     (crown_radius, crown_radius, half_height), 4, 8))
    bushes = away_from(rng.uniform(lo, hi, size=(rng.poisson(np.prod(hi - lo) / 200.0), 2)), path, 3.0)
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
    sidewalk_loops = []
    lo = np.floor((path.min(0) - WORLD_MARGIN) / pitch).astype(int)
    hi = np.ceil((path.max(0) + WORLD_MARGIN) / pitch).astype(int)
    ground_lo, ground_hi = lo * pitch - road_width, hi * pitch + road_width
    collector.add("road", meshes.heightfield(
        (ground_lo[0], ground_hi[0]), (ground_lo[1], ground_hi[1]), 50.0, lambda x, y: np.zeros_like(x)))
    for i in range(lo[0], hi[0]):
        for j in range(lo[1], hi[1]):
            x0, y0 = i * pitch[0] + road_width / 2, j * pitch[1] + road_width / 2
            x1, y1 = x0 + block[0], y0 + block[1]
            centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
            if tree.query(centre)[0] > WORLD_MARGIN + 0.5 * np.linalg.norm(block):
                continue
            _city_block(rng, collector, (x0, y0, x1, y1), sidewalk, kerb)
            if tree.query(centre)[0] < 0.5 * np.linalg.norm(block) + 40.0:
                inset = sidewalk / 2.0
                loop = np.array([[x0 + inset, y0 + inset], [x1 - inset, y0 + inset], [x1 - inset, y1 - inset],
                                 [x0 + inset, y1 - inset], [x0 + inset, y0 + inset]])
                sidewalk_loops.append((loop, np.full(len(loop), kerb)))
    routes = {"car": _lane_routes(corners, road_width, ground_lo, ground_hi), "person": sidewalk_loops}
    return World("street", seed, path, Terrain(), collector.merged(), lane_half_width=1.0,
                 max_curvature=1.0 / turn_radius, mover_routes=routes)


def _lane_routes(corners, road_width, lo, hi) -> list[tuple[np.ndarray, np.ndarray]]:
    """The two lanes (right-hand traffic, road_width / 4 off the centre line) of every road
    the path drives along, across the whole world (from `lo` to `hi`), as mover routes."""
    routes, seen = [], set()
    for a, b in zip(corners[:-1], corners[1:]):
        axis = 0 if abs(b[0] - a[0]) > abs(b[1] - a[1]) else 1
        line = round(float(a[1 - axis]), 3)
        if (axis, line) in seen:
            continue
        seen.add((axis, line))
        for direction in (1.0, -1.0):
            along = np.array([lo[axis], hi[axis]])[:: int(direction)]
            # The lane to the right of the direction of travel.
            right = -direction if axis == 0 else direction
            route = np.zeros((2, 2))
            route[:, axis] = along
            route[:, 1 - axis] = line + right * road_width / 4.0
            routes.append((route, np.zeros(2)))
    return routes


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
