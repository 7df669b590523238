"""Analytic terrain heights and drivable centre-line paths for the procedural worlds.

The terrain is a sum of plane waves, so its height and slope are exact at any (x, y);
the ground mesh samples it and the trajectory generator uses it to place the vehicle on
the ground. Paths are dense (x, y) polylines in the world frame, metres, starting at the
origin heading along +x.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Terrain:
    """Ground height z(x, y) = sum_k amplitude_k sin(wave_k . (x, y) + phase_k), metres.

    Attributes:
        amplitudes: (K,) metres.
        wave_vectors: (K, 2) radians per metre.
        phases: (K,) radians.
    """

    amplitudes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wave_vectors: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    phases: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude_range, wavelength_range,
               count: int) -> "Terrain":
        """`count` waves with amplitudes (m) and wavelengths (m) uniform in the ranges and
        uniformly random directions and phases."""
        amplitudes = rng.uniform(*amplitude_range, size=count)
        wavelengths = rng.uniform(*wavelength_range, size=count)
        directions = rng.uniform(0.0, 2.0 * np.pi, size=count)
        wave_vectors = (2.0 * np.pi / wavelengths)[:, None] * np.stack(
            [np.cos(directions), np.sin(directions)], axis=1)
        phases = rng.uniform(0.0, 2.0 * np.pi, size=count)
        return cls(amplitudes, wave_vectors, phases)

    @classmethod
    def combine(cls, *terrains: "Terrain") -> "Terrain":
        """The sum of several terrains."""
        return cls(np.concatenate([t.amplitudes for t in terrains]),
                   np.concatenate([t.wave_vectors for t in terrains]),
                   np.concatenate([t.phases for t in terrains]))

    def height(self, x, y) -> np.ndarray:
        """z at (x, y), metres; broadcasts over array inputs."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        z = np.zeros(np.broadcast(x, y).shape)
        for a, (kx, ky), p in zip(self.amplitudes, self.wave_vectors, self.phases):
            z = z + a * np.sin(kx * x + ky * y + p)
        return z

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) at (x, y), dimensionless."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        gx = np.zeros(np.broadcast(x, y).shape)
        gy = np.zeros_like(gx)
        for a, (kx, ky), p in zip(self.amplitudes, self.wave_vectors, self.phases):
            c = a * np.cos(kx * x + ky * y + p)
            gx, gy = gx + kx * c, gy + ky * c
        return gx, gy

    __call__ = height


def straight_path(length: float, spacing: float = 0.5) -> np.ndarray:
    """Straight centre line along +x from the origin, (K, 2)."""
    s = np.arange(0.0, length + spacing, spacing)
    return np.column_stack([s, np.zeros_like(s)])


def curvy_path(rng: np.random.Generator, length: float, max_curvature: float,
               spacing: float = 0.5) -> np.ndarray:
    """Smooth random centre line of `length` metres whose curvature (1/m) is a sum of
    three sinusoids in arc length, bounded by `max_curvature`; starts heading +x."""
    s = np.arange(0.0, length + spacing, spacing)
    wavelengths = rng.uniform(80.0, 400.0, size=3)
    weights = rng.uniform(0.3, 1.0, size=3)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=3)
    curvature = sum(w * np.sin(2.0 * np.pi * s / lam + p) for w, lam, p in zip(weights, wavelengths, phases))
    curvature *= max_curvature / weights.sum()
    curvature -= curvature[0]  # start straight
    curvature *= min(1.0, max_curvature / max(np.abs(curvature).max(), 1e-12))
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (curvature[1:] + curvature[:-1]) * spacing)])
    xy = np.zeros((len(s), 2))
    step = np.stack([np.cos(heading[:-1] + 0.5 * np.diff(heading)),
                     np.sin(heading[:-1] + 0.5 * np.diff(heading))], axis=1) * spacing
    xy[1:] = np.cumsum(step, axis=0)
    return xy


def rounded_polyline(corners: np.ndarray, radius: float, spacing: float = 0.5) -> np.ndarray:
    """Dense polyline through `corners` (P, 2) with each interior corner replaced by a
    circular arc of `radius` metres tangent to both segments; points `spacing` apart."""
    corners = np.asarray(corners, dtype=float)
    pieces = [corners[:1]]
    for k in range(1, len(corners) - 1):
        d_in = corners[k] - corners[k - 1]
        d_out = corners[k + 1] - corners[k]
        d_in, d_out = d_in / np.linalg.norm(d_in), d_out / np.linalg.norm(d_out)
        turn = np.arctan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], d_in @ d_out)
        tangent = radius * np.tan(abs(turn) / 2.0)
        start = corners[k] - d_in * tangent
        pieces.append(start[None])
        left = np.array([-d_in[1], d_in[0]]) * np.sign(turn)
        centre = start + radius * left
        angle0 = np.arctan2(*(start - centre)[::-1])
        steps = max(2, int(np.ceil(abs(turn) * radius / spacing)))
        angles = angle0 + np.sign(turn) * np.linspace(0.0, abs(turn), steps + 1)[1:]
        pieces.append(centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1))
    pieces.append(corners[-1:])
    return resample_polyline(np.concatenate(pieces), spacing)


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points along the polyline at equal arc-length `spacing`, keeping both ends."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points, s = points[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    s_new = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.column_stack([np.interp(s_new, s, points[:, 0]), np.interp(s_new, s, points[:, 1])])


def path_arc_length(path: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each path point, metres, (K,)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
