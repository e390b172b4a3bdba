"""LiDAR odometry against a reference trajectory: per GNSS epoch the body-frame motion since
the previous epoch against the truth's (positions + attitude), summed over the `ok` epochs:
translation error in % of the distance, KITTI's sub-sequence error, yaw drift per 100 m.
`score_odometry` has no I/O; `score_simulated_drive` reads a simulator output folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.epoch_solvers import EpochSolutions
from fgnss.gnss.frames import rot_rpy
from fgnss.gnss.observables import EpochBatch
from fgnss.lidar.odometry import OK, OdometryEpoch, pose_matrix, rpy_of
from fgnss.sources.drive import PAIRING_TOLERANCE_S

FloatArray = npt.NDArray[np.float64]


SEGMENTS_M = (50.0, 100.0, 200.0, 400.0, 800.0)  # KITTI's sub-sequence lengths (and 50 m)


@dataclass
class OdometryScore:
    epochs_ok: int
    epochs: int  # epochs with odometry and truth at both ends
    distance_m: float  # the truth's distance over the ok epochs
    translation_error_pct: float  # sum |d_odo - d_truth| / distance, % (epoch by epoch)
    net_error_m: FloatArray  # sum of (d_odo - d_truth), body frame (m): the drift's direction
    yaw_drift_deg_per_100m: float  # sum of the yaw errors per 100 m of the distance
    # KITTI's measure: the end-point error of the chained odometry over every sub-sequence
    # of SEGMENTS_M along runs of consecutive ok epochs, per metre, averaged (%; NaN: none)
    segment_error_pct: float = float("nan")
    segments: int = 0
    # per body axis (x forward, y left, z up): sum |error| / distance (%), and with the
    # factor sigmas given, the share of the ok epochs whose error is within 3 sigma
    axis_error_pct: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    within_3sigma: FloatArray = field(default_factory=lambda: np.full(3, np.nan))

    def as_dict(self) -> dict[str, object]:
        return {
            "epochs_ok": self.epochs_ok,
            "epochs": self.epochs,
            "distance_m": round(self.distance_m, 2),
            "translation_error_pct": round(self.translation_error_pct, 3),
            "net_error_m": [round(float(v), 3) for v in self.net_error_m],
            "yaw_drift_deg_per_100m": round(self.yaw_drift_deg_per_100m, 4),
            "segment_error_pct": round(self.segment_error_pct, 3),
            "segments": self.segments,
            "axis_error_pct": [round(float(v), 3) for v in self.axis_error_pct],
            "within_3sigma": [round(float(v), 4) for v in self.within_3sigma],
        }


def segment_error(rel_odo: list[FloatArray], rel_true: list[FloatArray]) -> tuple[float, int]:
    """KITTI's translation error over one run of consecutive relative motions (4x4 each, the
    odometry's and the truth's): for every start and every length in SEGMENTS_M that the run
    covers, |t_odo - t_true| of the chained motion to the first epoch that far along the
    truth's path, over that length; (the sum of those ratios, how many)."""

    def chain(rels: list[FloatArray]) -> FloatArray:
        out = [np.eye(4)]
        for r in rels:
            out.append(out[-1] @ r)
        return np.array(out)

    po, pt = chain(rel_odo), chain(rel_true)
    step = [float(np.linalg.norm(r[:3, 3])) for r in rel_true]
    path = np.concatenate([[0.0], np.cumsum(step)])
    total, n = 0.0, 0
    for i in range(len(path)):
        for length in SEGMENTS_M:
            j = int(np.searchsorted(path, path[i] + length))
            if j >= len(path):
                break
            d_odo = (np.linalg.inv(po[i]) @ po[j])[:3, 3]
            d_true = (np.linalg.inv(pt[i]) @ pt[j])[:3, 3]
            total += float(np.linalg.norm(d_odo - d_true)) / length
            n += 1
    return total, n


def score_odometry(
    epochs: list[OdometryEpoch | None],
    enu_m: FloatArray,
    rpy_rad: FloatArray,
    sigma_m: list[FloatArray | None] | None = None,
) -> OdometryScore:
    """`epochs[k]`: the odometry from epoch k-1 to k (body frame); `enu_m` (E, 3) the
    truth's body positions at the epochs in a local level frame and `rpy_rad` (E, 3) its
    attitude (roll, pitch, yaw); NaN rows are epochs without truth; `sigma_m[k]` the factor's
    translation sigma per body axis (m), for the 3-sigma coverage."""
    err_sum = dist = yaw_err = seg_sum = 0.0
    net, axis_sum = np.zeros(3), np.zeros(3)
    within, n_sig = np.zeros(3), 0
    n_ok = n = n_seg = 0
    run_odo: list[FloatArray] = []
    run_true: list[FloatArray] = []
    finite = np.all(np.isfinite(enu_m), axis=1) & np.all(np.isfinite(rpy_rad), axis=1)
    for k in range(1, len(epochs) + 1):  # one past the end: closes the last run
        e = epochs[k] if k < len(epochs) else None
        good = k < len(epochs) and bool(finite[k - 1] and finite[k])
        if e is None or not good or e.status != OK:  # the run of ok epochs ends
            if run_odo:
                a, b = segment_error(run_odo, run_true)
                seg_sum, n_seg = seg_sum + a, n_seg + b
            run_odo, run_true = [], []
        if e is None or not good:
            continue
        n += 1
        if e.status != OK:
            continue
        n_ok += 1
        r0 = rot_rpy(*rpy_rad[k - 1])
        d_true = r0.T @ (enu_m[k] - enu_m[k - 1])
        run_odo.append(e.rel)
        run_true.append(pose_matrix(r0.T @ rot_rpy(*rpy_rad[k]), d_true))
        d = e.rel[:3, 3] - d_true
        err_sum += float(np.linalg.norm(d))
        net += d
        axis_sum += np.abs(d)
        sig = None if sigma_m is None else sigma_m[k]
        if sig is not None:
            within += np.abs(d) <= 3.0 * sig
            n_sig += 1
        dist += float(np.linalg.norm(d_true))
        dyaw_true = np.angle(np.exp(1j * (rpy_rad[k, 2] - rpy_rad[k - 1, 2])))
        yaw_err += float(np.degrees(rpy_of(e.rel)[2] - dyaw_true))
    pct = 100.0 * err_sum / dist if dist > 0 else float("nan")
    drift = 100.0 * yaw_err / dist if dist > 0 else float("nan")
    seg = 100.0 * seg_sum / n_seg if n_seg else float("nan")
    axis = 100.0 * axis_sum / dist if dist > 0 else np.full(3, np.nan)
    cover = within / n_sig if n_sig else np.full(3, np.nan)
    return OdometryScore(n_ok, n, dist, pct, net, drift, seg, n_seg, axis, cover)


def score_simulated_drive(
    folder: str | Path,
    batch: EpochBatch,
    ref: EpochSolutions,
    cfg: Config,
    tolerance_s: float = PAIRING_TOLERANCE_S,
) -> OdometryScore:
    """The odometry of a drive written by `fgnss simulate` (every scan registered, seeded
    as `fgnss solve` seeds them: `ref`'s Doppler velocity, the reference method's fixes of
    the drive's `batch`, and the INS attitude; scans paired within `tolerance_s`) against
    its truth.csv and the bag's attitude (the simulator's own)."""
    from fgnss.gnss.frames import ecef_to_enu, geodetic_to_ecef
    from fgnss.io.truth import read_truth
    from fgnss.sources.drive import sim_drive
    from fgnss.stages.odometry import drive_odometry

    d = Path(folder)
    drive = sim_drive(d)
    odo = drive_odometry(drive, batch, ref, cfg, tolerance_s)
    att = drive.attitude()
    if odo is None or att is None:
        raise ValueError(f"{d}: no LiDAR scan or no attitude in the bag")
    llh = read_truth(d / "truth.csv").at(batch.t_ns)
    first = int(np.flatnonzero(np.all(np.isfinite(llh), axis=1))[0])
    enu = ecef_to_enu(geodetic_to_ecef(llh), llh[first])
    sig = [
        None if f is None else np.sqrt(np.diag(f.translation_cov_m2())) for f in odo.factors(cfg)
    ]
    return score_odometry(odo.epochs, enu, np.column_stack(att.at(batch.t_ns)), sig)
