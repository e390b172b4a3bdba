"""Ray casting against the scene's boxes with open3d's RaycastingScene (Embree)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import open3d as o3d

from fgnss.sim.scene import Box

FloatArray = npt.NDArray[np.float64]
NO_HIT = np.iinfo(np.uint32).max

# unit cube corners and triangles (outward winding)
_CUBE_V = np.array(
    [
        [-0.5, -0.5, 0],
        [0.5, -0.5, 0],
        [0.5, 0.5, 0],
        [-0.5, 0.5, 0],
        [-0.5, -0.5, 1],
        [0.5, -0.5, 1],
        [0.5, 0.5, 1],
        [-0.5, 0.5, 1],
    ],
    dtype=np.float64,
)
_CUBE_T = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ],
    dtype=np.uint32,
)


def box_vertices(b: Box) -> FloatArray:
    c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
    v = _CUBE_V * [b.length_m, b.width_m, b.height_m]
    x = b.x_m + c * v[:, 0] - s * v[:, 1]
    y = b.y_m + s * v[:, 0] + c * v[:, 1]
    return np.column_stack([x, y, b.base_z_m + v[:, 2]])


@dataclass
class Hits:
    t_m: FloatArray  # distance along the (unit) ray, inf when nothing is hit
    box_index: npt.NDArray[np.int64]  # index into the box list, -1 when nothing is hit
    normal: FloatArray


class BoxScene:
    """One raycasting scene over a list of boxes (+ optionally a ground plane z = slope * x)."""

    def __init__(self, boxes: list[Box], ground: tuple[float, float] | None = None) -> None:
        """`ground` = (slope, half_extent_m): a ground plane of that size around the origin."""
        self.boxes = boxes
        self.scene = o3d.t.geometry.RaycastingScene()
        self._geom_to_box: dict[int, int] = {}
        if boxes:
            verts = np.concatenate([box_vertices(b) for b in boxes])
            tris = np.concatenate([_CUBE_T + 8 * i for i in range(len(boxes))])
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(  # type: ignore[call-overload]
                verts.astype(np.float32)
            )
            mesh.triangle.indices = o3d.core.Tensor(  # type: ignore[call-overload]
                tris
            )
            gid = self.scene.add_triangles(mesh)
            self._boxes_gid = gid
        self._ground_gid = -1
        if ground is not None:
            slope, ext = ground
            gv = np.array(
                [
                    [-ext, -ext, -slope * ext],
                    [ext, -ext, slope * ext],
                    [ext, ext, slope * ext],
                    [-ext, ext, -slope * ext],
                ]
            )
            gm = o3d.t.geometry.TriangleMesh()
            gm.vertex.positions = o3d.core.Tensor(  # type: ignore[call-overload]
                gv.astype(np.float32)
            )
            gm.triangle.indices = o3d.core.Tensor(  # type: ignore[call-overload]
                np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
            )
            self._ground_gid = self.scene.add_triangles(gm)

    def cast(self, origins: FloatArray, dirs: FloatArray, ground_index: int = -2) -> Hits:
        """Cast rays (unit `dirs`); box_index = `ground_index` for ground hits."""
        o = np.broadcast_to(origins, dirs.shape)
        rays = np.concatenate([o, dirs], axis=1).astype(np.float32)
        r = self.scene.cast_rays(
            o3d.core.Tensor(  # type: ignore[call-overload]
                rays
            )
        )
        t = r["t_hit"].numpy().astype(np.float64)
        gid = r["geometry_ids"].numpy()
        prim = r["primitive_ids"].numpy().astype(np.int64)
        idx = np.where(gid == NO_HIT, -1, prim // 12)
        if self._ground_gid >= 0:
            idx = np.where(gid == self._ground_gid, ground_index, idx)
        return Hits(t, idx, r["primitive_normals"].numpy().astype(np.float64))

    def occluded(
        self, origins: FloatArray, dirs: FloatArray, t_max: FloatArray | float
    ) -> npt.NDArray[np.bool_]:
        """True where a ray hits anything closer than t_max."""
        h = self.cast(origins, dirs)
        return np.asarray(h.t_m < t_max)
