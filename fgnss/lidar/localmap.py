"""A local map of the static scene (no I/O): scans placed with the drive's poses, voxelised
(one centroid per voxel), kept within a radius of the vehicle and an age, with a cap on the
voxel count, so memory stays bounded over any drive. The scans come without the movable
objects (`lidar.odometry.scan_xyz`: buses and cars, parked or not, are cut out), so a bus
never becomes a building."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from fgnss.config import MapConfig

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_BITS = 21  # per axis: +-1e6 voxels (0.2 m voxels: +-200 km around the frame's origin)
_OFF = 1 << (_BITS - 1)


def _keys(xyz: FloatArray, voxel_m: float) -> IntArray:
    ijk = np.floor(xyz / voxel_m).astype(np.int64) + _OFF
    ijk = np.clip(ijk, 0, (1 << _BITS) - 1)
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def _spherical(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    r = np.linalg.norm(p, axis=1)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0])) % 360.0
    el = np.degrees(np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)))
    return az, el, r


def _cell(az: FloatArray, el: FloatArray, daz: float, del_: float, n_az: int) -> IntArray:
    return np.floor((el + 90.0) / del_).astype(np.int64) * n_az + np.floor(az / daz).astype(
        np.int64
    )


class LocalMap:
    """Voxel centroids (m, the map frame), each with its point count, last time seen and
    whether every look at it was at the scanner's top beam (`cut`: what is above it was never
    in view, so its structure's true top is unknown)."""

    def __init__(self, cfg: MapConfig) -> None:
        self.cfg = cfg
        self.keys = np.zeros(0, dtype=np.int64)  # sorted
        self.sum_xyz = np.zeros((0, 3))
        self.count = np.zeros(0, dtype=np.int64)
        self.t_last_s = np.zeros(0)
        self.cut = np.zeros(0, dtype=bool)

    def __len__(self) -> int:
        return int(self.keys.size)

    @property
    def points(self) -> FloatArray:
        """The voxel centroids (N, 3)."""
        return np.asarray(self.sum_xyz / self.count[:, None], dtype=np.float64)

    def insert(
        self,
        xyz_map: FloatArray,
        t_s: float,
        centre_map: FloatArray,
        cut: npt.NDArray[np.bool_] | None = None,
    ) -> None:
        """Add a scan's points (already in the map frame) seen at `t_s` (`cut`: per point,
        seen at the scanner's top beam), then drop voxels farther than `map.radius_m` from
        `centre_map`, older than `map.max_age_s`, and the oldest beyond `map.max_voxels`."""
        if xyz_map.size:
            k = _keys(xyz_map, self.cfg.voxel_m)
            uk, inv = np.unique(k, return_inverse=True)
            sums = np.stack([np.bincount(inv, xyz_map[:, a], uk.size) for a in range(3)], 1)
            cnt = np.bincount(inv, minlength=uk.size).astype(np.int64)
            n_cut = np.zeros(uk.size) if cut is None else np.bincount(inv, cut, uk.size)
            v_cut = n_cut >= cnt  # every point of this look at the voxel was cut
            pos = np.searchsorted(self.keys, uk)
            found = pos < self.keys.size
            found[found] = self.keys[pos[found]] == uk[found]
            self.sum_xyz[pos[found]] += sums[found]
            self.count[pos[found]] += cnt[found]
            self.t_last_s[pos[found]] = t_s
            self.cut[pos[found]] &= v_cut[found]
            new = ~found
            self.keys = np.concatenate([self.keys, uk[new]])
            self.sum_xyz = np.concatenate([self.sum_xyz, sums[new]])
            self.count = np.concatenate([self.count, cnt[new]])
            self.t_last_s = np.concatenate([self.t_last_s, np.full(int(new.sum()), t_s)])
            self.cut = np.concatenate([self.cut, v_cut[new]])
            order = np.argsort(self.keys, kind="stable")
            self._keep(order)
        self._prune(t_s, centre_map)

    def carve(
        self, sensor_map: FloatArray, r_map_sensor: FloatArray, scan_sensor: FloatArray
    ) -> int:
        """Free-space carving: drop the voxels a beam of this scan (points in the sensor
        frame, the sensor at `sensor_map` with axes `r_map_sensor`) passed through — those
        that lie in a range-image cell (`map.carve_az_deg` x `map.carve_el_deg`) in front of
        the cell's nearest return by more than `map.carve_margin_m`. What was a passing bus
        goes once a later scan sees past where it was. Returns how many were dropped."""
        c = self.cfg
        if not self.keys.size or not scan_sensor.size or c.carve_margin_m <= 0:
            return 0
        az_s, el_s, r_s = _spherical(scan_sensor)
        n_az = int(np.ceil(360.0 / c.carve_az_deg))
        cell_s = _cell(az_s, el_s, c.carve_az_deg, c.carve_el_deg, n_az)
        order = np.argsort(cell_s, kind="stable")
        cells, first = np.unique(cell_s[order], return_index=True)
        nearest = np.minimum.reduceat(r_s[order], first)
        p = (self.points - sensor_map) @ r_map_sensor  # the map in the sensor frame
        az_m, el_m, r_m = _spherical(p)
        cell_m = _cell(az_m, el_m, c.carve_az_deg, c.carve_el_deg, n_az)
        pos = np.searchsorted(cells, cell_m)
        hit = pos < cells.size
        hit[hit] = cells[pos[hit]] == cell_m[hit]
        free = np.zeros(self.keys.size, dtype=bool)
        free[hit] = r_m[hit] < nearest[pos[hit]] - c.carve_margin_m
        if np.any(free):
            self._keep(np.flatnonzero(~free))
        return int(free.sum())

    def _keep(self, idx: npt.NDArray[np.intp]) -> None:
        self.keys, self.sum_xyz = self.keys[idx], self.sum_xyz[idx]
        self.count, self.t_last_s = self.count[idx], self.t_last_s[idx]
        self.cut = self.cut[idx]

    def _prune(self, t_s: float, centre_map: FloatArray) -> None:
        c = self.cfg
        if not self.keys.size:
            return
        d = np.linalg.norm(self.points[:, :2] - centre_map[None, :2], axis=1)
        keep = (d <= c.radius_m) & (t_s - self.t_last_s <= c.max_age_s)
        idx = np.flatnonzero(keep)
        if idx.size > c.max_voxels:  # the most recently seen
            idx = np.sort(idx[np.argsort(-self.t_last_s[idx], kind="stable")[: c.max_voxels]])
        if idx.size < self.keys.size:
            self._keep(idx)

    def nbytes(self) -> int:
        return int(
            self.keys.nbytes
            + self.sum_xyz.nbytes
            + self.count.nbytes
            + self.t_last_s.nbytes
            + self.cut.nbytes
        )
