"""Ground truth: UrbanNav/GraphGNSSLib `week,SOW,lat,lon,h`, static `SOW,lat,lon`, the labelled
`gps_week,tow_s,lat_deg,lon_deg,h_m` form, or one static point (ECEF or geodetic)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError, TruthError
from fgnss.gnss.files import require_text
from fgnss.gnss.frames import ecef_to_geodetic
from fgnss.gnss.time import NS_PER_S, SECONDS_PER_WEEK, from_week_tow

FloatArray = npt.NDArray[np.float64]

LAYOUTS = (
    "'week,SOW,lat,lon,h' (UrbanNav groundTruth_TST.csv)",
    "'SOW,lat,lon' (static, horizontal only)",
    "'gps_week,tow_s,lat_deg,lon_deg,h_m' with that header",
)


@dataclass
class Truth:
    """Reference positions: `t_ns` None for a single static point. `h_m` NaN = no height."""

    t_ns: npt.NDArray[np.int64] | None
    llh: FloatArray  # (N, 3) lat_deg, lon_deg, h_m
    source: str
    week_from_drive: bool = False  # SOW-only files: week resolved from the drive's epochs

    @property
    def has_height(self) -> bool:
        return bool(np.all(np.isfinite(self.llh[:, 2])))

    def resolve_week(self, drive_t_ns: npt.NDArray[np.int64]) -> Truth:
        """Place SOW-only truth in the GPS week of the drive (nearest to its first epoch)."""
        if not self.week_from_drive or self.t_ns is None or drive_t_ns.size == 0:
            return self
        week_ns = SECONDS_PER_WEEK * NS_PER_S
        t0 = int(drive_t_ns[0])
        base = (t0 // week_ns) * week_ns
        t = self.t_ns + base
        t = np.where(t - t0 > week_ns // 2, t - week_ns, t)
        t = np.where(t0 - t > week_ns // 2, t + week_ns, t)
        return Truth(t, self.llh, self.source, False)

    def at(self, t_ns: npt.NDArray[np.int64], max_gap_s: float = 1.5) -> FloatArray:
        """Truth (E, 3) at epoch times: linear interpolation, NaN outside or across gaps."""
        n = t_ns.shape[0]
        if self.t_ns is None:
            return np.broadcast_to(self.llh[0], (n, 3)).copy()
        tt = self.t_ns
        out = np.full((n, 3), np.nan)
        if tt.size == 0:
            return out
        j = np.searchsorted(tt, t_ns, side="right")
        lo = np.clip(j - 1, 0, tt.size - 1)
        hi = np.clip(j, 0, tt.size - 1)
        t_lo = tt[lo].astype(np.float64)
        t_hi = tt[hi].astype(np.float64)
        tq = t_ns.astype(np.float64)
        gap_ns = max_gap_s * NS_PER_S
        exact = np.abs(tq - t_lo) < 1e6  # within 1 ms of a sample
        inside = (tq >= t_lo) & (tq <= t_hi) & (t_hi - t_lo <= gap_ns) & (hi > lo)
        w = np.where(inside, (tq - t_lo) / np.where(t_hi > t_lo, t_hi - t_lo, 1.0), 0.0)
        interp = self.llh[lo] + (self.llh[hi] - self.llh[lo]) * w[:, None]
        out[inside] = interp[inside]
        out[exact] = self.llh[lo][exact]
        return out


def static_truth_ecef(xyz: tuple[float, float, float]) -> Truth:
    r = float(np.linalg.norm(xyz))
    if not np.isfinite(r) or not 6.2e6 <= r <= 6.6e6:
        raise TruthError(
            None, f"--truth-ecef {xyz}: {r:.0f} m from the Earth's centre, not on the ground"
        )
    llh = ecef_to_geodetic(np.array(xyz, dtype=np.float64))
    return Truth(None, llh[None, :], "static ECEF")


def static_truth_llh(llh: tuple[float, ...]) -> Truth:
    v = list(llh) + [np.nan] * (3 - len(llh))
    lat, lon, h = v[:3]
    if not (np.isfinite(lat) and abs(lat) <= 90 and np.isfinite(lon) and abs(lon) <= 180):
        raise TruthError(None, f"--truth-llh {llh}: latitude within ±90, longitude within ±180")
    if (np.isfinite(h) and not -1000.0 <= h <= 100_000.0) or np.isinf(h):
        raise TruthError(None, f"--truth-llh {llh}: height {h} m out of range (-1 km .. 100 km)")
    return Truth(None, np.array([v[:3]], dtype=np.float64), "static geodetic")


def _check_seconds(p: Path, tow_s: npt.NDArray[np.float64], what: str) -> None:
    """Seconds of week must lie in [0, 604800]; milliseconds are named as such."""
    top = float(np.nanmax(tow_s)) if tow_s.size else 0.0
    if top > SECONDS_PER_WEEK or float(np.nanmin(tow_s)) < 0:
        hint = (
            " (milliseconds? seconds of week are expected)"
            if top / 1000 <= SECONDS_PER_WEEK
            else ""
        )
        raise TruthError(p, f"{what} runs to {top:.0f}, beyond a week's 604800 s{hint}")


def parse_triplet(text: str, what: str) -> tuple[float, ...]:
    """'X,Y,Z' (or 'LAT,LON[,H]') to floats, with an error that names the option."""
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError as err:
        raise TruthError(None, f"{what} {text!r}: expected comma-separated numbers") from err
    if what == "--truth-ecef" and len(vals) != 3:
        raise TruthError(None, f"{what} {text!r}: expected X,Y,Z in metres")
    if what == "--truth-llh" and len(vals) not in (2, 3):
        raise TruthError(None, f"{what} {text!r}: expected LAT,LON[,H] in degrees and metres")
    return vals


def read_truth(path: str | Path) -> Truth:
    """Read a truth file in one of the accepted layouts (detected from its content)."""
    p = Path(path)
    try:
        require_text(p, "a truth file")
    except InputError as err:
        raise TruthError(p, err.message) from err
    try:
        text = p.read_text(errors="replace")
    except OSError as err:
        raise TruthError(p, f"cannot read truth file: {err.strerror}") from err
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    lines = [(i, ln) for i, ln in lines if not ln.startswith(("#", "%"))]
    if not lines:
        raise TruthError(p, "truth file is empty")
    head_text = [ln.lower() for _, ln in lines[:30]]
    if not head_text[0].startswith("gps_week") and any(
        "lat" in h and "lon" in h for h in head_text
    ):
        return read_span_truth(p)  # NovAtel SPAN / UrbanNav text export (DMS latitude/longitude)
    header: list[str] | None = None
    if any(c.isalpha() for c in lines[0][1].replace("e-", "").replace("E-", "")):
        header = [h.strip().lower() for h in lines[0][1].replace(";", ",").split(",")]
        lines = lines[1:]
    rows = []
    for i, ln in lines:
        parts = ln.replace(";", ",").replace("\t", ",").split(",")
        if len(parts) == 1:
            parts = ln.split()
        try:
            rows.append([float(x) for x in parts if x.strip() != ""])
        except ValueError as err:
            raise TruthError(p, f"not a number in {ln[:60]!r}", i) from err
    for (i, _), r in zip(lines, rows, strict=True):
        if len(r) != len(rows[0]):
            raise TruthError(
                p, f"row has {len(r)} columns, the first has {len(rows[0])}: mixed layouts?", i
            )
    a = np.array(rows, dtype=np.float64)
    ncol = a.shape[1]
    if header is not None:
        want = ["gps_week", "tow_s", "lat_deg", "lon_deg", "h_m"]
        if header[:5] != want:
            raise TruthError(
                p,
                f"header {','.join(header)!r} is not a known truth layout; accepted: "
                + "; ".join(LAYOUTS),
                lines[0][0] - 1 if lines else 1,
            )
        _check_seconds(p, a[:, 1], "tow_s")
        t = from_week_tow(a[:, 0].astype(np.int64), a[:, 1])
        return _checked(p, Truth(t, a[:, 2:5], str(p)))
    if ncol == 5 and np.all(a[:, 0] == np.round(a[:, 0])) and np.all(a[:, 0] > 100):
        _check_seconds(p, a[:, 1], "the seconds-of-week column")
        t = from_week_tow(a[:, 0].astype(np.int64), a[:, 1])
        return _checked(p, Truth(t, a[:, 2:5], str(p)))
    if ncol in (3, 4):
        _check_seconds(p, a[:, 0], "the seconds-of-week column")
        h = a[:, 3] if ncol == 4 else np.full(a.shape[0], np.nan)
        t = np.round(a[:, 0] * NS_PER_S).astype(np.int64)
        return _checked(p, Truth(t, np.column_stack([a[:, 1], a[:, 2], h]), str(p), True))
    raise TruthError(
        p, f"{ncol} columns do not match a known truth layout; accepted: " + "; ".join(LAYOUTS), 1
    )


def _checked(p: Path, t: Truth) -> Truth:
    lat, lon = t.llh[:, 0], t.llh[:, 1]
    if np.any(np.abs(lat) > 90) or np.any(np.abs(lon) > 360):
        raise TruthError(p, "latitude/longitude out of range: columns in another order?")
    if t.t_ns is not None and np.any(np.diff(t.t_ns) < 0):
        order = np.argsort(t.t_ns, kind="stable")
        return Truth(t.t_ns[order], t.llh[order], t.source, t.week_from_drive)
    return t


_DMS = re.compile(r"^\s*(-?\d+)\s+(\d+)\s+(\d+(?:\.\d*)?)\s*$")


def dms_to_deg(text: str) -> float:
    """'22 18 4.3406' (deg min sec, sign on degrees) to decimal degrees."""
    m = _DMS.match(text)
    if m is None:
        return float(text)
    d, mi, s = float(m.group(1)), float(m.group(2)), float(m.group(3))
    sign = -1.0 if m.group(1).startswith("-") else 1.0
    return sign * (abs(d) + mi / 60.0 + s / 3600.0)


def read_span_truth(path: str | Path) -> Truth:
    """NovAtel SPAN / Inertial Explorer text export as UrbanNav ships it: rows with GPS week,
    GPS seconds, latitude and longitude in 'deg min sec' and ellipsoidal height; columns found
    from the header line (names containing week, gps time/seconds, lat, lon/long, h-ell/height)."""
    p = Path(path)
    try:
        lines = p.read_text(errors="replace").splitlines()
    except OSError as err:
        raise TruthError(p, f"cannot read: {err.strerror}") from err
    hdr_i = next(
        (
            i
            for i, ln in enumerate(lines)
            if re.search(r"lat", ln, re.I) and re.search(r"lon", ln, re.I)
        ),
        None,
    )
    if hdr_i is None:
        raise TruthError(p, "no header line naming latitude and longitude columns")
    sep = "," if "," in lines[hdr_i] else None
    names = [
        h.strip().lower()
        for h in (lines[hdr_i].split(sep) if sep else re.split(r"\s{2,}", lines[hdr_i].strip()))
    ]

    def col(*keys: str) -> int:
        for k in keys:
            for i, n in enumerate(names):
                if k in n:
                    return i
        raise TruthError(p, f"no column named like {keys[0]!r} in the header", hdr_i + 1)

    c_week, c_sow = col("week"), col("gpstime", "gps time", "seconds", "sow")
    c_lat, c_lon, c_h = col("lat"), col("lon"), col("h-ell", "height", "hgt", "alt")
    t, llh = [], []
    for i, ln in enumerate(lines[hdr_i + 1 :], start=hdr_i + 2):
        if not ln.strip() or ln.lstrip().startswith(("#", "(")):
            continue
        parts = [x.strip() for x in (ln.split(sep) if sep else re.split(r"\s{2,}|\t", ln.strip()))]
        if len(parts) < len(names):
            continue
        try:
            t.append(int(from_week_tow(int(float(parts[c_week])), float(parts[c_sow]))))
            llh.append([dms_to_deg(parts[c_lat]), dms_to_deg(parts[c_lon]), float(parts[c_h])])
        except ValueError as err:
            raise TruthError(p, f"unreadable row {ln[:60]!r}", i) from err
    if not t:
        raise TruthError(p, "no data rows after the header", hdr_i + 1)
    return Truth(np.array(t, dtype=np.int64), np.array(llh), str(p))
