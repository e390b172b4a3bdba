"""The LiDAR odometry of a drive: every scan of its stream (10 Hz LiDARs included, not only
the scans paired with GNSS epochs) registered in time order, each seeded with the motion the
GNSS Doppler velocity and the INS attitude predict since the last scan, then read at the
GNSS epochs (`fgnss.lidar.odometry`)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.errors import InputError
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
    interpolate_pose,
    motion_between,
    scaled_motion,
    scan_xyz,
)
from fgnss.sources.drive import Attitude, DriveSource, Frame
from fgnss.stages.mapstage import seed_motion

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
        """The graph's relative-pose inputs (`relative_pose` of each epoch)."""
        return [relative_pose(e, cfg) for e in self.epochs]


def relative_pose(e: OdometryEpoch | None, cfg: Config) -> RelativePose | None:
    """An `ok` epoch's odometry as the graph's relative-pose input, with sigmas from
    `odometry.sigma_*`: translation `sigma_m` across the motion and, along it, plus the
    share `sigma_frac` of the distance (registration errs in scale along the street: hk
    1 Hz RMS 6.6 cm along, 2.8 across, 2.5 vertical for 4.9 m per epoch)."""
    if e is None or e.status != OK:
        return None
    o = cfg.odometry
    dist = float(np.linalg.norm(e.rel[:3, 3]))
    return RelativePose(e.rel, np.radians(o.sigma_deg), o.sigma_m, o.sigma_m + o.sigma_frac * dist)


def disagrees_with_doppler(
    e: OdometryEpoch,
    v0_enu_mps: FloatArray,
    v1_enu_mps: FloatArray,
    r_nav_body0: FloatArray,
    dt_s: float,
    cfg: Config,
) -> bool:
    """Is the odometry's translation farther than `odometry.max_doppler_gap_*` from the
    displacement the GNSS Doppler velocities at both epochs give (in the first one's body
    frame)? A registration biased by the scene (moving traffic, a corridor's planes) must not
    enter the graph as a centimetre-level measurement."""
    o = cfg.odometry
    d = r_nav_body0.T @ (0.5 * (v0_enu_mps + v1_enu_mps) * dt_s)
    gap = float(np.linalg.norm(e.rel[:3, 3] - d))
    return gap > o.max_doppler_gap_m + o.max_doppler_gap_frac * float(np.linalg.norm(d))


def _nav_r_body(att: Attitude | None, t_ns: int) -> FloatArray:
    """Body -> nav (ENU) rotation from the INS at a time; identity without a yaw there."""
    if att is None:
        return np.eye(3)
    roll, pitch, yaw = (float(a[0]) for a in att.at(np.array([t_ns])))
    return nav_r_body_rpy(roll, pitch, yaw)


def nav_r_body_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Body -> nav (ENU) rotation from INS angles; identity without a yaw."""
    if not np.isfinite(yaw_rad):
        return np.eye(3)
    return np.asarray(rot_rpy(np.nan_to_num(roll_rad), np.nan_to_num(pitch_rad), yaw_rad))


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
    odo = ScanOdometry(cfg.odometry, btl)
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
        sp = scan_xyz(points, cfg.odometry, cfg.lidar)
        scans.append(odo.step(sp.xyz, t_ns, sp.times, seed, sp.ground))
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
    """Mark `disagrees_with_doppler` (in place) the epochs `disagrees_with_doppler` finds."""
    for k, e in enumerate(epochs):
        if e is None or e.status != OK or k == 0:
            continue
        v0, v1 = vel_at(int(t_ns[k - 1])), vel_at(int(t_ns[k]))
        if v0 is None or v1 is None:
            continue
        r0 = _nav_r_body(att, int(t_ns[k - 1]))
        if disagrees_with_doppler(e, v0, v1, r0, (t_ns[k] - t_ns[k - 1]) * 1e-9, cfg):
            e.status = DOPPLER_GAP


MAX_EXTRAPOLATION_S = 0.2  # online: an epoch this far past the last scan reads it ahead


class OnlineOdometry:
    """Causal LiDAR odometry for `fgnss live`: each scan registered as it arrives, seeded with
    the last epoch's Doppler velocity and the INS attitude (the batch run interpolates the
    velocity between epochs), read at each GNSS epoch; an epoch up to MAX_EXTRAPOLATION_S
    after the last scan is read on the last scan-to-scan motion continued."""

    def __init__(self, cfg: Config) -> None:
        ex = cfg.extrinsics
        self.cfg = cfg
        self.btl = body_T_lidar(ex.lidar_xyz_m, ex.lidar_rpy_deg)
        self.lidar_t_body = np.linalg.inv(self.btl)
        self.odo = ScanOdometry(cfg.odometry, self.btl)
        self.scans: list[ScanResult] = []  # since the scan before the last epoch
        self.prev_scan: tuple[int, FloatArray] | None = None  # time, nav <- body
        self.prev_epoch: tuple[int, FloatArray] | None = None  # time, odom <- body

    def add_scan(
        self, t_ns: int, points: npt.NDArray[Any], r_nav_body: FloatArray, v_enu: FloatArray | None
    ) -> ScanResult:
        """Register one scan (`v_enu`: the last epoch's Doppler velocity, m/s, or None)."""
        seed = None
        if self.prev_scan is not None and v_enu is not None:
            dt = (t_ns - self.prev_scan[0]) * 1e-9
            seed = seed_motion(self.prev_scan[1], r_nav_body, v_enu, dt, self.btl)
        sp = scan_xyz(points, self.cfg.odometry, self.cfg.lidar)
        res = self.odo.step(sp.xyz, t_ns, sp.times, seed, sp.ground)
        self.scans.append(res)
        self.prev_scan = (t_ns, r_nav_body)
        return res

    def at_frame(self, frame: Frame, v_enu: FloatArray | None) -> OdometryEpoch | None:
        """Register the frame's scans since the last one (`Frame.scans_since`; the paired
        scan is not decoded twice, a scan that does not decode is skipped), then the motion
        since the last epoch (`at_epoch`)."""
        for t_ns, load, roll, pitch, yaw in frame.scans_since:
            try:
                points = (
                    frame.scan if t_ns == frame.scan_t_ns and frame.scan is not None else load()
                )
            except InputError as err:  # one bad scan never aborts a drive
                log.debug("odometry: scan at %d not decoded: %s", t_ns, err)
                continue
            self.add_scan(t_ns, points, nav_r_body_rpy(roll, pitch, yaw), v_enu)
        return self.at_epoch(frame.t_ns)

    def _pose_at(self, t_ns: int) -> FloatArray | None:
        """odom <- body at a time: on the chain, or a little past its end."""
        t = np.array([s.t_ns for s in self.scans], dtype=np.int64)
        pose = interpolate_pose(t, np.array([s.pose for s in self.scans]), t_ns)
        if pose is None and len(t) >= 2 and 0 < (t_ns - t[-1]) * 1e-9 <= MAX_EXTRAPOLATION_S:
            last = self.scans[-1]
            pose = last.pose @ scaled_motion(last.rel, (t_ns - t[-1]) / (t[-1] - t[-2]))
        return None if pose is None else pose @ self.lidar_t_body

    def at_epoch(self, t_ns: int) -> OdometryEpoch | None:
        """The body motion since the last epoch (None at the first, across a gap longer than
        `odometry.max_chain_s`, or without scans around both epochs)."""
        cur = self._pose_at(t_ns) if self.scans else None
        out = None
        if cur is not None and self.prev_epoch is not None:
            t0, prev = self.prev_epoch
            if (t_ns - t0) * 1e-9 <= self.cfg.odometry.max_chain_s:
                out = motion_between(prev, cur, [s for s in self.scans if s.t_ns > t0])
        self.prev_epoch = None if cur is None else (t_ns, cur)
        keep = [i for i, s in enumerate(self.scans) if s.t_ns <= t_ns]
        self.scans = self.scans[keep[-1] :] if keep else self.scans  # the chain from t_ns on
        return out
