"""Navigation records as RINEX 2, 3 and 4 share them: the numeric fields of a record, its
checks, and the Kepler and GLONASS tables built from the rows (no I/O)."""

from __future__ import annotations

import numpy as np

from fgnss.gnss.ephemeris_types import (
    KEPLER_FIELDS,
    KEPLER_REQUIRED,
    GlonassEphemerides,
    KeplerEphemerides,
)
from fgnss.gnss.files import rinex_float
from fgnss.gnss.time import (
    NS_PER_S,
    SECONDS_PER_WEEK,
    bdt_to_gpst_ns,
    calendar_to_gpst_ns,
    from_week_tow,
    leap_seconds_at_utc,
    ns_to_datetime,
)

_NAN = float("nan")


def record_values(line: str, first: bool, rnx3: bool) -> list[str]:
    """The 19-column numeric fields of a navigation record line."""
    start = (23 if rnx3 else 22) if first else (4 if rnx3 else 3)
    n = 3 if first else 4
    return [line[start + 19 * k : start + 19 * k + 19] for k in range(n)]


class NavCorrupt(Exception):
    def __init__(self, msg: str, field: int = 0) -> None:
        super().__init__(msg)
        self.field = field  # the record's field index (3 on its first line, then 4 a line)


def nav_numbers(fields: list[str], what: str) -> list[float]:
    out = []
    for k, s in enumerate(fields):
        try:
            out.append(rinex_float(s))
        except ValueError as err:
            raise NavCorrupt(f"{what}: field {k} {s.strip()!r} is not a number", k) from err
    return out


Epoch = tuple[int, int, int, int, int, float]  # a record's date: y, m, d, h, min, s
KepRow = tuple[str, int, int, int, int, list[float]]  # sys, prn, toc GPST ns, line, 0, values
GloRow = tuple[int, int, int, list[float]]  # prn, toc UTC ns, line, values


class NavRecordError(Exception):
    """One navigation record that cannot be read (the reader skips it, or raises in strict);
    `line_offset`: the damaged line's offset from the record's first line."""

    def __init__(self, msg: str, line_offset: int = 0) -> None:
        super().__init__(msg)
        self.line_offset = line_offset


def parse_record(rec: list[str], sys: str, rnx3: bool) -> tuple[str, int, Epoch, list[float]]:
    """Satellite, PRN, epoch (y, m, d, h, min, s) and numeric fields of one ephemeris record
    in the RINEX 2/3 layout (RINEX 4's `> EPH` bodies have the RINEX 3 layout)."""
    line = rec[0]
    try:
        if rnx3:
            prn = int(line[1:3])
            ep: Epoch = (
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
        raise NavRecordError(f"unreadable record start {line[:23].rstrip()!r}") from err
    name = record_name(sys, prn, ep)
    fields_ = record_values(rec[0], True, rnx3)
    for extra in rec[1:]:
        fields_ += record_values(extra, False, rnx3)
    try:
        return sys, prn, ep, nav_numbers(fields_, name)
    except NavCorrupt as err:
        raise NavRecordError(str(err), 0 if err.field < 3 else 1 + (err.field - 3) // 4) from err


def record_name(sys: str, prn: int, ep: Epoch) -> str:
    return f"{sys}{prn:02d} {ep[0]:04d}-{ep[1]:02d}-{ep[2]:02d} {ep[3]:02d}:{ep[4]:02d}"


def legacy_row(
    sys: str, prn: int, ep: Epoch, vals: list[float], line_no: int
) -> tuple[str, KepRow | GloRow]:
    """A checked row of the Kepler ("K") or GLONASS ("R") table from one record's fields."""
    name = record_name(sys, prn, ep)
    if sys == "R":
        if len(vals) < 15 or any(np.isnan(vals[k]) for k in (0, 1, 3, 4, 7, 8, 11, 12)):
            raise NavRecordError(f"{name}: incomplete GLONASS record")
    else:
        vals = vals + [_NAN] * (len(KEPLER_FIELDS) - len(vals))
        missing = [
            f for k, f in enumerate(KEPLER_FIELDS) if f in KEPLER_REQUIRED and np.isnan(vals[k])
        ]
        if missing:
            raise NavRecordError(f"{name}: missing field(s) {', '.join(missing)}")
        if vals[10] <= 0 or not (0 <= vals[8] < 1):
            raise NavRecordError(f"{name}: sqrtA={vals[10]} or e={vals[8]} out of range")
    try:
        toc = calendar_to_gpst_ns(*ep)
    except ValueError as err:
        raise NavRecordError(f"{name}: impossible record date ({err})") from err
    if sys == "R":
        return "R", (prn, toc, line_no, vals)
    return "K", (sys, prn, toc, line_no, 0, vals)


def build_kepler(rows: list[KepRow]) -> KeplerEphemerides:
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


def build_glonass(rows: list[GloRow]) -> GlonassEphemerides:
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
