"""The LiDAR odometry of a drive: every scan of its stream (10 Hz LiDARs included, not only
the scans paired with GNSS epochs) registered in time order, each seeded with the motion the
GNSS Doppler velocity and the INS attitude predict since the last scan, then read at the
GNSS epochs (`fgnss.lidar.odometry`)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.epoch_solvers import EpochSolutions, ref_fixes
from fgnss.gnss.frames import rot_rpy
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.velocity import doppler_velocity
from fgnss.graph.factors import RelativePose
from fgnss.graph.guards import enu_rotation_at
from fgnss.lidar.odometry import (
    OK,
    OdometryEpoch,
    ScanOdometry,
    ScanResult,
    body_T_lidar,
    epoch_odometry,
    scan_xyz,
)
from fgnss.sources.drive import Attitude, DriveSource
from fgnss.sources.mapstage import seed_motion

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)
DOPPLER_GAP = "disagrees_with_doppler"


@dataclass
class DriveOdometry:
    """Per GNSS epoch the odometry since the previous epoch (None where there is none), and
    every scan's registration."""

    epochs: list[OdometryEpoch | None]
    scans: list[ScanResult]

    def factors(self, cfg: Config) -> list[RelativePose | None]:
        """The graph's relative-pose inputs: the `ok` epochs with sigmas from
        `odometry.sigma_*` (translation: the base plus a share of the distance)."""
        o = cfg.odometry
        out: list[RelativePose | None] = []
        for e in self.epochs:
            if e is None or e.status != OK:
                out.append(None)
                continue
            dist = float(np.linalg.norm(e.rel[:3, 3]))
            out.append(
                RelativePose(e.rel, np.radians(o.sigma_deg), o.sigma_m + o.sigma_frac * dist)
            )
        return out


def _nav_r_body(att: Attitude | None, t_ns: int) -> FloatArray:
    """Body -> nav (ENU) rotation from the INS at a time; identity without a yaw there."""
    if att is None:
        return np.eye(3)
    roll, pitch, yaw = (float(a[0]) for a in att.at(np.array([t_ns])))
    if not np.isfinite(yaw):
        return np.eye(3)
    return np.asarray(rot_rpy(np.nan_to_num(roll), np.nan_to_num(pitch), yaw))


def epoch_velocities_enu(batch: EpochBatch, ref: EpochSolutions) -> FloatArray:
    """Per epoch the ENU velocity (m/s) from the WLS fixes' Doppler (NaN where none)."""
    ok = ref_fixes(ref)
    out = np.full((batch.n_epochs, 3), np.nan)
    if not np.any(ok):
        return out
    vel = doppler_velocity(batch, ref.x_ecef_m, ok)
    good = np.all(np.isfinite(vel.v_ecef_mps), axis=1) & ok
    if np.any(good):
        out[good] = vel.v_ecef_mps[good] @ enu_rotation_at(ref.x_ecef_m[good]).T
    return out


def velocity_seed(batch: EpochBatch, ref: EpochSolutions) -> Callable[[int], FloatArray | None]:
    """The ENU velocity (m/s) at a time (GPST ns) from the WLS fixes' Doppler velocities
    (linear between epochs; None farther than 1.5 s from any)."""
    v_all = epoch_velocities_enu(batch, ref)
    good = np.all(np.isfinite(v_all), axis=1)
    if not np.any(good):
        return lambda t: None
    v_enu = v_all[good]
    t_ep = batch.t_ns[good]

    def at(t_ns: int) -> FloatArray | None:
        j = int(np.searchsorted(t_ep, t_ns))
        near = min(
            abs(int(t_ep[min(j, len(t_ep) - 1)]) - t_ns), abs(int(t_ep[max(j - 1, 0)]) - t_ns)
        )
        if near > 1.5e9:
            return None
        return np.array([np.interp(t_ns, t_ep, v_enu[:, i]) for i in range(3)])

    return at


def drive_odometry(
    drive: DriveSource, batch: EpochBatch, ref: EpochSolutions, cfg: Config
) -> DriveOdometry | None:
    """Register every scan of the drive, seeded by the Doppler velocity and the INS attitude
    (body motion R_prev^T [R_cur, v dt] expressed in the LiDAR frame); None without scans."""
    att = drive.attitude()
    vel_at = velocity_seed(batch, ref)
    ex = cfg.extrinsics
    btl = body_T_lidar(ex.lidar_xyz_m, ex.lidar_rpy_deg)
    odo = ScanOdometry(cfg.odometry)
    scans: list[ScanResult] = []
    prev: tuple[int, FloatArray] | None = None
    for t_ns, load in drive.scans():
        try:
            points = load()
        except Exception as err:  # a damaged scan costs itself only (status in frames.csv)
            log.debug("odometry: scan at %d not decoded: %s", t_ns, err)
            continue
        r_nav_body = _nav_r_body(att, t_ns)
        seed = None
        if prev is not None:
            v = vel_at(t_ns)
            if v is not None:
                seed = seed_motion(prev[1], r_nav_body, v, (t_ns - prev[0]) * 1e-9, btl)
        xyz, times = scan_xyz(points, cfg.odometry, cfg.lidar)
        scans.append(odo.step(xyz, t_ns, times, seed))
        prev = (t_ns, r_nav_body)
    if not scans:
        return None
    epochs = epoch_odometry(batch.t_ns, scans, btl, cfg.odometry.max_chain_s)
    _check_against_doppler(epochs, batch.t_ns, vel_at, att, cfg)
    return DriveOdometry(epochs, scans)


def _check_against_doppler(
    epochs: list[OdometryEpoch | None],
    t_ns: npt.NDArray[np.int64],
    vel_at: Callable[[int], FloatArray | None],
    att: Attitude | None,
    cfg: Config,
) -> None:
    """Mark `disagrees_with_doppler` (in place) the epochs whose odometry translation is
    farther than `odometry.max_doppler_gap_*` from the displacement the GNSS Doppler velocity
    gives: a registration biased by the scene (moving traffic, a corridor's planes) must not
    enter the graph as a centimetre-level measurement."""
    o = cfg.odometry
    for k, e in enumerate(epochs):
        if e is None or e.status != OK or k == 0:
            continue
        v0, v1 = vel_at(int(t_ns[k - 1])), vel_at(int(t_ns[k]))
        if v0 is None or v1 is None:
            continue
        r0 = _nav_r_body(att, int(t_ns[k - 1]))
        d = r0.T @ (0.5 * (v0 + v1) * (t_ns[k] - t_ns[k - 1]) * 1e-9)
        gap = float(np.linalg.norm(e.rel[:3, 3] - d))
        if gap > o.max_doppler_gap_m + o.max_doppler_gap_frac * float(np.linalg.norm(d)):
            e.status = DOPPLER_GAP
