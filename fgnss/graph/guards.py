"""What the drive's motion says about its inputs: stop detection (`StopDetector`, causal,
backfilled by the batch modes) and the check of the INS yaw's convention against the GNSS
course (`yaw_verdict`; `YawGuard` online; engine.check_yaw_convention for a solved drive)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation

FloatArray = npt.NDArray[np.float64]


def enu_rotation_at(x_ecef_m: FloatArray) -> FloatArray:
    """ECEF -> ENU rotation at the median of the fixes `x_ecef_m` (N, 3)."""
    llh = ecef_to_geodetic(np.median(x_ecef_m, axis=0)[None])[0]
    return np.asarray(enu_rotation(np.array([llh[0]]), np.array([llh[1]]))[0])


YAW_CHECK_MIN_SPEED_MPS = 2.0


YAW_CHECK_MAX_DEG = 20.0


def yaw_verdict(x_ecef_m: FloatArray, v_ecef_mps: FloatArray, yaw_rad: FloatArray) -> str:
    """The verdict of `check_yaw_convention` on positions, ECEF velocities and yaws (rad);
    `ok` while fewer than 10 epochs are fast enough to judge."""
    v = np.asarray(v_ecef_mps, dtype=np.float64)
    good = np.all(np.isfinite(v), axis=1) & np.isfinite(yaw_rad)
    x = np.asarray(x_ecef_m, dtype=np.float64)[good]
    if len(x) < 10 or not np.all(np.isfinite(x)):
        return "ok"
    rot = enu_rotation_at(x)
    v_enu = v[good] @ rot.T
    fast = np.hypot(v_enu[:, 0], v_enu[:, 1]) > YAW_CHECK_MIN_SPEED_MPS
    if fast.sum() < 10:
        return "ok"
    course = np.arctan2(v_enu[fast, 1], v_enu[fast, 0])
    yaw = np.asarray(yaw_rad)[good][fast]

    def spread(a: FloatArray) -> float:
        d = np.angle(np.exp(1j * (a - course)))
        return float(np.degrees(np.median(np.abs(d))))

    err = spread(yaw)
    if err <= YAW_CHECK_MAX_DEG:
        return "ok"
    alt = spread(np.pi / 2 - yaw)
    if alt <= YAW_CHECK_MAX_DEG:
        return f"median {err:.0f} deg off; as a heading from north it fits ({alt:.0f} deg)"
    return f"median {err:.0f} deg off the course"


class YawGuard:
    """The yaw-convention check one epoch at a time (live): fixes and yaws are collected
    until `n_fast` epochs are fast enough to judge; the verdict is then kept."""

    def __init__(self, n_fast: int = 30) -> None:
        self.n_fast = n_fast
        self.x: list[FloatArray] = []
        self.v: list[FloatArray] = []
        self.yaw: list[float] = []
        self.verdict: str | None = None  # None: not judged yet

    def update(self, x_ecef_m: FloatArray, v_ecef_mps: FloatArray, yaw_rad: float) -> str | None:
        """The verdict once judged (`ok` or why not), else None; only fast epochs are kept,
        so memory stays bounded on a car that stands still."""
        if self.verdict is not None:
            return self.verdict
        v = np.asarray(v_ecef_mps, dtype=np.float64)
        ok = np.all(np.isfinite(x_ecef_m)) and np.all(np.isfinite(v)) and np.isfinite(yaw_rad)
        if ok and float(np.linalg.norm(v)) > YAW_CHECK_MIN_SPEED_MPS:
            self.x.append(np.asarray(x_ecef_m, dtype=np.float64))
            self.v.append(v)
            self.yaw.append(float(yaw_rad))
            if len(self.x) >= self.n_fast:
                self.verdict = yaw_verdict(np.array(self.x), np.array(self.v), np.array(self.yaw))
        return self.verdict


STOP_EXIT_FACTOR = 2.0  # a declared stop ends above this times graph.stationary_speed_mps


class StopDetector:
    """Stop detection, one epoch at a time: a stop is declared once the Doppler speed has
    stayed below `graph.stationary_speed_mps` for `graph.stationary_min_s`, and ends when it
    exceeds STOP_EXIT_FACTOR times that (hysteresis: a single noisy speed does not split a
    stop, whose first seconds would then be lost again; NaN speed: no evidence, the run
    ends). Causal (`update`); the batch modes also mark the run's first seconds
    (`stationary_epochs` backfills from `run_start`)."""

    def __init__(self, speed_mps: float, min_s: float) -> None:
        self.speed_mps, self.min_s = speed_mps, min_s
        self.run_start: int | None = None  # the index (or time) the current slow run began
        self.run_start_s = 0.0

    def update(self, k: int, t_s: float, speed_mps: float) -> bool:
        stopped = self.run_start is not None and t_s - self.run_start_s >= self.min_s
        limit = self.speed_mps * (STOP_EXIT_FACTOR if stopped else 1.0)
        if not (np.isfinite(speed_mps) and speed_mps < limit):
            self.run_start = None
            return False
        if self.run_start is None:
            self.run_start, self.run_start_s = k, t_s
        return t_s - self.run_start_s >= self.min_s
