"""RINEX 4.00-4.02 navigation bodies: `> EPH`, `> STO`, `> EOP` and `> ION` records (no I/O:
the lines come from `fgnss.gnss.rinex_nav.read_nav`).

Which message serves which signal (docs/gnss.md, "RINEX 4 navigation"):
- GPS and QZSS LNAV, Galileo I/NAV and F/NAV, BeiDou D1 and D2, GLONASS FDMA: in the
  positioning tables (`NavData.kepler`, `.glonass`). They serve the signals fgnss models: GPS
  and QZSS L1 C/A (and L2/L5 codes through TGD), Galileo E1/E5b from I/NAV and E5a from F/NAV
  (the selection picks by the tracked signal), BeiDou B1I/B2I/B3I.
- GPS and QZSS CNAV and CNAV-2, BeiDou B-CNAV1 and B-CNAV2: read, checked and kept in
  `NavData.modern` (their orbits computable, with Adot and delta-n-dot) but not used for
  positioning: their clocks go with ISCs of the modernised signals (L2C, L5, L1C, B1C, B2a).
- SBAS, NavIC, BeiDou B-CNAV3 and any other message, `> STO` and `> EOP`: counted in
  `NavData.skipped`.
- `> ION`: Klobuchar of GPS LNAV/CNAV ("GPS"), QZSS ("QZS") and BeiDou D1/D2 ("BDS"), used
  at the drive's time (`NavData.at`); Galileo NeQuick-G ("GAL") and BeiDou-3 BDGIM ("BDGIM")
  kept and named in a warning where they are all there is (fgnss models neither); NavIC's
  skipped.
A damaged record is skipped with a warning naming file and line (an error when `strict`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import RinexError
from fgnss.gnss.ephemeris import check_ephemerides
from fgnss.gnss.ephemeris_types import (
    KEPLER_FIELDS,
    GlonassEphemerides,
    KeplerEphemerides,
    NavData,
)
from fgnss.gnss.rinex_nav_records import (
    GloRow,
    KepRow,
    NavCorrupt,
    NavRecordError,
    build_kepler,
    legacy_row,
    nav_numbers,
    parse_record,
    record_name,
    record_values,
)
from fgnss.gnss.time import NS_PER_S, SECONDS_PER_WEEK, bdt_to_gpst_ns, calendar_to_gpst_ns

LEGACY = {("G", "LNAV"), ("J", "LNAV"), ("E", "INAV"), ("E", "FNAV"), ("C", "D1"), ("C", "D2"),
          ("R", "FDMA")}  # fmt: skip
MODERN = {("G", "CNAV"), ("G", "CNV2"), ("J", "CNAV"), ("J", "CNV2"), ("C", "CNV1"),
          ("C", "CNV2")}  # fmt: skip
ION_MODEL = {("G", "LNAV"): "GPS", ("G", "CNVX"): "GPS", ("J", "LNAV"): "QZS",
             ("J", "CNVX"): "QZS", ("C", "D1D2"): "BDS", ("C", "CNVX"): "BDGIM",
             ("E", "IFNV"): "GAL"}  # fmt: skip
ION_LENGTH = {"GPS": 8, "QZS": 8, "BDS": 8, "BDGIM": 9, "GAL": 3}
# Galileo data-source bits a record's message type implies when a writer left them zero
GAL_SOURCE_BITS = {"INAV": 0b101 | 1 << 9, "FNAV": 0b010 | 1 << 8}
_ORBIT_COLUMNS = (("af0", 0), ("af1", 1), ("af2", 2), ("crs", 4), ("deln", 5), ("m0", 6),
                  ("cuc", 7), ("e", 8), ("cus", 9), ("sqrta", 10), ("cic", 12), ("omg0", 13),
                  ("cis", 14), ("i0", 15), ("crc", 16), ("omg", 17), ("omgd", 18),
                  ("idot", 19))  # fmt: skip
_BDT_WEEK0 = 1356  # GPS week of BDT's epoch (2006-01-01)


@dataclass
class Nav4Body:
    kepler: list[KepRow] = field(default_factory=list)
    glonass: list[GloRow] = field(default_factory=list)
    modern: dict[str, KeplerEphemerides] = field(default_factory=dict)
    iono_records: list[tuple[str, int, npt.NDArray[np.float64], str]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _count(d: dict[str, int], key: str) -> None:
    d[key] = d.get(key, 0) + 1


def modern_fields(sys: str, msg: str, vals: list[float]) -> tuple[list[float], float, float]:
    """A CNAV-family record's fields in `KEPLER_FIELDS` order (toes and week filled by the
    caller), with Adot (m/s) and delta-n-dot (rad/s^2). RINEX 4.00 tables A32-A35 / A37-A38:
    GPS/QZSS CNAV and CNAV-2 give t_op where LNAV gives toe (toe = toc), BeiDou B-CNAV1/2
    give toe; TGD goes to tgd1_s, ISC L1C/A (GPS) or TGD B2ap (BeiDou) to tgd2_s."""
    v = vals + [float("nan")] * (40 - len(vals))
    out = dict.fromkeys(KEPLER_FIELDS, 0.0)
    for name, k in _ORBIT_COLUMNS:
        out[name] = v[k]
    if sys == "C":
        out.update(toes=v[11], svh=v[32], tgd1_s=v[29], tgd2_s=v[30], ttr_s=v[35], iode=v[38])
    else:
        out.update(svh=v[24], tgd1_s=v[25], tgd2_s=v[27], ttr_s=v[35 if msg == "CNV2" else 31])
    return [out[f] for f in KEPLER_FIELDS], v[3], v[20]


def _modern_row(
    sys: str, prn: int, ep: tuple[int, int, int, int, int, float], msg: str,
    vals: list[float], line_no: int,
) -> tuple[KepRow, float, float]:  # fmt: skip
    name = record_name(sys, prn, ep)
    row, adot, dndot = modern_fields(sys, msg, vals)
    need = [f for f, k in _ORBIT_COLUMNS if k != 2] + (["toes"] if sys == "C" else [])
    missing = [f for f in need if np.isnan(row[KEPLER_FIELDS.index(f)])]
    if missing or np.isnan(adot) or np.isnan(dndot):
        missing += [f for f, x in (("adot", adot), ("dndot", dndot)) if np.isnan(x)]
        raise NavRecordError(f"{name} {msg}: missing field(s) {', '.join(missing)}")
    try:
        toc_sys = calendar_to_gpst_ns(*ep)  # in the system's own time scale
    except ValueError as err:
        raise NavRecordError(f"{name}: impossible record date ({err})") from err
    week_ns = SECONDS_PER_WEEK * NS_PER_S
    week, sow_ns = divmod(toc_sys, week_ns)
    if sys == "C":
        week -= _BDT_WEEK0
    else:
        row[KEPLER_FIELDS.index("toes")] = sow_ns / NS_PER_S  # CNAV: toe = toc
    row[KEPLER_FIELDS.index("week")] = float(week)
    row = [0.0 if np.isnan(x) else x for x in row]
    return (sys, prn, toc_sys, line_no, 0, row), adot, dndot


def _ion_record(
    path: Path, body: list[str], line_no: int, sys: str, model: str
) -> tuple[str, int, npt.NDArray[np.float64], str]:
    first = body[0]
    try:
        ep = (int(first[4:8]), int(first[9:11]), int(first[12:14]), int(first[15:17]),
              int(first[18:20]), float(first[21:23]))  # fmt: skip
        t = calendar_to_gpst_ns(*ep)
    except ValueError as err:
        raise NavRecordError(f"ION {model}: unreadable epoch {first[:23].strip()!r}") from err
    fields_ = record_values(first, True, True)
    for extra in body[1:]:
        fields_ += record_values(extra, False, True)
    try:
        vals = nav_numbers(fields_, f"ION {model}")
    except NavCorrupt as err:
        raise NavRecordError(str(err), 0 if err.field < 3 else 1 + (err.field - 3) // 4) from err
    n = ION_LENGTH[model]
    coeffs = np.array(vals[:n], dtype=np.float64)
    if coeffs.shape[0] < n or not np.all(np.isfinite(coeffs)):
        raise NavRecordError(f"ION {model}: {n} coefficients expected")
    if sys == "C":
        t = int(bdt_to_gpst_ns(np.int64(t)))
    return model, t, coeffs, f"{path}:{line_no}: > ION {sys} record ({model})"


def read_nav4_body(path: Path, lines: list[str], start: int, strict: bool) -> Nav4Body:
    """The records after a RINEX 4 header (`start` is the first body line's index)."""
    out = Nav4Body()
    modern_rows: dict[str, list[tuple[KepRow, float, float]]] = {}
    n = len(lines)
    i = start
    while i < n:
        line = lines[i]
        if not line.strip():
            i += 1
            continue
        if not line.startswith(">"):
            out.warnings.append(f"{path}:{i + 1}: line outside any '>' record: {line[:40]!r}")
            i += 1
            continue
        j = i + 1
        while j < n and not lines[j].startswith(">"):
            j += 1
        body = [ln for ln in lines[i + 1 : j] if ln.strip()]
        head, at = line[1:].split(), i + 2
        i = j
        kind = head[0] if head else ""
        sv = head[1] if len(head) > 1 else ""
        msg = head[2] if len(head) > 2 else ""
        sys = sv[:1]
        key = f"{kind} {sys} {msg}".strip()
        try:
            if not body:
                raise NavRecordError(f"'{line.strip()}' has no data lines")
            if kind == "EPH":
                _eph(path, out, modern_rows, body, at, sys, sv, msg, key)
            elif kind == "ION" and (sys, msg) in ION_MODEL:
                out.iono_records.append(_ion_record(path, body, at, sys, ION_MODEL[(sys, msg)]))
                _count(out.counts, key)
            elif kind in ("ION", "STO", "EOP"):
                _count(out.skipped, key)
            else:
                raise NavRecordError(f"unknown record type {line.strip()!r}")
        except NavRecordError as err:
            at += err.line_offset
            if strict:
                raise RinexError(path, str(err), at) from err
            out.warnings.append(f"{path}:{at}: {err}; record skipped")
    for name, rows in modern_rows.items():
        table = build_kepler([r for r, _a, _d in rows])
        table.values["adot"] = np.array([a for _r, a, _d in rows])
        table.values["dndot"] = np.array([d for _r, _a, d in rows])
        checked = check_ephemerides(NavData(table, GlonassEphemerides.empty(), sources=[path]))
        out.warnings += checked.warnings
        out.modern[name] = checked.kepler
    return out


def _eph(
    path: Path, out: Nav4Body, modern_rows: dict[str, list[tuple[KepRow, float, float]]],
    body: list[str], at: int, sys: str, sv: str, msg: str, key: str,
) -> None:  # fmt: skip
    """One `> EPH` record into `out` (its body's first line is at `at`, 1-based)."""
    legacy, modern = (sys, msg) in LEGACY, (sys, msg) in MODERN
    if not (legacy or modern):
        _count(out.skipped, key)
        return
    if body[0][:3] != sv:
        raise NavRecordError(f"'> EPH {sv} {msg}' is followed by a record of {body[0][:3]!r}")
    _s, prn, ep, vals = parse_record(body, sys, True)
    if modern:
        modern_rows.setdefault(f"{sys} {msg}", []).append(_modern_row(sys, prn, ep, msg, vals, at))
    else:
        kind, row = legacy_row(sys, prn, ep, vals, at)
        if kind == "R":
            out.glonass.append(row)  # type: ignore[arg-type]
        else:
            krow: KepRow = row  # type: ignore[assignment]
            c = KEPLER_FIELDS.index("codes")
            src = 0 if np.isnan(krow[5][c]) else int(krow[5][c])
            if sys == "E" and not src & 0b111:
                krow[5][c] = float(src | GAL_SOURCE_BITS[msg])
            out.kepler.append(krow)
    _count(out.counts, key)
