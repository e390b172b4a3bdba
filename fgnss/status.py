"""The status vocabulary of every output's `status` column (docs/outputs.md), which of its
values are fixes, and the one rule that puts notes on fixes (batch, replay and live alike)."""

from __future__ import annotations

from enum import StrEnum

import numpy as np
import numpy.typing as npt

BoolArray = npt.NDArray[np.bool_]


class Status(StrEnum):
    """Every value of the `status` column (docs/outputs.md)."""

    OK = "ok"
    CHI2_FAIL = "chi2_fail"
    CLOCK_JUMP = "clock_jump"
    GAP_RESTART = "gap_restart"
    OK_YAW_REJECTED = "ok_yaw_rejected"
    OK_NO_SCAN = "ok_no_scan"
    OK_NO_YAW = "ok_no_yaw"
    BRIDGED = "bridged"
    TOO_FEW_SATS = "too_few_sats"
    SINGULAR_GEOMETRY = "singular_geometry"
    NO_CONVERGENCE = "no_convergence"
    HIGH_GDOP = "high_gdop"
    NO_VALID_OBS = "no_valid_obs"
    CORRUPT_RECORD = "corrupt_record"
    BAD_TIME = "bad_time"
    NO_FIX_YET = "no_fix_yet"
    NO_EPHEMERIS = "no_ephemeris"
    GRAPH_RESTARTED = "graph_restarted"
    OUT_OF_ORDER = "out_of_order"


# a GNSS fix (coordinates from the measurements); `bridged` has coordinates but is no fix
FIX_STATUSES = frozenset(
    {
        Status.OK,
        Status.CHI2_FAIL,
        Status.CLOCK_JUMP,
        Status.GAP_RESTART,
        Status.OK_YAW_REJECTED,
        Status.OK_NO_SCAN,
        Status.OK_NO_YAW,
    }
)


def is_fix(status: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Epochs with a GNSS fix (FIX_STATUSES; a `chi2_fail` under `gnss.compat: rtklib` has
    NaN coordinates: check them where that matters)."""
    return np.isin(np.asarray(status).astype(str), [str(s) for s in FIX_STATUSES])


def flag_fixes(
    status: npt.ArrayLike,
    yaw_rejected: bool = False,
    no_yaw: BoolArray | None = None,
    no_scan: BoolArray | None = None,
) -> npt.NDArray[np.str_]:
    """Notes on the fixes of a graph method, per epoch: `ok_yaw_rejected` (solved without
    heading factors: the INS yaw's convention was rejected), `ok_no_yaw` (the yaw dropped
    out at this epoch: no heading factor), `ok_no_scan` (no LiDAR scan: the pseudoranges
    went in ungated). Only `ok` fixes get the yaw notes; any `ok*` fix the scan note."""
    s = np.asarray(status).astype("<U24")
    if yaw_rejected:
        s = np.where(s == Status.OK, Status.OK_YAW_REJECTED.value, s)
    if no_yaw is not None:
        s = np.where((s == Status.OK) & no_yaw, Status.OK_NO_YAW.value, s)
    if no_scan is not None:
        s = np.where(np.char.startswith(s, "ok") & no_scan, Status.OK_NO_SCAN.value, s)
    return np.asarray(s)


def yaw_dropouts(yaw_rad: npt.ArrayLike) -> BoolArray:
    """Epochs without a yaw after the drive's first one (the `ok_no_yaw` epochs; causal, so
    a live stream flags the same epochs as the batch)."""
    have = np.isfinite(np.asarray(yaw_rad, dtype=np.float64))
    return np.asarray(~have & (np.cumsum(have) > 0))
