"""Procedural worlds inside buildings: "indoor", "stairwell" and "garage" (built by
dbicp_ros.sim.worlds.make_world, returned as dbicp_ros.sim.world.World).

World frame "map": metres, z up, the path starts at the origin heading +x.

- "indoor": one storey of offices: corridors along a grid path with 90-degree turns, rooms
  with doorways, tables and cabinets, a floor and a ceiling;
- "stairwell": a switch-back staircase in a closed shaft; the path climbs
  (`World.path_height`);
- "garage": one parking level: drive aisles, bays with parked cars, pillars, beams and a
  ramp to the level above.
Their dimensions are in docs/architecture.md.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dbicp_ros.sim import meshes
from dbicp_ros.sim.terrain import Terrain, path_arc_length, resample_polyline, rounded_polyline
from dbicp_ros.sim.world import World

_RASTER = 0.1  # metres, floor-plan raster of the indoor world


def grid_walk(rng: np.random.Generator, pitch: np.ndarray, length: float, max_run: int = 3) -> np.ndarray:
    """Corners (P, 2) of a walk on a grid of `pitch` (2,) metres from the origin heading +x:
    straight runs of 1 to max_run cells, then a left or right turn, avoiding grid nodes it
    visited where it can, until `length` metres are covered."""
    position = np.zeros(2, dtype=int)
    heading = np.array([1, 0])
    corners, visited, travelled = [position.copy()], {(0, 0)}, 0.0
    while travelled < length:
        for attempt in range(8):
            run = int(rng.integers(1, max_run + 1))
            if attempt % 2:  # the other turn (never back along the last run)
                heading = -heading
            cells = [tuple(position + heading * k) for k in range(1, run + 1)]
            if not visited.intersection(cells):
                break
        visited.update(cells)
        position = position + heading * run
        corners.append(position.copy())
        travelled += float(np.abs(heading * run * pitch).sum())
        heading = np.array([-heading[1], heading[0]]) * (1 if rng.random() < 0.5 else -1)
    return np.array(corners, dtype=float) * pitch


# -- indoor --------------------------------------------------------------------------------

class _FloorPlan:
    """A boolean raster of free floor (True) over a rectangle, cells _RASTER metres."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.lo = np.floor(lo / _RASTER) * _RASTER
        shape = np.ceil((hi - self.lo) / _RASTER).astype(int) + 1
        self.free = np.zeros(tuple(shape), dtype=bool)

    def paint(self, x0, y0, x1, y1, free: bool = True) -> None:
        i0, j0 = np.round((np.array([x0, y0]) - self.lo) / _RASTER).astype(int)
        i1, j1 = np.round((np.array([x1, y1]) - self.lo) / _RASTER).astype(int)
        self.free[max(i0, 1):max(i1, 1), max(j0, 1):max(j1, 1)] = free
        self.free[[0, -1], :] = False
        self.free[:, [0, -1]] = False

    def walls(self, height: float) -> meshes.Mesh:
        """Vertical panels on every boundary between free and solid cells, from the floor to
        `height`, consecutive cell faces merged."""
        starts, ends = [], []
        for transpose in (False, True):
            free = self.free.T if transpose else self.free
            faces = free[1:, :] != free[:-1, :]
            for i in np.flatnonzero(faces.any(axis=1)):
                row = np.concatenate([[0], faces[i].astype(np.int8), [0]])
                change = np.flatnonzero(np.diff(row))
                j0, j1 = change[0::2], change[1::2]
                a = np.full(len(j0), (i + 1) * _RASTER)
                first, second = (1, 0) if transpose else (0, 1)
                s = np.zeros((len(j0), 2))
                e = np.zeros((len(j0), 2))
                s[:, first], e[:, first] = a, a
                s[:, second], e[:, second] = j0 * _RASTER, j1 * _RASTER
                starts.append(s + self.lo)
                ends.append(e + self.lo)
        return meshes.wall_panels(np.concatenate(starts), np.concatenate(ends), 0.0, height)


def indoor(rng: np.random.Generator, seed: int, length: float) -> World:
    pitch = rng.uniform(8.0, 12.0, size=2)
    half = rng.uniform(0.8, 1.3)  # corridor half width
    wall = 0.2
    height = rng.uniform(2.6, 3.2)
    corners = grid_walk(rng, pitch, length + 2.0 * pitch.max())
    path = rounded_polyline(corners, 1.0)
    lo, hi = corners.min(0) - pitch - 2.0, corners.max(0) + pitch + 2.0
    plan = _FloorPlan(lo, hi)
    collector = meshes.MeshCollector()
    edges = set()
    for a, b in zip(corners[:-1], corners[1:]):
        na, nb = np.round(a / pitch).astype(int), np.round(b / pitch).astype(int)
        step = np.sign(nb - na)
        for k in range(int(np.abs(nb - na).sum())):
            edges.add(frozenset({tuple(na + k * step), tuple(na + (k + 1) * step)}))
        low, high = np.minimum(a, b) - half, np.maximum(a, b) + half
        plan.paint(low[0], low[1], high[0], high[1])
    doors, furniture = [], []
    blocks = {(i + di, j + dj) for edge in edges for (i, j) in edge for di in (-1, 0) for dj in (-1, 0)}
    for i, j in sorted(blocks):
        sides = {"bottom": frozenset({(i, j), (i + 1, j)}) in edges,
                 "top": frozenset({(i, j + 1), (i + 1, j + 1)}) in edges,
                 "left": frozenset({(i, j), (i, j + 1)}) in edges,
                 "right": frozenset({(i + 1, j), (i + 1, j + 1)}) in edges}
        if not any(sides.values()):
            continue
        x0, y0 = i * pitch[0], j * pitch[1]
        hall = rng.random() < 1.0 / 7.0
        shrink = {side: (half if hall else half + wall) if corridor else wall / 2 for side, corridor in sides.items()}
        bx0, bx1 = x0 + shrink["left"], x0 + pitch[0] - shrink["right"]
        by0, by1 = y0 + shrink["bottom"], y0 + pitch[1] - shrink["top"]
        xs = [bx0, bx1] if bx1 - bx0 < 7.0 or rng.random() < 0.4 else [bx0, rng.uniform(bx0 + 3.0, bx1 - 3.0), bx1]
        ys = [by0, by1] if by1 - by0 < 7.0 or rng.random() < 0.4 else [by0, rng.uniform(by0 + 3.0, by1 - 3.0), by1]
        if hall:
            xs, ys = [bx0, bx1], [by0, by1]
        for a in range(len(xs) - 1):
            for b in range(len(ys) - 1):
                rx0, rx1 = xs[a] + (wall / 2 if a > 0 else 0.0), xs[a + 1] - (wall / 2 if a < len(xs) - 2 else 0.0)
                ry0, ry1 = ys[b] + (wall / 2 if b > 0 else 0.0), ys[b + 1] - (wall / 2 if b < len(ys) - 2 else 0.0)
                plan.paint(rx0, ry0, rx1, ry1)
                if not hall:
                    room_doors = _room_doors(rng, (rx0, ry0, rx1, ry1), sides, a, b, len(xs) - 1, len(ys) - 1,
                                             shrink, wall)
                    doors.extend(room_doors)
                    furniture.extend(_room_furniture(rng, (rx0, ry0, rx1, ry1), room_doors))
    for x0, y0, x1, y1 in doors:
        plan.paint(x0, y0, x1, y1)
        collector.add("wall", meshes.box(((x0 + x1) / 2, (y0 + y1) / 2, (2.05 + height) / 2),
                                         (x1 - x0, y1 - y0, height - 2.05)))
    for mesh in furniture:
        collector.add("furniture", mesh)
    collector.add("wall", plan.walls(height))
    collector.add("floor", meshes.quad([[lo[0], lo[1], 0.0], [hi[0], lo[1], 0.0],
                                        [hi[0], hi[1], 0.0], [lo[0], hi[1], 0.0]]))
    collector.add("ceiling", meshes.quad([[lo[0], lo[1], height], [hi[0], lo[1], height], [hi[0], hi[1], height],
                                          [lo[0], hi[1], height]]))
    return World("indoor", seed, path, Terrain(), collector.merged(), lane_half_width=0.2,
                 max_curvature=1.0)


def _room_doors(rng, room, sides, a, b, na, nb, shrink, wall) -> list[tuple[float, float, float, float]]:
    """Doorway rectangles (x0, y0, x1, y1) through the walls of one room: to each corridor
    it touches (at least one), and to the next room of its block."""
    x0, y0, x1, y1 = room
    doors = []
    touching = [side for side, on in (("left", a == 0), ("right", a == na - 1),
                                      ("bottom", b == 0), ("top", b == nb - 1))
                if on and sides[side]]
    chosen = [side for side in touching if rng.random() < 0.6] or touching[:1]
    for side in chosen:
        width = rng.uniform(0.9, 1.2)
        depth = wall + 0.05  # through the wall into the corridor
        if side in ("left", "right"):
            v = rng.uniform(y0 + 0.3, max(y0 + 0.3, y1 - 0.3 - width))
            x = x0 - depth if side == "left" else x1
            doors.append((x, v, x + depth, v + width))
        else:
            u = rng.uniform(x0 + 0.3, max(x0 + 0.3, x1 - 0.3 - width))
            y = y0 - depth if side == "bottom" else y1
            doors.append((u, y, u + width, y + depth))
    if a < na - 1 and rng.random() < 0.5:  # to the room on the right
        v = rng.uniform(y0 + 0.3, max(y0 + 0.3, y1 - 1.3))
        doors.append((x1 - 0.05, v, x1 + wall + 0.05, v + 1.0))
    if b < nb - 1 and rng.random() < 0.5:  # to the room above
        u = rng.uniform(x0 + 0.3, max(x0 + 0.3, x1 - 1.3))
        doors.append((u, y1 - 0.05, u + 1.0, y1 + wall + 0.05))
    return doors


def _room_furniture(rng, room, doors) -> list[meshes.Mesh]:
    """1-4 tables, desks and cabinets inside a room, clear of its doorways."""
    x0, y0, x1, y1 = room
    door_centres = np.array([[(d[0] + d[2]) / 2, (d[1] + d[3]) / 2] for d in doors]).reshape(-1, 2)
    out = []
    for _ in range(int(rng.integers(1, 5))):
        if rng.random() < 0.5:  # table or desk
            size = (rng.uniform(1.2, 1.8), rng.uniform(0.7, 0.9), rng.uniform(0.72, 0.76))
        else:  # cabinet or shelf
            size = (rng.uniform(0.8, 2.0), rng.uniform(0.4, 0.6), rng.uniform(1.0, 2.0))
        yaw = rng.choice([0.0, np.pi / 2])
        extent = np.abs([[np.cos(yaw), np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]) @ np.array(size[:2]) / 2
        if x1 - x0 < 2 * extent[0] + 0.4 or y1 - y0 < 2 * extent[1] + 0.4:
            continue
        centre = rng.uniform([x0 + extent[0] + 0.1, y0 + extent[1] + 0.1], [x1 - extent[0] - 0.1, y1 - extent[1] - 0.1])
        if len(door_centres) and np.min(np.linalg.norm(door_centres - centre, axis=1)) < 1.0 + extent.max():
            continue
        out.append(meshes.box((*centre, size[2] / 2), size, yaw))
    return out


# -- stairwell -----------------------------------------------------------------------------

def stairwell(rng: np.random.Generator, seed: int, length: float) -> World:
    flight_width = rng.uniform(1.0, 1.4)
    well = rng.uniform(0.1, 0.6)
    landing = rng.uniform(1.3, 1.8)
    rise, tread = rng.uniform(0.16, 0.18), rng.uniform(0.26, 0.30)
    steps = int(rng.integers(8, 12))
    run, climb = steps * tread, steps * rise
    y_back = flight_width + well  # centre line of the flights going -x
    radius = y_back / 2.0
    reach = 0.3  # how far onto a landing the path goes before its half turn
    landing = max(landing, reach + radius + 0.5)  # room for the half turn
    x_start = 0.8  # first step, from the path's start at the origin on the ground landing
    x_end = x_start + run
    pieces, heights = [], []
    flight, travelled = 0, 0.0
    while travelled < length + 5.0:
        forward = flight % 2 == 0
        y = 0.0 if forward else y_back
        z0 = flight * climb
        # up the flight (from the landing it stands on) ...
        xs = (np.array([x_start - (0.8 if flight == 0 else reach), x_start, x_end, x_end + reach]) if forward
              else np.array([x_end + reach, x_end, x_start, x_start - reach]))
        zs = np.array([z0, z0, z0 + climb, z0 + climb])
        pieces.append(np.column_stack([xs, np.full(4, y)]))
        heights.append(zs)
        # ... and the half turn on the landing at its top.
        angles = np.linspace(-np.pi / 2, np.pi / 2, 25)[1:-1] + (0.0 if forward else np.pi)  # turning left
        centre = np.array([x_end + reach if forward else x_start - reach, radius])
        arc = centre + radius * np.column_stack([np.cos(angles), np.sin(angles)])
        pieces.append(arc)
        heights.append(np.full(len(arc), z0 + climb))
        travelled += run + 2 * reach + np.pi * radius
        flight += 1
    points, z = np.concatenate(pieces), np.concatenate(heights)
    s = path_arc_length(points)
    path = resample_polyline(points, 0.1)
    path_height = np.interp(path_arc_length(path), s, z)
    top = flight * climb

    collector = meshes.MeshCollector()
    x_lo, x_hi = x_start - landing, x_end + landing
    y_lo, y_hi = -flight_width / 2, y_back + flight_width / 2
    corners = np.array([[x_lo, y_lo], [x_hi, y_lo], [x_hi, y_hi], [x_lo, y_hi], [x_lo, y_lo]])
    collector.add("wall", meshes.wall_panels(corners[:-1], corners[1:], -0.5, top + 3.0))
    collector.add("floor", meshes.quad([[x_lo, y_lo, 0.0], [x_hi, y_lo, 0.0], [x_hi, y_hi, 0.0], [x_lo, y_hi, 0.0]]))
    collector.add("ceiling", meshes.quad([[x_lo, y_lo, top + 3.0], [x_hi, y_lo, top + 3.0], [x_hi, y_hi, top + 3.0],
                                          [x_lo, y_hi, top + 3.0]]))
    for k in range(flight):
        forward = k % 2 == 0
        y = 0.0 if forward else y_back
        z0 = k * climb
        for i in range(steps):
            x = x_start + (i + 0.5) * tread if forward else x_end - (i + 0.5) * tread
            top_z = z0 + (i + 1) * rise
            collector.add("concrete", meshes.box((x, y, top_z - (rise + 0.2) / 2), (tread, flight_width, rise + 0.2)))
        # the balustrade on the well side, 0.9 m above the flight's pitch line
        edge = flight_width / 2 if forward else y_back - flight_width / 2
        xa, xb = (x_start, x_end) if forward else (x_end, x_start)
        collector.add("wall", meshes.quad([[xa, edge, z0 - 0.2], [xb, edge, z0 + climb - 0.2],
                                           [xb, edge, z0 + climb + 0.9], [xa, edge, z0 + 0.9]]))
        # the landing at the flight's top (the far end for flights going +x)
        lx0, lx1 = (x_end, x_hi) if forward else (x_lo, x_start)
        collector.add("concrete", meshes.box(((lx0 + lx1) / 2, (y_lo + y_hi) / 2, z0 + climb - 0.1),
                                             (lx1 - lx0, y_hi - y_lo, 0.2)))
    return World("stairwell", seed, path, Terrain(), collector.merged(), lane_half_width=0.1,
                 max_curvature=1.0 / radius, path_height=path_height)


# -- garage --------------------------------------------------------------------------------

def garage(rng: np.random.Generator, seed: int, length: float) -> World:
    aisle = rng.uniform(6.0, 7.5)
    bay_depth, bay_width = rng.uniform(4.8, 5.5), rng.uniform(2.4, 2.7)
    pillar = rng.uniform(0.5, 0.8)
    bays_per_row = 3 * int(rng.integers(4, 9))
    height = rng.uniform(2.3, 2.7)
    pitch = np.array([bays_per_row * bay_width + aisle, aisle + 2.0 * bay_depth])
    corners = grid_walk(rng, pitch, length + 2.0 * pitch.max())
    path = rounded_polyline(corners, 4.0)
    lo = corners.min(0) - np.array([aisle, pitch[1] / 2]) - 1.0
    hi = corners.max(0) + np.array([aisle, pitch[1] / 2]) + 1.0
    collector = meshes.MeshCollector()
    # The ramp: beside an aisle the path drives along +x, in the bay row on its left.
    runs = [(a, b) for a, b in zip(corners[:-1], corners[1:]) if b[0] - a[0] > bays_per_row * bay_width * 0.9]
    ramp = None
    if runs:
        a, b = runs[int(rng.integers(len(runs)))]
        ramp_length = min(16.0, b[0] - a[0] - aisle)
        rx0 = a[0] + aisle / 2 + rng.uniform(0.0, max(0.0, b[0] - a[0] - aisle - ramp_length))
        ramp = (rx0, a[1] + aisle / 2 + 0.5, rx0 + ramp_length, a[1] + aisle / 2 + bay_depth - 0.3)
        x0, y0, x1, y1 = ramp
        vertices = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y0, height],
                             [x0, y1, 0.0], [x1, y1, 0.0], [x1, y1, height]])
        triangles = np.array([[0, 1, 2], [3, 5, 4], [0, 2, 5], [0, 5, 3], [1, 4, 5], [1, 5, 2], [0, 3, 4], [0, 4, 1]])
        collector.add("concrete", (vertices, triangles))
    tree = cKDTree(path)

    def clear(x, y, radius):
        inside_ramp = ramp is not None and ramp[0] - 1.0 < x < ramp[2] + 1.0 and ramp[1] - 1.0 < y < ramp[3] + 1.0
        return not inside_ramp and tree.query([x, y])[0] > radius + 2.0

    rows = np.arange(np.floor(lo[1] / pitch[1]), np.ceil(hi[1] / pitch[1]) + 1) * pitch[1]
    columns = np.arange(np.floor(lo[0] / pitch[0]), np.ceil(hi[0] / pitch[0]) + 1) * pitch[0]
    pillars_x = []
    for cx in columns:
        for k in range(bays_per_row):
            bx = cx + aisle / 2 + (k + 0.5) * bay_width
            if k % 3 == 0:
                pillars_x.append(cx + aisle / 2 + k * bay_width)
            for ry in rows:
                for side in (1.0, -1.0):
                    by = ry + side * (aisle / 2 + bay_depth / 2)
                    if not (lo[0] < bx < hi[0] and lo[1] < by < hi[1]) or rng.random() > 0.7:
                        continue
                    if not clear(bx, by, 2.5):
                        continue
                    car_length = rng.uniform(4.2, 4.9)
                    yaw = np.pi / 2 + rng.normal(0.0, 0.05)
                    centre = np.array([bx + rng.normal(0.0, 0.1), by + rng.normal(0.0, 0.2)])
                    collector.add("car", meshes.box((*centre, 0.6), (car_length, rng.uniform(1.75, 1.9), 0.75), yaw))
                    collector.add("car", meshes.box((*centre, 1.2), (0.55 * car_length, 1.6, 0.5), yaw))
        pillars_x.append(cx + aisle / 2 + bays_per_row * bay_width)
    beam_depth = 0.35 if height >= 2.5 else 0.25
    for px in pillars_x:
        if lo[0] < px < hi[0]:
            collector.add("concrete", meshes.box((px, (lo[1] + hi[1]) / 2, height - beam_depth / 2),
                                                 (0.4, hi[1] - lo[1], beam_depth)))
        for ry in rows:
            py = ry + pitch[1] / 2
            if lo[0] < px < hi[0] and lo[1] < py < hi[1] and clear(px, py, pillar):
                collector.add("concrete", meshes.box((px, py, height / 2), (pillar, pillar, height)))
    outline = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [lo[0], lo[1]]])
    collector.add("wall", meshes.wall_panels(outline[:-1], outline[1:], 0.0, height))
    collector.add("floor", meshes.quad([[lo[0], lo[1], 0.0], [hi[0], lo[1], 0.0],
                                        [hi[0], hi[1], 0.0], [lo[0], hi[1], 0.0]]))
    hole = ramp if ramp is not None else (hi[0], hi[1], hi[0], hi[1])
    for x0, y0, x1, y1 in ((lo[0], lo[1], hole[0], hi[1]), (hole[2], lo[1], hi[0], hi[1]),
                           (hole[0], lo[1], hole[2], hole[1]), (hole[0], hole[3], hole[2], hi[1])):
        if x1 > x0 and y1 > y0:
            collector.add("ceiling", meshes.quad([[x0, y0, height], [x1, y0, height],
                                                  [x1, y1, height], [x0, y1, height]]))
    return World("garage", seed, path, Terrain(), collector.merged(), lane_half_width=0.6,
                 max_curvature=1.0 / 4.0)
