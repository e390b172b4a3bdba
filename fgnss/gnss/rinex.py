"""RINEX 2.10/2.11 and 3.02-3.05 observation and navigation readers.

Readers are written for speed (one pass over the lines, fixed-column slicing) and for clear
errors: every problem names the file and the 1-based line. Structural damage inside an
observation file (a wrong satellite count, a garbled epoch line) costs only the epoch it hits:
the reader resynchronises on the next epoch record and reports the damaged epoch in
`ObsData.epoch_status`, so a drive is never aborted by one bad record. A file that ends in the
middle of an epoch keeps the epochs before it and reports the truncation.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError, RinexError
from fgnss.gnss.ephemeris import check_ephemerides
from fgnss.gnss.ephemeris_types import (
    KEPLER_FIELDS,
    KEPLER_REQUIRED,
    GlonassEphemerides,
    KeplerEphemerides,
    NavData,
)
from fgnss.gnss.files import DESCRIPTION, rinex_bytes, sniff_bytes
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


@dataclass
class ObsHeader:
    """What fgnss uses of a RINEX observation header."""

    version: float
    system: str  # RINEX file system letter: G, R, E, C, J, M
    obs_types: dict[str, list[str]]  # per system letter, in file order
    approx_xyz_m: npt.NDArray[np.float64] | None = None
    antenna_delta_hen_m: npt.NDArray[np.float64] | None = None
    interval_s: float | None = None
    time_system: str = "GPS"
    leap_seconds: int | None = None
    marker_name: str = ""
    receiver: str = ""
    glonass_slots: dict[int, int] = field(default_factory=dict)


@dataclass
class ObsData:
    """Observations of one file: one row per (epoch, satellite), all observation types.

    `values[:, types.index("C1C")]` is the C1C column; NaN where the file has no value.
    Epoch times are the receiver time tags in GPST ns.
    """

    path: Path
    header: ObsHeader
    epoch_time_ns: npt.NDArray[np.int64]
    epoch_flag: npt.NDArray[np.int8]
    epoch_line: npt.NDArray[np.int32]
    epoch_status: list[str]  # "" when the epoch was read whole, else what went wrong
    sat_epoch: npt.NDArray[np.int32]
    sat_sys: npt.NDArray[np.str_]
    sat_prn: npt.NDArray[np.int16]
    sat_line: npt.NDArray[np.int32]
    types: list[str]
    values: npt.NDArray[np.float64]
    warnings: list[str] = field(default_factory=list)

    @property
    def n_epochs(self) -> int:
        return int(self.epoch_time_ns.shape[0])

    def epoch(self, e: int) -> ObsData:
        """Epoch `e` alone, as a one-epoch ObsData (live replay)."""
        rows = self.sat_epoch == e
        return ObsData(
            self.path,
            self.header,
            self.epoch_time_ns[e : e + 1].copy(),
            self.epoch_flag[e : e + 1].copy(),
            self.epoch_line[e : e + 1].copy(),
            self.epoch_status[e : e + 1],
            np.zeros(int(rows.sum()), dtype=np.int32),
            self.sat_sys[rows],
            self.sat_prn[rows],
            self.sat_line[rows],
            self.types,
            self.values[rows],
        )

    def column(self, obs_type: str) -> npt.NDArray[np.float64]:
        """One observation type for every row (NaN where absent)."""
        if obs_type not in self.types:
            return np.full(self.values.shape[0], np.nan)
        return self.values[:, self.types.index(obs_type)]


OUTLIER_MIN_S = 2 * 86400.0  # an epoch this far from the drive's median time (at least)


def order_epochs(obs: ObsData) -> ObsData:
    """Epochs in time order, each once, each satellite once per epoch (no I/O).

    Duplicated epochs (a time already seen) and repeated satellites in an epoch keep their
    first record; epochs out of order are sorted; an epoch dated far from all others (more
    than 2 days, or 10 interquartile spans, from the median: a 2099 time tag) gets the
    status `bad_time`. Each kind is warned about once with its count and a first line.
    """
    t = obs.epoch_time_ns
    n = t.shape[0]
    warnings = list(obs.warnings)
    name = obs.path.name

    def where(idx: npt.NDArray[np.intp]) -> str:
        ln = int(obs.epoch_line[idx[0]]) if obs.epoch_line.size else 0
        return f", first at {name}:{ln}" if ln > 0 else f", first at epoch {int(idx[0]) + 1}"

    status = list(obs.epoch_status)
    if n:
        med = float(np.median(t))
        q1, q3 = np.percentile(t.astype(np.float64), [25, 75])
        lim = max(OUTLIER_MIN_S * 1e9, 10.0 * (q3 - q1))
        far = np.flatnonzero(np.abs(t.astype(np.float64) - med) > lim)
        for e in far.tolist():
            status[e] = status[e] or f"bad_time: {name}:{int(obs.epoch_line[e])}"
        if far.size:
            warnings.append(
                f"{obs.path}: {far.size} epoch(s) dated far from the rest of the file"
                f"{where(far)}: status bad_time"
            )
    order = np.argsort(t, kind="stable")
    ts = t[order]
    dup = np.r_[False, ts[1:] == ts[:-1]]
    keep = order[~dup]
    n_back = int(np.sum(np.diff(t) < 0)) if n > 1 else 0
    # rows: drop those of dropped epochs and repeated satellites, reorder by the new epochs
    new_of_old = np.full(n, -1, dtype=np.int64)
    new_of_old[keep] = np.arange(keep.size)
    row_ep = new_of_old[obs.sat_epoch] if obs.sat_epoch.size else np.zeros(0, np.int64)
    sys_code = np.frombuffer(obs.sat_sys.astype("<U1").tobytes(), dtype=np.uint32)
    key = (row_ep * 256 + sys_code.astype(np.int64)) * 1024 + obs.sat_prn.astype(np.int64)
    rows = np.flatnonzero(row_ep >= 0)
    rows = rows[np.argsort(row_ep[rows], kind="stable")]
    _, first = np.unique(key[rows], return_index=True)
    rep = rows.size - first.size
    rows = rows[np.sort(first)]
    if not dup.any() and n_back == 0 and rep == 0:
        if len(warnings) == len(obs.warnings):
            return obs
        return dataclasses.replace(obs, epoch_status=status, warnings=warnings)
    if dup.any():
        warnings.append(
            f"{obs.path}: {int(dup.sum())} epoch(s) repeat an earlier time{where(order[dup])}; "
            "the first record of each time kept"
        )
    if n_back:
        back = np.flatnonzero(np.r_[False, np.diff(t) < 0])
        warnings.append(f"{obs.path}: {n_back} epoch(s) out of time order{where(back)}; sorted")
    if rep:
        warnings.append(f"{obs.path}: {rep} repeated satellite record(s) in an epoch dropped")
    return dataclasses.replace(
        obs,
        epoch_time_ns=t[keep],
        epoch_flag=obs.epoch_flag[keep],
        epoch_line=obs.epoch_line[keep],
        epoch_status=[status[i] for i in keep.tolist()],
        sat_epoch=row_ep[rows].astype(np.int32),
        sat_sys=obs.sat_sys[rows],
        sat_prn=obs.sat_prn[rows],
        sat_line=obs.sat_line[rows],
        values=obs.values[rows],
        warnings=warnings,
    )


def _read_lines(path: Path) -> list[str]:
    """The file's lines, decompressed first when it is gzip, .Z, bzip2, zip or Hatanaka."""
    try:
        data = rinex_bytes(path)
    except InputError as err:
        raise RinexError(path, err.message) from err
    text = data.decode("latin-1")
    del data  # a 200 MB file: the bytes go before the lines are made
    if not text or text.isspace():
        raise RinexError(path, "file is empty")
    return text.splitlines()


def _float(s: str) -> float:
    s = s.strip()
    if not s:
        return _NAN
    return float(s.replace("D", "E").replace("d", "E"))


def _version_line(path: Path, lines: list[str]) -> tuple[float, str, str]:
    first = lines[0]
    if "RINEX VERSION / TYPE" not in first:
        kind = sniff_bytes("\n".join(lines[:200]).encode("latin-1"))
        what = {"text": "a text file, not RINEX", "rinex": "not a RINEX file fgnss reads"}.get(
            kind, f"it is {DESCRIPTION[kind]}"
        )
        raise RinexError(path, f"first line is not a 'RINEX VERSION / TYPE' record: {what}", 1)
    try:
        version = float(first[:9])
    except ValueError as err:
        raise RinexError(path, f"bad RINEX version {first[:9].strip()!r}", 1) from err
    if not (2.0 <= version < 4.0):
        raise RinexError(path, f"RINEX version {version} is not supported (2.10-3.05)", 1)
    return version, first[20:21], first[40:41]


# ---------------------------------------------------------------------------------------------
# observation files
# ---------------------------------------------------------------------------------------------


def _parse_obs_header(path: Path, lines: list[str]) -> tuple[ObsHeader, int]:
    version, ftype, system = _version_line(path, lines)
    if ftype != "O":
        raise RinexError(path, f"file type {ftype!r} is not an observation file ('O')", 1)
    system = system.strip() or "G"
    hdr = ObsHeader(version=version, system=system, obs_types={})
    rnx2_types: list[str] = []
    n_rnx2 = 0
    pending_sys = ""
    pending_n = 0
    for i, line in enumerate(lines[1:], start=2):
        label = line[60:].strip()
        if label == "END OF HEADER":
            if version < 3:
                if not rnx2_types:
                    raise RinexError(path, "header has no '# / TYPES OF OBSERV' record", i)
                for s in ("G", "R", "E", "C", "J", "S"):
                    hdr.obs_types[s] = list(rnx2_types)
            elif not hdr.obs_types:
                raise RinexError(path, "header has no 'SYS / # / OBS TYPES' record", i)
            return hdr, i
        try:
            if label == "# / TYPES OF OBSERV":
                if line[:6].strip():
                    n_rnx2 = int(line[:6])
                rnx2_types += [line[10 + 6 * k : 12 + 6 * k].strip() for k in range(9)]
                rnx2_types = [t for t in rnx2_types if t][:n_rnx2]
            elif label == "SYS / # / OBS TYPES":
                if line[0] != " ":
                    pending_sys = line[0]
                    pending_n = int(line[3:6])
                    hdr.obs_types[pending_sys] = []
                types = [line[7 + 4 * k : 10 + 4 * k].strip() for k in range(13)]
                hdr.obs_types[pending_sys] += [t for t in types if t]
                hdr.obs_types[pending_sys] = hdr.obs_types[pending_sys][:pending_n]
            elif label == "APPROX POSITION XYZ":
                hdr.approx_xyz_m = np.array([float(line[14 * k : 14 * k + 14]) for k in range(3)])
            elif label == "ANTENNA: DELTA H/E/N":
                hdr.antenna_delta_hen_m = np.array(
                    [float(line[14 * k : 14 * k + 14]) for k in range(3)]
                )
            elif label == "INTERVAL":
                hdr.interval_s = float(line[:10])
            elif label == "TIME OF FIRST OBS":
                hdr.time_system = line[48:51].strip() or ("GPS" if system in "GM" else system)
            elif label == "LEAP SECONDS":
                hdr.leap_seconds = int(line[:6])
            elif label == "MARKER NAME":
                hdr.marker_name = line[:60].strip()
            elif label == "REC # / TYPE / VERS":
                hdr.receiver = line[20:40].strip()
            elif label == "GLONASS SLOT / FRQ #":
                for k in range(8):
                    chunk = line[4 + 7 * k : 11 + 7 * k]
                    if chunk.strip():
                        hdr.glonass_slots[int(chunk[1:3])] = int(chunk[3:7])
        except ValueError as err:
            raise RinexError(path, f"bad '{label}' header record: {err}", i) from err
    raise RinexError(path, "no 'END OF HEADER' record", len(lines))


class _ObsBuilder:
    """Accumulates rows; shared by the RINEX 2 and 3 parsers."""

    def __init__(self, hdr: ObsHeader) -> None:
        self.types: list[str] = []
        for ts in hdr.obs_types.values():
            for t in ts:
                if t not in self.types:
                    self.types.append(t)
        self.col_of = {s: [self.types.index(t) for t in ts] for s, ts in hdr.obs_types.items()}
        self.n_types = len(self.types)
        self.epoch_time: list[int] = []
        self.epoch_flag: list[int] = []
        self.epoch_line: list[int] = []
        self.epoch_status: list[str] = []
        # flat typed arrays (8 bytes a value), not lists of Python floats: a 200 MB file
        self.sat_epoch = array("i")
        self.sat_sys: list[str] = []
        self.sat_prn = array("h")
        self.sat_line = array("i")
        self.values = array("d")
        self.warnings: list[str] = []

    def add_epoch(self, t_ns: int, flag: int, line_no: int, status: str = "") -> int:
        self.epoch_time.append(t_ns)
        self.epoch_flag.append(flag)
        self.epoch_line.append(line_no)
        self.epoch_status.append(status)
        return len(self.epoch_time) - 1

    def drop_rows_of(self, epoch: int) -> None:
        while self.sat_epoch and self.sat_epoch[-1] == epoch:
            self.sat_epoch.pop()
            self.sat_sys.pop()
            self.sat_prn.pop()
            self.sat_line.pop()
            del self.values[len(self.values) - self.n_types :]

    def build(self, path: Path, hdr: ObsHeader) -> ObsData:
        values = (
            np.frombuffer(self.values, dtype=np.float64).reshape(-1, self.n_types)
            if len(self.values)
            else np.zeros((0, self.n_types), dtype=np.float64)
        )
        return ObsData(
            path=path,
            header=hdr,
            epoch_time_ns=np.array(self.epoch_time, dtype=np.int64),
            epoch_flag=np.array(self.epoch_flag, dtype=np.int8),
            epoch_line=np.array(self.epoch_line, dtype=np.int32),
            epoch_status=self.epoch_status,
            sat_epoch=np.array(self.sat_epoch, dtype=np.int32),
            sat_sys=np.array(self.sat_sys, dtype="<U1"),
            sat_prn=np.array(self.sat_prn, dtype=np.int16),
            sat_line=np.array(self.sat_line, dtype=np.int32),
            types=self.types,
            values=values,
            warnings=self.warnings,
        )


def _values(
    path: Path, line: str, line_no: int, start: int, cols: list[int], n_types: int, row: list[float]
) -> None:
    """Parse 16-column observation fields of `line` from `start` into row[cols[k]]."""
    for k, c in enumerate(cols):
        s = line[start + 16 * k : start + 16 * k + 14]
        if s and not s.isspace():
            try:
                row[c] = float(s)
            except ValueError as err:
                raise RinexError(
                    path, f"observation field {k + 1} {s.strip()!r} is not a number", line_no
                ) from err


def _time_from_rinex3(line: str) -> int:
    return calendar_to_gpst_ns(
        int(line[2:6]),
        int(line[7:9]),
        int(line[10:12]),
        int(line[13:15]),
        int(line[16:18]),
        float(line[18:29]),
    )


def _parse_obs3(path: Path, lines: list[str], start: int, hdr: ObsHeader, b: _ObsBuilder) -> None:
    n = len(lines)
    i = start
    while i < n:
        line = lines[i]
        if not line.strip():
            i += 1
            continue
        if line[0] != ">":
            msg = f"expected an epoch record starting with '>', found {line[:30].rstrip()!r}"
            b.warnings.append(f"{path}:{i + 1}: {msg}; skipped to the next epoch")
            i += 1
            while i < n and not lines[i].startswith(">"):
                i += 1
            continue
        try:
            t_ns = _time_from_rinex3(line)
            flag = int(line[31])
            nsat = int(line[32:35])
        except (ValueError, IndexError) as err:
            why = f" ({err})" if "day" in str(err) or "month" in str(err) else ""
            b.warnings.append(
                f"{path}:{i + 1}: unreadable epoch record {line.rstrip()!r}{why}; skipped"
            )
            i += 1
            while i < n and not lines[i].startswith(">"):
                i += 1
            continue
        if flag > 1:  # event records: header lines or cycle-slip records follow
            i = _skip_event(path, lines, i, nsat, lambda ln: ln.startswith(">"), b.warnings)
            continue
        ep = b.add_epoch(t_ns, flag, i + 1)
        bad = ""
        for k in range(nsat):
            j = i + 1 + k
            if j >= n:
                bad = (
                    f"file ends inside the epoch of line {i + 1}: it announces {nsat} "
                    f"satellites, {k} follow (truncated file)"
                )
                break
            sl = lines[j]
            if sl.startswith(">"):
                bad = (
                    f"epoch record at line {i + 1} announces {nsat} satellites but line "
                    f"{j + 1} starts a new epoch after {k}"
                )
                break
            sys = sl[0] if sl[0] != " " else "G"
            cols = b.col_of.get(sys)
            try:
                prn = int(sl[1:3])
            except ValueError:
                bad = f"line {j + 1} is not a satellite record: {sl[:20].rstrip()!r}"
                break
            if cols is None:
                continue  # a system without declared observation types (e.g. SBAS)
            row = [_NAN] * b.n_types
            try:
                _values(path, sl, j + 1, 3, cols, b.n_types, row)
            except RinexError as err:
                bad = str(err)
                break
            b.sat_epoch.append(ep)
            b.sat_sys.append(sys)
            b.sat_prn.append(prn)
            b.sat_line.append(j + 1)
            b.values.extend(row)
        if bad:
            b.drop_rows_of(ep)
            b.epoch_status[ep] = f"corrupt_record: {path.name}:{i + 1}"
            b.warnings.append(f"{path}:{i + 1}: {bad}; epoch skipped")
            i += 1
            while i < n and not lines[i].startswith(">"):
                i += 1
            continue
        i += 1 + nsat


def _is_rnx2_data_epoch(line: str) -> bool:
    return bool(_RNX2_EPOCH.match(line)) and line[28:29] in ("0", "1")


def _skip_event(
    path: Path,
    lines: list[str],
    i: int,
    count: int,
    is_epoch: Callable[[str], bool],
    warnings: list[str],
) -> int:
    """Index of the line after the event record at `i` and its `count` special records; an
    observation epoch met before the count is reached ends the event there (warned)."""
    end = min(i + 1 + max(count, 0), len(lines))
    for j in range(i + 1, end):
        if is_epoch(lines[j]):
            warnings.append(
                f"{path}:{i + 1}: event record announces {count} special records but line "
                f"{j + 1} starts an observation epoch after {j - i - 1}; read from there"
            )
            return j
    return end


def _parse_obs2(path: Path, lines: list[str], start: int, hdr: ObsHeader, b: _ObsBuilder) -> None:
    n = len(lines)
    n_types = len(hdr.obs_types["G"])
    lines_per_sat = (n_types + 4) // 5
    i = start
    while i < n:
        line = lines[i]
        if not line.strip():
            i += 1
            continue
        if not line[:26].strip() and line[28:29] in ("2", "3", "4", "5"):
            # an event without a time tag: special records follow
            count = int(line[29:32]) if line[29:32].strip().isdigit() else 0
            i = _skip_event(path, lines, i, count, _is_rnx2_data_epoch, b.warnings)
            continue
        if not _RNX2_EPOCH.match(line):
            b.warnings.append(
                f"{path}:{i + 1}: expected an epoch record, found {line[:32].rstrip()!r}; "
                "skipped to the next epoch"
            )
            i += 1
            while i < n and not _RNX2_EPOCH.match(lines[i]):
                i += 1
            continue
        flag = int(line[28])
        nsat = int(line[29:32])
        if flag > 1:
            i = _skip_event(path, lines, i, nsat, _is_rnx2_data_epoch, b.warnings)
            continue
        yy = int(line[1:3])
        year = yy + (1900 if yy >= 80 else 2000)
        try:
            t_ns = calendar_to_gpst_ns(
                year,
                int(line[4:6]),
                int(line[7:9]),
                int(line[10:12]),
                int(line[13:15]),
                float(line[15:26]),
            )
        except ValueError as err:
            b.warnings.append(
                f"{path}:{i + 1}: impossible date in epoch record {line[:26].strip()!r} "
                f"({err}); epoch skipped"
            )
            i += 1
            while i < n and not _RNX2_EPOCH.match(lines[i]):
                i += 1
            continue
        # satellite list: 12 per line, continuation lines start at column 32
        sats: list[str] = []
        j = i
        n_list_lines = (nsat + 11) // 12
        for k in range(n_list_lines):
            if j + k >= n:
                break
            chunk = lines[j + k][32:68]
            sats += [chunk[3 * m : 3 * m + 3] for m in range(12)]
        sats = sats[:nsat]
        ep = b.add_epoch(t_ns, flag, i + 1)
        j = i + n_list_lines
        bad = ""
        for s in sats:
            if len(s.strip()) < 2:
                bad = f"epoch record announces {nsat} satellites but lists fewer"
                break
            sys = s[0] if s[0] != " " else "G"
            try:
                prn = int(s[1:3])
            except ValueError:
                bad = f"bad satellite {s!r} in the satellite list"
                break
            if j + lines_per_sat > n:
                bad = f"file ends inside the epoch of line {i + 1} (truncated file)"
                break
            row = [_NAN] * b.n_types
            cols = b.col_of.get(sys, b.col_of["G"])
            try:
                for m in range(lines_per_sat):
                    ol = lines[j + m]
                    if m == 0 and _RNX2_EPOCH.match(ol):
                        raise RinexError(
                            path,
                            f"epoch record at line {i + 1} announces {nsat} satellites but "
                            f"a new epoch starts here",
                            j + m + 1,
                        )
                    _values(path, ol, j + m + 1, 0, cols[5 * m : 5 * m + 5], b.n_types, row)
            except RinexError as err:
                bad = str(err)
                break
            b.sat_epoch.append(ep)
            b.sat_sys.append(sys)
            b.sat_prn.append(prn)
            b.sat_line.append(j + 1)
            b.values.extend(row)
            j += lines_per_sat
        if bad:
            b.drop_rows_of(ep)
            b.epoch_status[ep] = f"corrupt_record: {path.name}:{i + 1}"
            b.warnings.append(f"{path}:{i + 1}: {bad}; epoch skipped")
            i += 1
            while i < n and not _RNX2_EPOCH.match(lines[i]):
                i += 1
            continue
        i = j


def read_obs(path: str | Path) -> ObsData:
    """Read a RINEX 2.1x or 3.0x observation file."""
    p = Path(path)
    lines = _read_lines(p)
    hdr, end = _parse_obs_header(p, lines)
    if hdr.time_system not in ("GPS", "GAL", ""):
        raise RinexError(p, f"time system {hdr.time_system} is not supported (GPS time only)")
    b = _ObsBuilder(hdr)
    if hdr.version >= 3:
        _parse_obs3(p, lines, end, hdr, b)
    else:
        _parse_obs2(p, lines, end, hdr, b)
    for w in b.warnings:
        log.warning(w)
    obs = b.build(p, hdr)
    if obs.n_epochs == 0:
        raise RinexError(p, "no observation epochs after the header", end + 1)
    return obs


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
    version, ftype, sys3 = _version_line(path, lines)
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
                alpha = [_float(line[2 + 12 * k : 14 + 12 * k]) for k in range(4)]
            elif label == "ION BETA":
                beta = [_float(line[2 + 12 * k : 14 + 12 * k]) for k in range(4)]
            elif label == "IONOSPHERIC CORR":
                kind = line[:4].strip()
                vals = [_float(line[5 + 12 * k : 17 + 12 * k]) for k in range(4)]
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
            out.append(_float(s))
        except ValueError as err:
            raise _NavCorrupt(f"{what}: field {k} {s.strip()!r} is not a number") from err
    return out


def read_nav(path: str | Path, strict: bool = False) -> NavData:
    """Read a RINEX 2.1x (GPS or GLONASS) or 3.0x (any system, mixed) navigation file.

    A record with a corrupt field is skipped with a warning naming the file and line (it is an
    error with `strict=True`). Records of SBAS and IRNSS are read past.
    """
    p = Path(path)
    lines = _read_lines(p)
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
