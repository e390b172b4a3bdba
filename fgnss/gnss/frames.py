"""Frames: ECEF (WGS84), geodetic, local ENU, azimuth/elevation. All functions are vectorised.

Geodetic conversions are pymap3d's; the ENU rotation is written out so it can be applied to
batches of line-of-sight vectors with one einsum.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pymap3d

FloatArray = npt.NDArray[np.float64]


def ecef_to_geodetic(xyz_ecef_m: npt.ArrayLike) -> FloatArray:
    """ECEF (..., 3) in m to geodetic (..., 3): lat_deg, lon_deg, h_m (WGS84 ellipsoid)."""
    xyz = np.asarray(xyz_ecef_m, dtype=np.float64)
    lat, lon, h = pymap3d.ecef2geodetic(xyz[..., 0], xyz[..., 1], xyz[..., 2], deg=True)
    return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(h)], axis=-1)


def geodetic_to_ecef(llh: npt.ArrayLike) -> FloatArray:
    """Geodetic (..., 3) lat_deg, lon_deg, h_m to ECEF (..., 3) in m."""
    g = np.asarray(llh, dtype=np.float64)
    x, y, z = pymap3d.geodetic2ecef(g[..., 0], g[..., 1], g[..., 2], deg=True)
    return np.stack([np.asarray(x), np.asarray(y), np.asarray(z)], axis=-1)


def enu_rotation(lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) taking ECEF vectors to local East-North-Up."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    zero = np.zeros_like(sl)
    rows = [
        np.stack([-so, co, zero], axis=-1),
        np.stack([-sl * co, -sl * so, cl], axis=-1),
        np.stack([cl * co, cl * so, sl], axis=-1),
    ]
    return np.stack(rows, axis=-2)


def ecef_to_enu(xyz_ecef_m: npt.ArrayLike, ref_llh: npt.ArrayLike) -> FloatArray:
    """ECEF points (..., 3) to ENU (..., 3) in m about a reference lat_deg, lon_deg, h_m."""
    ref = np.asarray(ref_llh, dtype=np.float64)
    origin = geodetic_to_ecef(ref)
    rot = enu_rotation(ref[..., 0], ref[..., 1])
    d = np.asarray(xyz_ecef_m, dtype=np.float64) - origin
    return np.einsum("...ij,...j->...i", rot, d)


def enu_to_ecef(enu_m: npt.ArrayLike, ref_llh: npt.ArrayLike) -> FloatArray:
    """ENU (..., 3) in m about a reference lat_deg, lon_deg, h_m to ECEF (..., 3)."""
    ref = np.asarray(ref_llh, dtype=np.float64)
    origin = geodetic_to_ecef(ref)
    rot = enu_rotation(ref[..., 0], ref[..., 1])
    return origin + np.einsum("...ji,...j->...i", rot, np.asarray(enu_m, dtype=np.float64))


def enu_to_azel(enu: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Direction vectors (..., 3) in ENU to azimuth_deg [0, 360) from north and elevation_deg."""
    v = np.asarray(enu, dtype=np.float64)
    horiz = np.hypot(v[..., 0], v[..., 1])
    az = np.degrees(np.arctan2(v[..., 0], v[..., 1])) % 360.0
    el = np.degrees(np.arctan2(v[..., 2], horiz))
    return az, el


def azel(rx_ecef_m: npt.ArrayLike, sv_ecef_m: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Azimuth_deg and elevation_deg of satellites (..., 3) seen from receivers (..., 3)."""
    rx = np.asarray(rx_ecef_m, dtype=np.float64)
    llh = ecef_to_geodetic(rx)
    rot = enu_rotation(llh[..., 0], llh[..., 1])
    los = np.asarray(sv_ecef_m, dtype=np.float64) - rx
    return enu_to_azel(np.einsum("...ij,...j->...i", rot, los))


def rot_rpy(roll: float, pitch: float, yaw: float) -> FloatArray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (radians)."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rotation_to_quat_xyzw(r: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    out = np.array(q) / np.linalg.norm(q)
    return out if out[3] >= 0 else -out


def quat_xyzw_to_rotation(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """3x3 rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
