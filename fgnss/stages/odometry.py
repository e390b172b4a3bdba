"""The LiDAR odometry of a drive: every scan of its stream (10 Hz LiDARs included, not only
the scans paired with GNSS epochs) registered in time order, each seeded with the motion the
GNSS Doppler velocity and the INS attitude predict since the last scan, then read at the
GNSS epochs (`fgnss.lidar.odometry`). One causal procedure (`CausalOdometry`) for the batch
and the live run, so that the two cannot differ."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.errors import InputError
from fgnss.gnss.epoch_solvers import EpochSolutions, ref_fixes
from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation, rot_rpy
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.velocity import doppler_velocity
from fgnss.graph.factors import RelativePose
from fgnss.lidar.odometry import (
    OK,
    OdometryEpoch,
    ScanOdometry,
    ScanResult,
    body_T_lidar,
    interpolate_pose,
    motion_between,
    scaled_motion,
    scan_xyz,
    unconstrained_directions,
)
from fgnss.sources.drive import SCANS_SINCE_S, DriveSource, Frame, iter_frames
from fgnss.stages.mapstage import seed_motion

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)
DOPPLER_GAP = "disagrees_with_doppler"


@dataclass
class DriveOdometry:
    """Per GNSS epoch the odometry since the previous epoch (None where there is none)."""

    epochs: list[OdometryEpoch | None]

    def factors(self, cfg: Config) -> list[RelativePose | None]:
        """The graph's relative-pose inputs (`relative_pose` of each epoch)."""
        return [relative_pose(e, cfg) for e in self.epochs]


def relative_pose(e: OdometryEpoch | None, cfg: Config) -> RelativePose | None:
    """An `ok` epoch's odometry as the graph's relative-pose input, with sigmas from
    `odometry.sigma_*`: translation `sigma_m` across the motion and, along it, plus the
    share `sigma_frac` of the distance (registration errs in scale along the street: hk
    1 Hz RMS 6.6 cm along, 2.8 across, 2.5 vertical for 4.9 m per epoch); along the
    directions the scans do not constrain (`odometry.min_plane_information`)
    `odometry.unconstrained_sigma_m`, so that the motion prior and the Doppler carry them."""
    if e is None or e.status != OK:
        return None
    o = cfg.odometry
    dist = float(np.linalg.norm(e.rel[:3, 3]))
    out = RelativePose(e.rel, np.radians(o.sigma_deg), o.sigma_m, o.sigma_m + o.sigma_frac * dist)
    if e.info is None or o.min_plane_information <= 0:
        return out
    free = unconstrained_directions(e.info, o.min_plane_information)
    if not len(free):
        return out
    cov = out.translation_cov_m2() + o.unconstrained_sigma_m**2 * (free.T @ free)
    return replace(out, cov_trans_m2=cov)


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


def nav_r_body_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Body -> nav (ENU) rotation from INS angles; identity without a yaw."""
    if not np.isfinite(yaw_rad):
        return np.eye(3)
    return np.asarray(rot_rpy(np.nan_to_num(roll_rad), np.nan_to_num(pitch_rad), yaw_rad))


def epoch_velocities_enu(batch: EpochBatch, ref: EpochSolutions) -> FloatArray:
    """Per epoch the ENU velocity (m/s) from the WLS fixes' Doppler (NaN where none), in the
    ENU frame at the epoch's own fix (where the INS attitude is given; one rotation for the
    whole drive would make the batch's seeds depend on the epochs to come)."""
    ok = ref_fixes(ref)
    out = np.full((batch.n_epochs, 3), np.nan)
    if not np.any(ok):
        return out
    vel = doppler_velocity(batch, ref.x_ecef_m, ok)
    good = np.all(np.isfinite(vel.v_ecef_mps), axis=1) & ok
    if np.any(good):
        llh = ecef_to_geodetic(ref.x_ecef_m[good])
        rot = enu_rotation(llh[:, 0], llh[:, 1])  # (n, 3, 3) ECEF -> ENU
        out[good] = np.einsum("nij,nj->ni", rot, vel.v_ecef_mps[good])
    return out


MAX_EXTRAPOLATION_S = 0.2  # an epoch this far past the last scan reads it ahead
MAX_SEED_GAP_S = 1.5  # a Doppler velocity seeds the scans this close to its epoch (s)
Velocity = FloatArray | None  # an epoch's ENU velocity (m/s), None where there is none


def seed_velocity(t_ns: int, prev: tuple[int, Velocity], cur: tuple[int, Velocity]) -> Velocity:
    """The ENU velocity (m/s) at a scan's time from the last two epochs' (time, velocity):
    linear between them, held past either end, None farther than MAX_SEED_GAP_S from both.
    Causal: a scan up to the current epoch's frame uses no later epoch."""
    gap_ns = MAX_SEED_GAP_S * 1e9
    known = [(t, v) for t, v in (prev, cur) if v is not None and abs(t_ns - t) <= gap_ns]
    if not known:
        return None
    if len(known) == 1 or known[0][0] == known[1][0]:
        return known[-1][1]
    (t0, v0), (t1, v1) = known
    a = min(max((t_ns - t0) / (t1 - t0), 0.0), 1.0)
    return np.asarray(v0 + a * (v1 - v0))


class CausalOdometry:
    """The LiDAR odometry of a drive as it comes, the same for `fgnss solve` and `fgnss live`
    (batch replays the frames through it): at each GNSS epoch's frame every scan since the
    last one (`Frame.scans_since`) is registered, seeded with the motion the Doppler
    velocities of the last two epochs (`seed_velocity`) and the INS attitude predict; the
    chain is read at the epoch (up to MAX_EXTRAPOLATION_S past the last scan on the last
    scan-to-scan motion continued) and checked against the Doppler displacement
    (`disagrees_with_doppler`)."""

    def __init__(self, cfg: Config) -> None:
        ex = cfg.extrinsics
        self.cfg = cfg
        self.btl = body_T_lidar(ex.lidar_xyz_m, ex.lidar_rpy_deg)
        self.lidar_t_body = np.linalg.inv(self.btl)
        self.odo = ScanOdometry(cfg.odometry, self.btl)
        self.scans: list[ScanResult] = []  # since the scan before the last epoch
        self.prev_scan: tuple[int, FloatArray] | None = None  # time, nav <- body
        self.prev_epoch: tuple[int, FloatArray] | None = None  # time, odom <- body
        self.prev_frame: tuple[int, Velocity, FloatArray] | None = None  # t, v, nav <- body

    def add_scan(
        self, t_ns: int, points: npt.NDArray[Any], r_nav_body: FloatArray, v_enu: Velocity
    ) -> ScanResult:
        """Register one scan (`v_enu`: the seed velocity at its time, m/s, or None)."""
        seed = None
        if self.prev_scan is not None and v_enu is not None:
            dt = (t_ns - self.prev_scan[0]) * 1e-9
            seed = seed_motion(self.prev_scan[1], r_nav_body, v_enu, dt, self.btl)
        sp = scan_xyz(points, self.cfg.odometry, self.cfg.lidar)
        res = self.odo.step(sp.xyz, t_ns, sp.times, seed, sp.ground)
        self.scans.append(res)
        self.prev_scan = (t_ns, r_nav_body)
        return res

    def at_frame(self, frame: Frame, v_prev: Velocity, v_cur: Velocity) -> OdometryEpoch | None:
        """The frame's scans registered (the paired one not decoded twice; one that does not
        decode is skipped), then the body motion since the last epoch (`at_epoch`) checked
        against the Doppler velocities `v_prev` of the last epoch and `v_cur` of this one."""
        last = self.prev_frame
        t_prev = frame.t_ns if last is None else last[0]
        for t_ns, load, roll, pitch, yaw in frame.scans_since:
            try:
                points = (
                    frame.scan if t_ns == frame.scan_t_ns and frame.scan is not None else load()
                )
            except InputError as err:  # one bad scan never aborts a drive
                log.debug("odometry: scan at %d not decoded: %s", t_ns, err)
                continue
            v = seed_velocity(t_ns, (t_prev, v_prev), (frame.t_ns, v_cur))
            self.add_scan(t_ns, points, nav_r_body_rpy(roll, pitch, yaw), v)
        r_cur = nav_r_body_rpy(frame.roll_rad, frame.pitch_rad, frame.yaw_rad)
        out = self.at_epoch(frame.t_ns)
        self.prev_frame = (frame.t_ns, v_cur, r_cur)
        if out is None or out.status != OK or last is None or v_prev is None or v_cur is None:
            return out
        if disagrees_with_doppler(out, v_prev, v_cur, last[2], (frame.t_ns - t_prev) * 1e-9,
                                  self.cfg):  # fmt: skip
            out.status = DOPPLER_GAP
        return out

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


def drive_odometry(
    drive: DriveSource, batch: EpochBatch, ref: EpochSolutions, cfg: Config, tolerance_s: float
) -> DriveOdometry | None:
    """The drive's odometry as `fgnss live` has it: its frames (scans paired within
    `tolerance_s`, with the scans since the last frame) replayed through `CausalOdometry`
    with the WLS fixes' Doppler velocities of `ref`; None when no scan was registered."""
    v_enu = epoch_velocities_enu(batch, ref)
    odo = CausalOdometry(cfg)
    epochs: list[OdometryEpoch | None] = []
    frames = iter_frames(batch.t_ns, drive.scans(), drive.attitude(), tolerance_s, load=False,
                         since_s=SCANS_SINCE_S)  # fmt: skip
    for fr in frames:
        k = fr.epoch
        v_prev = _velocity(v_enu[k - 1]) if k > 0 else None
        epochs.append(odo.at_frame(fr, v_prev, _velocity(v_enu[k])))
    return DriveOdometry(epochs) if odo.prev_scan is not None else None


def _velocity(v_enu_mps: FloatArray) -> Velocity:
    """An epoch's velocity, None where it has none (NaN)."""
    return v_enu_mps if bool(np.all(np.isfinite(v_enu_mps))) else None
