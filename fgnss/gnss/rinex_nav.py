"""RINEX 2.10/2.11, 3.02-3.05 and (through `rinex_nav4`) 4.00-4.02 navigation reader.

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
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.files import rinex_float, rinex_lines, rinex_version
from fgnss.gnss.rinex_nav4 import read_nav4_body
from fgnss.gnss.rinex_nav_records import (
    GloRow,
    KepRow,
    NavRecordError,
    build_glonass,
    build_kepler,
    legacy_row,
    parse_record,
)

log = logging.getLogger(__name__)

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


def read_nav(path: str | Path, strict: bool = False) -> NavData:
    """Read a RINEX 2.1x (GPS or GLONASS), 3.0x or 4.0x (any system, mixed) navigation file.

    A record with a corrupt field is skipped with a warning naming the file and line (it is an
    error with `strict=True`). Records of SBAS and IRNSS are read past (counted in
    `NavData.skipped`); RINEX 4 files are read by `fgnss.gnss.rinex_nav4`.
    """
    p = Path(path)
    lines = rinex_lines(p)
    hdr = _parse_nav_header(p, lines)
    if hdr.version >= 4:
        body = read_nav4_body(p, lines, hdr.end, strict)
        nav = NavData(
            kepler=build_kepler(body.kepler),
            glonass=build_glonass(body.glonass),
            iono={},
            leap_seconds=hdr.leap_seconds,
            sources=[p],
            warnings=body.warnings,
            iono_records=body.iono_records,
            modern=body.modern,
            counts=body.counts,
            skipped=body.skipped,
        )
        return _checked(p, nav, strict, len(body.warnings), hdr.end)
    rnx3 = hdr.version >= 3
    kep_rows: list[KepRow] = []
    glo_rows: list[GloRow] = []
    warnings: list[str] = []
    skipped: dict[str, int] = {}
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
        if sys not in ("G", "E", "C", "J", "R"):
            skipped[f"EPH {sys}"] = skipped.get(f"EPH {sys}", 0) + 1
            continue
        try:
            _s, prn, ep, vals = parse_record(rec, sys, rnx3)
            kind, row = legacy_row(sys, prn, ep, vals, start + 1)
        except NavRecordError as err:
            at = start + 1 + err.line_offset
            if strict:
                raise RinexError(p, str(err), at) from err
            warnings.append(f"{p}:{at}: {err}; record skipped")
            continue
        if kind == "R":
            glo_rows.append(row)  # type: ignore[arg-type]
        else:
            kep_rows.append(row)  # type: ignore[arg-type]
    nav = NavData(
        kepler=build_kepler(kep_rows),
        glonass=build_glonass(glo_rows),
        iono=hdr.iono,
        leap_seconds=hdr.leap_seconds,
        sources=[p],
        warnings=warnings,
        iono_source=hdr.iono_source,
        skipped=skipped,
    )
    return _checked(p, nav, strict, len(warnings), hdr.end)


def _checked(p: Path, nav: NavData, strict: bool, n_read_warnings: int, end: int) -> NavData:
    """`nav` after `check_ephemerides`, its warnings logged; no usable record is an error."""
    nav = check_ephemerides(nav)
    if strict and len(nav.warnings) > n_read_warnings:
        raise RinexError(p, nav.warnings[n_read_warnings].split(": ", 1)[-1])
    for w in nav.warnings:
        log.warning(w)
    if len(nav.kepler) == 0 and len(nav.glonass) == 0:
        raise RinexError(p, "no usable ephemeris records", end + 1)
    return nav


def read_navs(paths: list[str | Path], strict: bool = False) -> NavData:
    """Read and merge several navigation files."""
    return NavData.merge([read_nav(p, strict=strict) for p in paths])
