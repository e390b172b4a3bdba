"""The map the gate sees (no I/O): per paired scan, the scan registered against the last ones
(KISS-ICP, `fgnss.lidar.odometry`, seeded by the previous epoch's Doppler velocity and the INS
attitude change), carved and inserted into the local map (`fgnss.lidar.localmap`, in the
odometry frame) without movable objects and tracked vehicles, and the map read back in the
current LiDAR frame. Causal, so batch and live build the same map from the same scans.

Relative placement is all the gate needs: the map is seen from the current scan's pose in
the odometry chain, then rotated to ENU at the antenna with the scan's INS attitude like the
vehicles are. A registration that fails its quality test is replaced by its seed (the chain
goes on); the epochs it affects are still gated, their map is as good as the seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.frames import rot_rpy
from fgnss.lidar.detect import Obstacle, in_oriented_box
from fgnss.lidar.localmap import LocalMap
from fgnss.lidar.odometry import (
    ScanOdometry,
    ScanResult,
    body_T_lidar,
    cloud_xyz,
    pose_matrix,
    scan_xyz,
)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def seed_motion(
    r_nav_body_prev: FloatArray,
    r_nav_body: FloatArray,
    v_enu_mps: FloatArray,
    dt_s: float,
    btl: FloatArray,
) -> FloatArray:
    """The LiDAR-frame motion (4x4, last <- this) the INS attitude change and an ENU velocity
    predict over `dt_s`: body motion R_prev^T [R_cur, v dt] seen through the extrinsics."""
    r0 = r_nav_body_prev
    body_rel = pose_matrix(r0.T @ r_nav_body, r0.T @ (v_enu_mps * dt_s))
    return np.asarray(np.linalg.inv(btl) @ body_rel @ btl)


def in_vehicles(xyz: FloatArray, vehicles: list[Obstacle], grow_m: float) -> BoolArray:
    """Points (LiDAR frame) inside any vehicle box (grown by `grow_m`)."""
    inside = np.zeros(len(xyz), dtype=bool)
    for o in vehicles:
        half = (o.length_m / 2 + grow_m, o.width_m / 2 + grow_m)
        zr = (o.center_m[2] - o.height_m / 2 - grow_m, o.center_m[2] + o.height_m / 2 + grow_m)
        inside |= in_oriented_box(xyz, (o.center_m[0], o.center_m[1]), o.yaw_rad, half, zr)
    return inside


def facade_above(o: Obstacle, map_lidar: FloatArray, min_share: float = 0.5) -> bool:
    """Is this "vehicle" a facade's foot? The static map (earlier scans, seen from farther
    away, so higher) has structure right above its box (from its top + 0.3 m to + 15 m,
    footprint grown by 0.3 m) along at least `min_share` of its length (1 m bins). A real
    vehicle has sky above it; a facade whose visible top the top beam cut goes on up."""
    if not map_lidar.size:
        return False
    top = o.center_m[2] + o.height_m / 2
    half = (o.length_m / 2 + 0.3, o.width_m / 2 + 0.3)
    inside = in_oriented_box(
        map_lidar, (o.center_m[0], o.center_m[1]), o.yaw_rad, half, (top + 0.3, top + 15.0)
    )
    if not np.any(inside):
        return False
    p = map_lidar[inside]
    c, s = np.cos(o.yaw_rad), np.sin(o.yaw_rad)
    u = c * (p[:, 0] - o.center_m[0]) + s * (p[:, 1] - o.center_m[1]) + o.length_m / 2
    n_bins = max(int(np.ceil(o.length_m)), 1)
    occupied = np.unique(np.clip(np.floor(u).astype(int), 0, n_bins - 1)).size
    return occupied >= min_share * n_bins


def facade_in_line(
    o: Obstacle, map_lidar: FloatArray, reach_m: float = 8.0, min_share: float = 0.5
) -> bool:
    """Is this "vehicle" a stretch of the building line? The static map runs on past an end
    of its box in line with its face towards the sensor (within 0.5 m, 1-3 m above its base:
    above railings and bollards, over `min_share` of the `reach_m` beyond the end, 1 m bins)
    and holds nothing behind that face (1-40 m farther from the sensor, along the box and
    that reach): a facade's foot, its box completed into the building. A bus in a lane has a
    facade behind it, so ghosts of a queue in line with it (the map keeps long clusters)
    leave it a bus."""
    if not map_lidar.size:
        return False
    c, s = np.cos(o.yaw_rad), np.sin(o.yaw_rad)
    dx, dy = map_lidar[:, 0] - o.center_m[0], map_lidar[:, 1] - o.center_m[1]
    u, v = c * dx + s * dy, -s * dx + c * dy
    away = -1.0 if s * o.center_m[0] - c * o.center_m[1] > 0 else 1.0  # sign of v off the sensor
    depth = away * v + o.width_m / 2  # from the face towards the sensor, positive away from it
    half = o.length_m / 2
    beyond = np.abs(u) - half
    if np.count_nonzero((depth > 1.0) & (depth <= 40.0) & (beyond <= reach_m)) >= 5:
        return False  # something static behind it: a vehicle in front of a facade
    z = map_lidar[:, 2] - o.base_z_m
    line = (np.abs(depth) <= 0.5) & (z >= 1.0) & (z <= 3.0) & (beyond >= 0.5) & (beyond <= reach_m)
    n_bins = int(np.ceil(reach_m))
    for side in (-1.0, 1.0):
        b = beyond[line & (np.sign(u) == side)]
        if np.unique(np.floor(b).astype(int)).size >= min_share * n_bins:
            return True
    return False


def at_top_beam(xyz_lidar_m: FloatArray, cfg: Config) -> BoolArray:
    """The points (LiDAR frame) at the scanner's top beam (`lidar.top_beam_deg` less
    `gating.top_beam_tol_deg`): where a surface goes on above what the scan saw."""
    xyz = np.asarray(xyz_lidar_m)
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    return np.asarray(el >= cfg.lidar.top_beam_deg - cfg.gating.top_beam_tol_deg)


@dataclass
class MapView:
    """The map at one epoch in the current LiDAR frame (m), with the voxels' cut flags."""

    points_lidar: FloatArray
    cut: BoolArray
    registration: str  # the scan's odometry status (ok, first_scan, poor_fit, ...)


class MapStage:
    """The causal map of one drive (or live stream), one paired scan at a time."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        ex = cfg.extrinsics
        self.btl = body_T_lidar(ex.lidar_xyz_m, ex.lidar_rpy_deg)
        self.odo = ScanOdometry(cfg.odometry, self.btl)
        self.map = LocalMap(cfg.map)
        self.static_xyz = np.zeros((0, 3))  # the last scan's points without movable objects
        self.prev: tuple[int, FloatArray] | None = None  # (t_ns, body -> nav) of the last scan
        self.scan: ScanResult | None = None
        self.t0_ns: int | None = None

    def register(
        self, points: npt.NDArray[Any], t_ns: int, rpy_rad: tuple[float, float, float],
        v_enu_mps: FloatArray | None,
    ) -> ScanResult:  # fmt: skip
        """Register a scan; `v_enu_mps`: the ENU velocity (m/s) that predicts the motion
        since the last scan (None: KISS-ICP's constant-velocity model)."""
        roll, pitch, yaw = rpy_rad
        if np.isfinite(yaw):
            r_nav_body = np.asarray(rot_rpy(np.nan_to_num(roll), np.nan_to_num(pitch), yaw))
        else:  # no attitude here: predict no turn (the registration finds it)
            r_nav_body = np.eye(3) if self.prev is None else self.prev[1]
        seed = None
        if self.prev is not None and v_enu_mps is not None and np.all(np.isfinite(v_enu_mps)):
            seed = seed_motion(self.prev[1], r_nav_body, v_enu_mps, (t_ns - self.prev[0]) * 1e-9,
                               self.btl)  # fmt: skip
        sp = scan_xyz(points, self.cfg.odometry, self.cfg.lidar)
        self.static_xyz = sp.xyz
        self.scan = self.odo.step(sp.xyz, t_ns, sp.times, seed, sp.ground)
        self.prev = (t_ns, r_nav_body)
        if self.t0_ns is None:
            self.t0_ns = t_ns
        return self.scan

    def view(self) -> FloatArray:
        """The map's points in the LiDAR frame of the scan last registered."""
        if self.scan is None or not len(self.map):
            return np.zeros((0, 3))
        pose = self.scan.pose
        return np.asarray((self.map.points - pose[:3, 3]) @ pose[:3, :3])

    def insert(
        self, points: npt.NDArray[Any], vehicles: list[Obstacle], facades: Sequence[Obstacle] = ()
    ) -> MapView:
        """Carve with the scan's beams, insert its static points (those odometry registered:
        without objects of a vehicle's size, `odometry.movable_*`, and without the tracked
        vehicles) with cut flags from the top beam, and return the map as the current scan
        sees it. Not `map.movable_*`, which cuts every low object whatever its length: in a
        narrow street the foot of a facade beside the car is seen no higher than a bus —
        which the movable filter cuts too, so the points of the "buses" found to be facades
        (`facades`) go in whole: the next scan finds the facade there."""
        assert self.scan is not None and self.t0_ns is not None, "register() first"
        cfg = self.cfg
        pose = self.scan.pose
        xyz = self.static_xyz
        if vehicles:
            xyz = xyz[~in_vehicles(xyz, vehicles, cfg.map.vehicle_margin_m)]
        beams = cloud_xyz(points)
        beams = beams[np.all(np.isfinite(beams), axis=1) & (np.linalg.norm(beams, axis=1) > 1.0)]
        if facades:
            xyz = np.vstack([xyz, beams[in_vehicles(beams, list(facades), 0.3)]])
        cut = at_top_beam(xyz, cfg)
        self.map.carve(pose[:3, 3], pose[:3, :3], beams)
        t_s = (self.scan.t_ns - self.t0_ns) * 1e-9
        self.map.insert(xyz @ pose[:3, :3].T + pose[:3, 3], t_s, pose[:3, 3], cut)
        return MapView(self.view(), self.map.cut.copy(), self.scan.status)
