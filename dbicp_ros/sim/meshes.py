"""Triangle-mesh primitives for the procedural worlds, as plain numpy arrays.

Every builder returns `(vertices (V,3) float64, triangles (F,3) int64)` in the world frame
(metres, z up). Triangles are wound counter-clockwise seen from outside, although the ray
caster does not depend on it. `MeshCollector` gathers primitives by material so that a
world becomes one ray-casting geometry per material, each with a reflectivity.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]


def box(center, size, yaw: float = 0.0) -> Mesh:
    """Axis-aligned box of `size` (sx, sy, sz) centred at `center`, rotated by `yaw`
    (radians) about the vertical axis through its centre."""
    sx, sy, sz = (0.5 * float(s) for s in size)
    corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    vertices = corners @ rotation.T + np.asarray(center, dtype=float)
    # Corner index = 4 * ix + 2 * iy + iz.
    triangles = np.array([
        [0, 1, 3], [0, 3, 2],  # -x
        [4, 6, 7], [4, 7, 5],  # +x
        [0, 4, 5], [0, 5, 1],  # -y
        [2, 3, 7], [2, 7, 6],  # +y
        [0, 2, 6], [0, 6, 4],  # -z
        [1, 5, 7], [1, 7, 3],  # +z
    ])
    return vertices, triangles


def cylinder(base, radius: float, height: float, segments: int = 10) -> Mesh:
    """Vertical closed cylinder standing on `base` (x, y, z of the bottom centre)."""
    angles = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    bottom = np.column_stack([ring, np.zeros(segments)])
    top = np.column_stack([ring, np.full(segments, height)])
    centres = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, height]])
    vertices = np.vstack([bottom, top, centres]) + np.asarray(base, dtype=float)
    i = np.arange(segments)
    j = (i + 1) % segments
    sides = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
    caps = np.concatenate([
        np.stack([np.full(segments, 2 * segments), j, i], 1),
        np.stack([np.full(segments, 2 * segments + 1), i + segments, j + segments], 1),
    ])
    return vertices, np.concatenate([sides, caps])


def cone(base, radius: float, height: float, segments: int = 10) -> Mesh:
    """Vertical closed cone with its base disc centred at `base`, apex above."""
    angles = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(segments)])
    vertices = np.vstack([ring, [[0.0, 0.0, height]], [[0.0, 0.0, 0.0]]]) + np.asarray(base, dtype=float)
    i = np.arange(segments)
    j = (i + 1) % segments
    sides = np.stack([i, j, np.full(segments, segments)], 1)
    bottom = np.stack([np.full(segments, segments + 1), j, i], 1)
    return vertices, np.concatenate([sides, bottom])


def ellipsoid(center, radii, rings: int = 6, segments: int = 10) -> Mesh:
    """Closed ellipsoid (UV sphere scaled by `radii` = (rx, ry, rz)) centred at `center`."""
    polar = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    angles = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    p, a = np.meshgrid(polar, angles, indexing="ij")
    body = np.stack([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)], axis=-1).reshape(-1, 3)
    vertices = np.vstack([[[0.0, 0.0, 1.0]], body, [[0.0, 0.0, -1.0]]])
    vertices = vertices * np.asarray(radii, dtype=float) + np.asarray(center, dtype=float)
    top, bottom = 0, len(vertices) - 1
    index = 1 + np.arange((rings - 1) * segments).reshape(rings - 1, segments)
    triangles = []
    for k in range(segments):
        kn = (k + 1) % segments
        triangles.append([top, index[0, kn], index[0, k]])
        triangles.append([bottom, index[-1, k], index[-1, kn]])
        for r in range(rings - 2):
            triangles.append([index[r, k], index[r, kn], index[r + 1, kn]])
            triangles.append([index[r, k], index[r + 1, kn], index[r + 1, k]])
    return vertices, np.asarray(triangles)


def heightfield(x_range, y_range, spacing: float,
                height: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> Mesh:
    """Regular-grid terrain z = height(x, y) over the rectangle x_range x y_range, with
    grid `spacing` metres (two triangles per cell)."""
    xs = np.arange(x_range[0], x_range[1] + spacing, spacing)
    ys = np.arange(y_range[0], y_range[1] + spacing, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.stack([gx, gy, height(gx, gy)], axis=-1).reshape(-1, 3)
    nx, ny = gx.shape
    index = np.arange(nx * ny).reshape(nx, ny)
    a, b = index[:-1, :-1].ravel(), index[1:, :-1].ravel()
    c, d = index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, triangles


def extrusion(profile_yz: np.ndarray, x_start: float, x_end: float, segment_length: float) -> Mesh:
    """Open surface swept by the polyline `profile_yz` (P,2) along the x axis from
    x_start to x_end, cut into pieces of at most segment_length metres."""
    profile_yz = np.asarray(profile_yz, dtype=float)
    count = max(1, int(np.ceil((x_end - x_start) / segment_length)))
    xs = np.linspace(x_start, x_end, count + 1)
    p = len(profile_yz)
    vertices = np.concatenate([np.column_stack([np.full(p, x), profile_yz]) for x in xs])
    triangles = []
    for k in range(count):
        i = k * p + np.arange(p - 1)
        triangles.append(np.stack([i, i + p, i + p + 1], 1))
        triangles.append(np.stack([i, i + p + 1, i + 1], 1))
    return vertices, np.concatenate(triangles)


class MeshCollector:
    """Accumulates primitives per material; `merged()` gives one mesh per material."""

    def __init__(self) -> None:
        self._parts: dict[str, list[Mesh]] = {}

    def add(self, material: str, mesh: Mesh) -> None:
        self._parts.setdefault(material, []).append(mesh)

    def merged(self) -> dict[str, Mesh]:
        """{material: (vertices, triangles)} with triangle indices offset per part."""
        out = {}
        for material, parts in self._parts.items():
            offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
            vertices = np.concatenate([v for v, _ in parts])
            triangles = np.concatenate([t + o for (_, t), o in zip(parts, offsets)])
            out[material] = (vertices, triangles)
        return out


def oriented_box(center, size, rotation: np.ndarray) -> Mesh:
    """Box of `size` (sx, sy, sz) centred at `center`, its axes turned by the 3x3
    `rotation` (columns: the box's x, y, z axes in the world frame)."""
    vertices, triangles = box((0.0, 0.0, 0.0), size)
    return vertices @ np.asarray(rotation, dtype=float).T + np.asarray(center, dtype=float), triangles


def wall_panels(starts: np.ndarray, ends: np.ndarray, z0, z1) -> Mesh:
    """Vertical rectangles from the 2-D segments starts (n, 2) -> ends (n, 2), spanning
    heights z0 to z1 (scalars or (n,) arrays), two triangles each."""
    starts, ends = np.atleast_2d(starts).astype(float), np.atleast_2d(ends).astype(float)
    n = len(starts)
    z0, z1 = np.broadcast_to(np.asarray(z0, dtype=float), (n,)), np.broadcast_to(np.asarray(z1, dtype=float), (n,))
    vertices = np.stack([np.column_stack([starts, z0]), np.column_stack([ends, z0]),
                         np.column_stack([ends, z1]), np.column_stack([starts, z1])], axis=1).reshape(-1, 3)
    base = 4 * np.arange(n)[:, None]
    triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return vertices, triangles


def quad(corners) -> Mesh:
    """One planar quadrilateral from its four corners (4, 3), in order around it."""
    return np.asarray(corners, dtype=float).reshape(4, 3), np.array([[0, 1, 2], [0, 2, 3]])


def ribbon(centre: np.ndarray, half_width: float, heights: np.ndarray) -> Mesh:
    """A strip of `half_width` metres either side of the polyline `centre` (K, 2), at
    `heights` (K,) metres (a walkway), two triangles per segment."""
    centre = np.asarray(centre, dtype=float)
    tangent = np.gradient(centre, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    k = len(centre)
    vertices = np.concatenate([np.column_stack([centre + half_width * left, heights]),
                               np.column_stack([centre - half_width * left, heights])])
    i = np.arange(k - 1)
    triangles = np.concatenate([np.stack([i, i + k, i + k + 1], 1), np.stack([i, i + k + 1, i + 1], 1)])
    return vertices, triangles
