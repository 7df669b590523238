"""The ray-castable world every world builder returns (`World`), its materials'
reflectivities and the geometry helpers the builders share. The builders are in
dbicp_ros.sim.worlds, built_worlds and outdoor_worlds; frames and units as there (metres,
z up, world frame "map")."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from dbicp_ros.sim import meshes
from dbicp_ros.sim.terrain import Terrain, path_arc_length

# Diffuse reflectivity per material, in [0, 1]; scales the simulated intensity.
REFLECTIVITY = {
    "ground": 0.25, "road": 0.12, "sidewalk": 0.35, "building": 0.45, "wall": 0.40,
    "car": 0.70, "pole": 0.50, "trunk": 0.30, "canopy": 0.18, "rock": 0.35,
    "floor": 0.30, "ceiling": 0.55, "furniture": 0.40, "concrete": 0.35, "container": 0.55,
    "gravel": 0.22, "fence": 0.45, "machine": 0.60, "person": 0.30, "vegetation": 0.20,
}

# How far from the path, metres, the world is filled with geometry.
WORLD_MARGIN = 130.0


@dataclass
class World:
    """A ray-castable world.

    Attributes:
        kind: one of WORLD_KINDS.
        seed: the generator seed.
        path: (K, 2) drivable centre line in the world frame, points 0.5 m apart (0.1 m in
            the stairwell).
        terrain: ground height under the path (the vehicle drives on it).
        meshes: {material: (vertices (V,3), triangles (F,3))} in the world frame.
        lane_half_width: how far, metres, a trajectory may wander sideways off the path.
        max_curvature: largest path curvature, 1/m (for speed limits in turns).
        path_height: (K,) height of the walking surface along the path added to the
            terrain's, metres (the stairwell's flights), or None (0).
        movers: the moving objects (dbicp_ros.sim.movers.Mover), cast at each sweep's stamp.
        mover_routes: {material: [(route (P, 2), ground heights (P,))]} the movers of each
            material may take (roads' lanes, sidewalks, walkways), metres.
        clutter_free_half_width: half width, metres, of the band along the path that
            vegetation clutter keeps clear of (the campus's walkway); None: the lane half
            width plus 0.5 m.
    """

    kind: str
    seed: int
    path: np.ndarray
    terrain: Terrain
    meshes: dict[str, meshes.Mesh]
    lane_half_width: float
    max_curvature: float
    path_height: np.ndarray | None = None
    movers: tuple = ()
    mover_routes: dict = field(default_factory=dict, repr=False, compare=False)
    clutter_free_half_width: float | None = None
    _scene: object = field(default=None, repr=False, compare=False)
    _materials: tuple = field(default=(), repr=False, compare=False)

    @property
    def path_length(self) -> float:
        """Length of the drivable centre line, metres."""
        return float(path_arc_length(self.path)[-1])

    @property
    def num_triangles(self) -> int:
        """Triangles of the static meshes."""
        return int(sum(len(t) for _, t in self.meshes.values()))

    def path_elevation(self, s) -> np.ndarray:
        """Height of the walking surface above the terrain at arc lengths s (metres) along
        the path: World.path_height interpolated, 0 without one."""
        s = np.asarray(s, dtype=float)
        if self.path_height is None:
            return np.zeros(s.shape)
        return np.interp(s, path_arc_length(self.path), self.path_height)

    def cast_rays(self, rays: np.ndarray, stamp: float = 0.0) -> dict[str, np.ndarray]:
        """Cast rays (R, 6) float32 [origin, unit direction] in the world frame against the
        static meshes and the movers at their poses at `stamp` (seconds): {"t_hit" (R,)
        float32 metres (inf: no hit), "primitive_normals" (R, 3), "geometry_ids" (R,)}, the
        nearest hit of the two; a mover's geometry id follows the static ones (see
        `reflectivity`)."""
        import open3d as o3d

        hits = {key: value.numpy() for key, value in self.scene().cast_rays(o3d.core.Tensor(rays)).items()
                if key in ("t_hit", "primitive_normals", "geometry_ids")}
        if not self.movers:
            return hits
        from dbicp_ros.sim.movers import movers_meshes

        placed = movers_meshes(self.movers, stamp, np.asarray(rays[:, :3], dtype=float))
        if not placed:
            return hits
        scene = o3d.t.geometry.RaycastingScene()
        ids = []
        for material, parts in placed.items():
            offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
            vertices = np.concatenate([v for v, _ in parts]).astype(np.float32)
            triangles = np.concatenate([t + o for (_, t), o in zip(parts, offsets)]).astype(np.uint32)
            scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
            ids.append(self._mover_material_id(material))
        moving = scene.cast_rays(o3d.core.Tensor(rays))
        t_moving = moving["t_hit"].numpy()
        nearer = t_moving < hits["t_hit"]
        local_ids = moving["geometry_ids"].numpy()[nearer].astype(np.int64)
        hits["t_hit"] = np.where(nearer, t_moving, hits["t_hit"])
        hits["primitive_normals"][nearer] = moving["primitive_normals"].numpy()[nearer]
        hits["geometry_ids"][nearer] = np.asarray(ids, dtype=np.uint32)[local_ids]
        return hits

    def _mover_material_id(self, material: str) -> int:
        """Geometry id of a mover material: after the static materials, in REFLECTIVITY order."""
        self.scene()
        return len(self._materials) + list(REFLECTIVITY).index(material)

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
        materials = list(self._materials) + list(REFLECTIVITY)  # static, then movers' ids
        table = np.array([REFLECTIVITY[m] for m in materials] + [0.0])
        ids = np.asarray(geometry_ids).astype(np.int64)
        ids = np.where((ids >= 0) & (ids < len(materials)), ids, len(materials))
        return table[ids]

    def __getstate__(self):
        # The open3d scene does not pickle; worker processes rebuild it on first use.
        state = self.__dict__.copy()
        state["_scene"], state["_materials"] = None, ()
        return state


def ground_mesh(path, terrain, spacing, margin=WORLD_MARGIN) -> meshes.Mesh:
    """Terrain mesh over the path's bounding box grown by `margin` metres."""
    lo, hi = path.min(0) - margin, path.max(0) + margin
    return meshes.heightfield((lo[0], hi[0]), (lo[1], hi[1]), spacing, terrain.height)


def away_from(xy: np.ndarray, path: np.ndarray, clearance: float) -> np.ndarray:
    """The points of xy farther than `clearance` metres from every path point."""
    if len(xy) == 0:
        return xy.reshape(0, 2)
    distance, _ = cKDTree(path).query(xy)
    return xy[distance > clearance]
