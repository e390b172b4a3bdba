"""LiDAR frame -> local ENU at the antenna (Wen et al. 2019 eq. 5-6), and azimuth/elevation.

p_body = R_lidar->body p_lidar + t_lidar (extrinsics); p_enu = R_body->ENU (p_body - t_antenna)
with R_body->ENU = Rz(yaw) Ry(pitch) Rx(roll) from the INS (REP-103: yaw counter-clockwise from
east). Azimuth is clockwise from north, as in a GNSS skyplot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.gnss.frames import rot_rpy

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Extrinsics:
    """LiDAR pose in the body frame and the antenna position in the body frame (m, rad)."""

    lidar_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.9)
    lidar_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    antenna_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.9)

    def lidar_to_antenna_enu(
        self, roll: float, pitch: float, yaw: float
    ) -> tuple[FloatArray, FloatArray]:
        """(R, t) with p_enu_rel_antenna = R p_lidar + t."""
        r_bn = rot_rpy(roll, pitch, yaw)
        r_lb = rot_rpy(*self.lidar_rpy_rad)
        t = r_bn @ (np.array(self.lidar_xyz_m) - np.array(self.antenna_xyz_m))
        return r_bn @ r_lb, t


def to_enu(points_lidar: FloatArray, r: FloatArray, t: FloatArray) -> FloatArray:
    return np.asarray(points_lidar, dtype=np.float64) @ r.T + t


def azel_to_enu(az_deg: npt.ArrayLike, el_deg: npt.ArrayLike) -> FloatArray:
    az, el = (
        np.radians(np.asarray(az_deg, dtype=np.float64)),
        np.radians(np.asarray(el_deg, dtype=np.float64)),
    )
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=-1)


def skyplot_xy(az_deg: npt.ArrayLike, el_deg: npt.ArrayLike) -> FloatArray:
    """Polar skyplot coordinates (deg): radius 90 - el, x east, y north."""
    az = np.radians(np.asarray(az_deg, dtype=np.float64))
    r = 90.0 - np.asarray(el_deg, dtype=np.float64)
    return np.stack([r * np.sin(az), r * np.cos(az)], axis=-1)
