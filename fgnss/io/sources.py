"""Small side inputs: a CSV of yaw, and NovAtel SPAN truth text with DMS latitude/longitude."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError
from fgnss.gnss.time import NS_PER_S, from_week_tow, unix_to_gpst_ns

FloatArray = npt.NDArray[np.float64]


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
    (clockwise from north, yaw = 90 deg - heading)."""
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
    if has_header and "gps_week" in head:
        t = from_week_tow(a[:, head.index("gps_week")].astype(np.int64), a[:, head.index("tow_s")])
        yaw = a[:, head.index("yaw_deg") if "yaw_deg" in head else -1]
    else:
        t = np.array([unix_to_gpst_ns(round(x * NS_PER_S)) for x in a[:, 0]], dtype=np.int64)
        yaw = a[:, 1]
    if convention == "heading":
        yaw = 90.0 - yaw
    order = np.argsort(t)
    return YawSeries(t[order], np.angle(np.exp(1j * np.radians(yaw[order]))))
