"""Vegetation clutter: grass tufts and small irregular bushes as triangle soup.

Real low vegetation returns a scatter of points from many small, randomly oriented
surfaces, not a closed surface: each tuft is 6-14 thin blades (one triangle each, 0.15-0.5 m
tall, leaning up to 35 deg), each bush 25-50 leaves (triangles of 5-15 cm) scattered in an
ellipsoid of 0.2-0.6 m radii. Clumps are 60 % tufts, 40 % bushes, set on the terrain,
uniformly over the ground within 40 m of the path and outside the band along it that the
world keeps clear (World.clutter_free_half_width: the lane half width plus 0.5 m unless
the world says otherwise, as the campus does for its walkway). Material "vegetation"; metres, world frame.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dbicp_ros.sim import meshes

_REACH = 40.0  # metres from the path that get clutter


def add_vegetation(world, rng: np.random.Generator, density: int) -> None:
    """Add `density` clumps per 100 square metres near `world.path` to world.meshes
    (material "vegetation"); resets the world's ray-casting scene."""
    lo, hi = world.path.min(0) - _REACH, world.path.max(0) + _REACH
    count = rng.poisson(density * np.prod(hi - lo) / 100.0)
    xy = rng.uniform(lo, hi, size=(count, 2))
    distance, _ = cKDTree(world.path).query(xy)
    clear = (world.lane_half_width + 0.5 if world.clutter_free_half_width is None
             else world.clutter_free_half_width)
    xy = xy[(distance < _REACH) & (distance > clear)]
    ground = world.terrain.height(xy[:, 0], xy[:, 1])
    tuft = rng.random(len(xy)) < 0.6
    parts = [_tufts(rng, xy[tuft], ground[tuft]), _bushes(rng, xy[~tuft], ground[~tuft])]
    parts = [part for part in parts if len(part[1])]
    if not parts:
        return
    collector = meshes.MeshCollector()
    if "vegetation" in world.meshes:
        collector.add("vegetation", world.meshes["vegetation"])
    for part in parts:
        collector.add("vegetation", part)
    world.meshes = {**world.meshes, **collector.merged()}
    world._scene, world._materials = None, ()


def _soup(triangles: np.ndarray) -> meshes.Mesh:
    """(n, 3, 3) triangle corners as an indexed mesh with unshared vertices."""
    return triangles.reshape(-1, 3), np.arange(3 * len(triangles)).reshape(-1, 3)


def _tufts(rng, xy: np.ndarray, ground: np.ndarray) -> meshes.Mesh:
    blades = rng.integers(6, 15, size=len(xy))
    owner = np.repeat(np.arange(len(xy)), blades)
    n = len(owner)
    base = np.column_stack([xy[owner], ground[owner]]) + np.column_stack(
        [rng.normal(0.0, 0.05, size=(n, 2)), np.zeros(n)])
    azimuth = rng.uniform(0.0, 2.0 * np.pi, size=n)
    lean = np.deg2rad(rng.uniform(0.0, 35.0, size=n))
    height = rng.uniform(0.15, 0.5, size=n)
    tip = base + height[:, None] * np.column_stack(
        [np.sin(lean) * np.cos(azimuth), np.sin(lean) * np.sin(azimuth), np.cos(lean)])
    across = 0.5 * rng.uniform(0.01, 0.03, size=n)[:, None] * np.column_stack(
        [-np.sin(azimuth), np.cos(azimuth), np.zeros(n)])
    return _soup(np.stack([base - across, base + across, tip], axis=1))


def _bushes(rng, xy: np.ndarray, ground: np.ndarray) -> meshes.Mesh:
    leaves = rng.integers(25, 51, size=len(xy))
    radii = rng.uniform(0.2, 0.6, size=(len(xy), 3))
    owner = np.repeat(np.arange(len(xy)), leaves)
    n = len(owner)
    # Leaf centres uniformly inside the ellipsoid resting on the ground.
    direction = rng.standard_normal((n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    inside = direction * rng.random(n)[:, None] ** (1.0 / 3.0) * radii[owner]
    centre = np.column_stack([xy[owner], ground[owner] + radii[owner, 2]]) + inside
    corners = centre[:, None, :] + rng.uniform(0.025, 0.075, size=(n, 1, 1)) * rng.standard_normal((n, 3, 3))
    return _soup(corners)
