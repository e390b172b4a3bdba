"""RINEX 2.10/2.11 and 3.02-3.05 navigation reader.

Written for speed (one pass over the lines, fixed-column slicing) and for clear errors:
every problem names the file and the 1-based line. A damaged record is skipped with a warning
naming its line (`strict` makes it an error); the ephemerides read are checked for sanity
(`check_ephemerides`).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import RinexError
from fgnss.gnss.ephemeris import check_ephemerides
from fgnss.gnss.ephemeris_types import (
    KEPLER_FIELDS,
    KEPLER_REQUIRED,
    GlonassEphemerides,
    KeplerEphemerides,
    NavData,
)
from fgnss.gnss.files import rinex_float, rinex_lines, rinex_version
from fgnss.gnss.time import (
    NS_PER_S,
    SECONDS_PER_WEEK,
    bdt_to_gpst_ns,
    calendar_to_gpst_ns,
    from_week_tow,
    leap_seconds_at_utc,
    ns_to_datetime,
)

log = logging.getLogger(__name__)

_NAN = float("nan")
_RNX2_EPOCH = re.compile(r"^ [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d\.\d{7}  [0-6][ \d]{3}")


# ---------------------------------------------------------------------------------------------
# navigation files
# ---------------------------------------------------------------------------------------------


@dataclass
class _NavHeader:
    version: float
    system: str
    iono: dict[str, npt.NDArray[np.float64]]
    iono_source: dict[str, str]
    leap_seconds: int | None
    end: int


def _parse_nav_header(path: Path, lines: list[str]) -> _NavHeader:
    version, ftype, sys3 = rinex_version(path, lines)
    if version < 3:
        system = {"N": "G", "G": "R", "H": "S", "E": "E", "C": "C", "J": "J"}.get(ftype, "")
        if not system:
            raise RinexError(path, f"file type {ftype!r} is not a navigation file", 1)
    else:
        if ftype != "N":
            raise RinexError(path, f"file type {ftype!r} is not a navigation file ('N')", 1)
        system = sys3.strip() or "M"
    iono: dict[str, npt.NDArray[np.float64]] = {}
    where: dict[str, str] = {}
    alpha: list[float] = []
    beta: list[float] = []
    alpha_line = 0
    leap = None
    for i, line in enumerate(lines[1:], start=2):
        label = line[60:].strip()
        try:
            if label == "END OF HEADER":
                if alpha and beta:
                    iono["GPS"] = np.array(alpha + beta)
                    where["GPS"] = f"{path}:{alpha_line}: header ION ALPHA/BETA"
                return _NavHeader(version, system, iono, where, leap, i)
            if label == "ION ALPHA":
                alpha_line = i
                alpha = [rinex_float(line[2 + 12 * k : 14 + 12 * k]) for k in range(4)]
            elif label == "ION BETA":
                beta = [rinex_float(line[2 + 12 * k : 14 + 12 * k]) for k in range(4)]
            elif label == "IONOSPHERIC CORR":
                kind = line[:4].strip()
                vals = [rinex_float(line[5 + 12 * k : 17 + 12 * k]) for k in range(4)]
                model = {
                    "GPSA": "GPS",
                    "GPSB": "GPS",
                    "BDSA": "BDS",
                    "BDSB": "BDS",
                    "QZSA": "QZS",
                    "QZSB": "QZS",
                    "GAL": "GAL",
                }.get(kind)
                if model:
                    where[model] = f"{path}:{i}: header IONOSPHERIC CORR {kind}"
                if model == "GAL":
                    iono["GAL"] = np.array(vals[:3])
                elif model:
                    cur = iono.get(model, np.zeros(8))
                    if kind.endswith("A"):
                        cur[:4] = vals
                    else:
                        cur[4:] = vals
                    iono[model] = cur
            elif label == "LEAP SECONDS" and system in ("G", "M", "R", "E", "J"):
                leap = int(line[:6])
        except ValueError as err:
            raise RinexError(path, f"bad '{label}' header record: {err}", i) from err
    raise RinexError(path, "no 'END OF HEADER' record", len(lines))


def _record_values(line: str, first: bool, rnx3: bool) -> list[str]:
    """The 19-column numeric fields of a navigation record line."""
    start = (23 if rnx3 else 22) if first else (4 if rnx3 else 3)
    n = 3 if first else 4
    return [line[start + 19 * k : start + 19 * k + 19] for k in range(n)]


class _NavCorrupt(Exception):
    pass


def _nav_numbers(fields: list[str], what: str) -> list[float]:
    out = []
    for k, s in enumerate(fields):
        try:
            out.append(rinex_float(s))
        except ValueError as err:
            raise _NavCorrupt(f"{what}: field {k} {s.strip()!r} is not a number") from err
    return out


def read_nav(path: str | Path, strict: bool = False) -> NavData:
    """Read a RINEX 2.1x (GPS or GLONASS) or 3.0x (any system, mixed) navigation file.

    A record with a corrupt field is skipped with a warning naming the file and line (it is an
    error with `strict=True`). Records of SBAS and IRNSS are read past.
    """
    p = Path(path)
    lines = rinex_lines(p)
    hdr = _parse_nav_header(p, lines)
    rnx3 = hdr.version >= 3
    kep_rows: list[tuple[str, int, int, int, int, list[float]]] = []
    glo_rows: list[tuple[int, int, int, list[float]]] = []
    warnings: list[str] = []
    n = len(lines)
    i = hdr.end
    while i < n:
        line = lines[i]
        if not line.strip():
            i += 1
            continue
        start = i
        if rnx3:
            sys = line[0]
            j = i + 1
            while j < n and (lines[j][:1] == " " or not lines[j].strip()):
                j += 1
        else:
            sys = hdr.system
            j = i + (4 if sys in ("R", "S") else 8)
        rec = lines[i:j]
        i = j
        if sys in ("S", "I"):
            continue
        try:
            if rnx3:
                prn = int(line[1:3])
                ep = (
                    int(line[4:8]),
                    int(line[9:11]),
                    int(line[12:14]),
                    int(line[15:17]),
                    int(line[18:20]),
                    float(line[21:23]),
                )
            else:
                prn = int(line[0:2])
                yy = int(line[3:5])
                ep = (
                    yy + (1900 if yy >= 80 else 2000),
                    int(line[6:8]),
                    int(line[9:11]),
                    int(line[12:14]),
                    int(line[15:17]),
                    float(line[17:22]),
                )
        except ValueError as err:
            msg = f"unreadable record start {line[:23].rstrip()!r}"
            if strict:
                raise RinexError(p, msg, start + 1) from err
            warnings.append(f"{p}:{start + 1}: {msg}; record skipped")
            continue
        name = f"{sys}{prn:02d} {ep[0]:04d}-{ep[1]:02d}-{ep[2]:02d} {ep[3]:02d}:{ep[4]:02d}"
        fields_ = _record_values(rec[0], True, rnx3)
        for extra in rec[1:]:
            fields_ += _record_values(extra, False, rnx3)
        try:
            vals = _nav_numbers(fields_, name)
            if sys == "R":
                need = 15
                if len(vals) < need or any(np.isnan(vals[k]) for k in (0, 1, 3, 4, 7, 8, 11, 12)):
                    raise _NavCorrupt(f"{name}: incomplete GLONASS record")
            elif sys in ("G", "E", "C", "J"):
                vals += [_NAN] * (len(KEPLER_FIELDS) - len(vals))
                missing = [
                    f
                    for k, f in enumerate(KEPLER_FIELDS)
                    if f in KEPLER_REQUIRED and np.isnan(vals[k])
                ]
                if missing:
                    raise _NavCorrupt(f"{name}: missing field(s) {', '.join(missing)}")
                if vals[10] <= 0 or not (0 <= vals[8] < 1):
                    raise _NavCorrupt(f"{name}: sqrtA={vals[10]} or e={vals[8]} out of range")
            else:
                continue
        except _NavCorrupt as err:
            if strict:
                raise RinexError(p, str(err), start + 1) from err
            warnings.append(f"{p}:{start + 1}: {err}; record skipped")
            continue
        try:
            toc = calendar_to_gpst_ns(*ep)
        except ValueError as err:
            msg = f"{name}: impossible record date ({err})"
            if strict:
                raise RinexError(p, msg, start + 1) from err
            warnings.append(f"{p}:{start + 1}: {msg}; record skipped")
            continue
        if sys == "R":
            glo_rows.append((prn, toc, start + 1, vals))
        else:
            kep_rows.append((sys, prn, toc, start + 1, 0, vals))
    nav = check_ephemerides(
        NavData(
            kepler=_build_kepler(kep_rows),
            glonass=_build_glonass(glo_rows),
            iono=hdr.iono,
            leap_seconds=hdr.leap_seconds,
            sources=[p],
            warnings=warnings,
            iono_source=hdr.iono_source,
        )
    )
    if strict and len(nav.warnings) > len(warnings):
        raise RinexError(p, nav.warnings[len(warnings)].split(": ", 1)[-1])
    for w in nav.warnings:
        log.warning(w)
    if len(nav.kepler) == 0 and len(nav.glonass) == 0:
        raise RinexError(p, "no usable ephemeris records", hdr.end + 1)
    return nav


def _build_kepler(rows: list[tuple[str, int, int, int, int, list[float]]]) -> KeplerEphemerides:
    if not rows:
        return KeplerEphemerides.empty()
    sys = np.array([r[0] for r in rows], dtype="<U1")
    prn = np.array([r[1] for r in rows], dtype=np.int16)
    toc = np.array([r[2] for r in rows], dtype=np.int64)
    line = np.array([r[3] for r in rows], dtype=np.int32)
    mat = np.array([r[5][: len(KEPLER_FIELDS)] for r in rows], dtype=np.float64)
    values = {k: mat[:, c] for c, k in enumerate(KEPLER_FIELDS)}
    for k in ("af2", "l2p", "codes", "sva_m", "svh", "tgd1_s", "tgd2_s", "ttr_s", "fit"):
        values[k] = np.nan_to_num(values[k], nan=0.0)
    is_bds = sys == "C"
    toc = np.where(is_bds, bdt_to_gpst_ns(toc), toc)  # BeiDou epochs are in BDT
    week = values["week"].astype(np.int64)
    toe = from_week_tow(week, values["toes"])
    toe = np.where(is_bds, bdt_to_gpst_ns(from_week_tow(week + 1356, values["toes"])), toe)
    # Galileo weeks are aligned with GPS weeks in RINEX; adjust every toe to lie within half a
    # week of toc (as receivers and RTKLIB do) to undo week-number ambiguities.
    half = SECONDS_PER_WEEK * NS_PER_S // 2
    week_ns = SECONDS_PER_WEEK * NS_PER_S
    toe = np.where(toe - toc > half, toe - week_ns, toe)
    toe = np.where(toc - toe > half, toe + week_ns, toe)
    return KeplerEphemerides(sys=sys, prn=prn, toc_ns=toc, toe_ns=toe, line=line, values=values)


def _build_glonass(rows: list[tuple[int, int, int, list[float]]]) -> GlonassEphemerides:
    if not rows:
        return GlonassEphemerides.empty()
    mat = np.array([r[3][:15] for r in rows], dtype=np.float64)
    toc_utc = np.array([r[1] for r in rows], dtype=np.int64)
    # GLONASS epochs are UTC(SU) + 3 h in the message, UTC in RINEX: GPST = UTC + leap seconds
    leaps = np.array([leap_seconds_at_utc(ns_to_datetime(int(t))) for t in toc_utc])
    return GlonassEphemerides(
        prn=np.array([r[0] for r in rows], dtype=np.int16),
        toe_ns=toc_utc + leaps.astype(np.int64) * NS_PER_S,
        line=np.array([r[2] for r in rows], dtype=np.int32),
        taun_s=-mat[:, 0],
        gamn=mat[:, 1],
        pos_m=mat[:, [3, 7, 11]] * 1e3,
        vel_mps=mat[:, [4, 8, 12]] * 1e3,
        acc_mps2=mat[:, [5, 9, 13]] * 1e3,
        svh=np.nan_to_num(mat[:, 6]),
        freq_num=np.nan_to_num(mat[:, 10]).astype(np.int16),
        age_d=np.nan_to_num(mat[:, 14]),
    )


def read_navs(paths: list[str | Path], strict: bool = False) -> NavData:
    """Read and merge several navigation files."""
    return NavData.merge([read_nav(p, strict=strict) for p in paths])
