"""Small side inputs: a CSV of yaw, and NovAtel SPAN truth text with DMS latitude/longitude."""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError
from fgnss.gnss.time import NS_PER_S, from_week_tow, unix_to_gpst_ns

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass
class YawSeries:
    """ENU yaw (rad, counter-clockwise from east) at GPST ns."""

    t_ns: npt.NDArray[np.int64]
    yaw_rad: FloatArray

    def at(self, t_ns: npt.NDArray[np.int64], max_gap_s: float = 1.0) -> FloatArray:
        """Yaw interpolated on the circle; NaN outside the series or across gaps."""
        return interp_angle(self.t_ns, self.yaw_rad, t_ns, max_gap_s)


def interp_angle(
    t_ref: npt.NDArray[np.int64], ang: FloatArray, t_q: npt.NDArray[np.int64], max_gap_s: float
) -> FloatArray:
    """Linear interpolation of angles (rad) on the circle (through the short way round)."""
    out = np.full(t_q.shape, np.nan)
    if t_ref.size == 0:
        return out
    j = np.searchsorted(t_ref, t_q, side="right")
    lo = np.clip(j - 1, 0, t_ref.size - 1)
    hi = np.clip(j, 0, t_ref.size - 1)
    dt = (t_ref[hi] - t_ref[lo]).astype(np.float64)
    inside = (t_q >= t_ref[lo]) & (t_q <= t_ref[hi]) & (dt <= max_gap_s * NS_PER_S)
    w = np.where(dt > 0, (t_q - t_ref[lo]) / np.where(dt > 0, dt, 1.0), 0.0)
    d = np.angle(np.exp(1j * (ang[hi] - ang[lo])))
    val = np.angle(np.exp(1j * (ang[lo] + w * d)))
    out[inside] = val[inside]
    return out


def read_yaw_csv(path: str | Path, convention: str = "enu") -> YawSeries:
    """`t,yaw_deg` rows (header optional). t is GPS seconds of week with a `gps_week` column,
    or Unix seconds (UTC). `convention`: `enu` (counter-clockwise from east) or `heading`
    (clockwise from north, yaw = 90 deg - heading). The unit: the header's when it names one
    (`yaw_deg`, `yaw_rad`, `heading [rad]`), else judged from the values (`yaw_unit`)."""
    p = Path(path)
    try:
        lines = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
    except OSError as err:
        raise InputError(p, f"cannot read: {err.strerror}") from err
    if not lines:
        raise InputError(p, "yaw file is empty")
    head = [h.strip().lower() for h in lines[0].split(",")]
    has_header = any(c.isalpha() for c in lines[0])
    rows = []
    for i, ln in enumerate(lines[1:] if has_header else lines, start=2 if has_header else 1):
        try:
            rows.append([float(x) for x in ln.split(",")])
        except ValueError as err:
            raise InputError(p, f"not a number in {ln[:50]!r}", i) from err
    a = np.array(rows)
    names = [h for h in head if h.startswith(("yaw", "heading"))] if has_header else []
    col = head.index(names[0]) if names else -1
    if has_header and "gps_week" in head:
        t = from_week_tow(a[:, head.index("gps_week")].astype(np.int64), a[:, head.index("tow_s")])
    else:
        t = np.array([unix_to_gpst_ns(round(x * NS_PER_S)) for x in a[:, 0]], dtype=np.int64)
    order = np.argsort(t)
    yaw = a[order, col]
    unit = yaw_unit(p, yaw, names[0] if names else "")
    if unit == "rad":
        yaw = np.degrees(yaw)
    if convention == "heading":
        yaw = 90.0 - yaw
    return YawSeries(t[order], np.angle(np.exp(1j * np.radians(yaw))))


RAD_WORDS = {"rad", "rads", "radian", "radians"}
DEG_WORDS = {"deg", "degs", "degree", "degrees"}
YAW_TURN_MIN_RAD = 1.0  # a drive "turns" when its values, read as radians, span this


def yaw_unit(path: Path, yaw: FloatArray, column: str) -> str:
    """`deg` or `rad` for a yaw column: the unit its header name gives (`deg`/`rad` in it);
    else values beyond 2π are degrees, values within one turn that wrap (a step of about
    2π between samples) or span a turn of YAW_TURN_MIN_RAD or more are radians (a warning:
    the file did not say), and values within ±π of a drive that does not turn are refused:
    they would be a straight drive in either unit. A header unit the values contradict
    (degrees that wrap at ±π) is refused too."""
    finite = yaw[np.isfinite(yaw)]
    if finite.size == 0:
        raise InputError(path, "the yaw column has no finite value")
    lo, hi = float(finite.min()), float(finite.max())
    within_turn = (lo >= -np.pi - 1e-3 and hi <= np.pi + 1e-3) or (
        lo >= -1e-3 and hi <= 2 * np.pi + 1e-3
    )
    steps = np.abs(np.diff(finite))
    wraps = bool(np.any((steps > 1.5 * np.pi) & (steps < 2.5 * np.pi)))
    words = set(re.split(r"[^a-z]+", column.lower()))
    named = "rad" if words & RAD_WORDS else "deg" if words & DEG_WORDS else ""
    looks_rad = within_turn and (wraps or hi - lo >= YAW_TURN_MIN_RAD)
    if named == "rad":
        return "rad"
    if named == "deg":
        if within_turn and wraps:
            raise InputError(
                path, f"column {column!r} says degrees, but its values ({lo:.2f} to {hi:.2f}) "
                "wrap at ±π like radians; fix the header (yaw_deg or yaw_rad)",
            )  # fmt: skip
        return "deg"
    if not within_turn:
        return "deg"
    if looks_rad:
        log.warning(
            "%s: yaw values %.2f to %.2f lie within one turn of radians on a drive that "
            "turns: read as radians (name the unit in the header, yaw_deg or yaw_rad, to "
            "say otherwise)", path, lo, hi,
        )  # fmt: skip
        return "rad"
    raise InputError(
        path, f"yaw values {lo:.2f} to {hi:.2f} could be degrees or radians (the drive does "
        "not turn enough to tell); name the unit in the header: yaw_deg or yaw_rad",
    )  # fmt: skip
