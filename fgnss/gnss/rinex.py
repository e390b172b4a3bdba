"""RINEX 2.10/2.11 and 3.02-3.05 observation reader (navigation: `fgnss.gnss.rinex_nav`).

Readers are written for speed (one pass over the lines, fixed-column slicing) and for clear
errors: every problem names the file and the 1-based line. Structural damage inside an
observation file (a wrong satellite count, a garbled epoch line) costs only the epoch it hits:
the reader resynchronises on the next epoch record and reports the damaged epoch in
`ObsData.epoch_status`, so a drive is never aborted by one bad record. A file that ends in the
middle of an epoch keeps the epochs before it and reports the truncation.
"""

from __future__ import annotations

import logging
import re
from array import array
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import RinexError
from fgnss.gnss.files import rinex_lines, rinex_version
from fgnss.gnss.obsdata import ObsData, ObsHeader
from fgnss.gnss.rinex_fields import parse_fields
from fgnss.gnss.time import bdt_to_gpst_ns, calendar_to_gpst_ns

log = logging.getLogger(__name__)

_RNX2_EPOCH = re.compile(r"^ [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d\.\d{7}  [0-6][ \d]{3}")


# ---------------------------------------------------------------------------------------------
# observation files
# ---------------------------------------------------------------------------------------------


# the epochs' time system when TIME OF FIRST OBS names none: per the file's system letter
_DEFAULT_TIME = {"G": "GPS", "M": "GPS", "R": "GLO", "E": "GAL", "C": "BDT",
                 "J": "QZS", "I": "IRN", "S": "GPS"}  # fmt: skip
# read: GPS, and Galileo's and QZSS's time (aligned with it) as GPST; BDT tags moved to GPST
_READ_TIME = ("GPS", "GAL", "QZS", "BDT")


def _check_type_count(
    path: Path, hdr: ObsHeader, sys_letter: str, n: int, names: list[str], line: int
) -> None:
    """A header whose observation-type count and list disagree: the names listed name the
    fields, with a warning (into `hdr.warnings`). In RINEX 2, where the count sets how many lines a
    satellite's record takes (five fields a line), a count and a list that would lay the
    records out differently is an error: which one the records follow is unknown."""
    if len(names) == n:
        return
    what = f"SYS / # / OBS TYPES {sys_letter}" if sys_letter else "# / TYPES OF OBSERV"
    msg = f"header {what} counts {n} observation types but lists {len(names)}"
    if not sys_letter and -(-n // 5) != -(-len(names) // 5):
        raise RinexError(path, f"{msg}: the records' layout is unknown", line)
    hdr.warnings.append(f"{path}: {msg}; read as the {len(names)} listed: {' '.join(names)}")


def _parse_obs_header(path: Path, lines: list[str]) -> tuple[ObsHeader, int]:
    version, ftype, system = rinex_version(path, lines)
    if ftype != "O":
        raise RinexError(path, f"file type {ftype!r} is not an observation file ('O')", 1)
    system = system.strip() or "G"
    hdr = ObsHeader(version=version, system=system, obs_types={})
    rnx2_types: list[str] = []
    n_rnx2 = 0
    pending_sys = ""
    counts: dict[str, int] = {}  # RINEX 3: per system, the types counted
    for i, line in enumerate(lines[1:], start=2):
        label = line[60:].strip()
        if label == "END OF HEADER":
            if version < 3:
                _check_type_count(path, hdr, "", n_rnx2, rnx2_types, i)
                if not rnx2_types:
                    raise RinexError(path, "header has no '# / TYPES OF OBSERV' record", i)
                for s in ("G", "R", "E", "C", "J", "S"):
                    hdr.obs_types[s] = list(rnx2_types)
            elif not hdr.obs_types:
                raise RinexError(path, "header has no 'SYS / # / OBS TYPES' record", i)
            for sys_letter, n in counts.items():
                _check_type_count(path, hdr, sys_letter, n, hdr.obs_types[sys_letter], i)
            return hdr, i
        try:
            if label == "# / TYPES OF OBSERV":
                if line[:6].strip():
                    n_rnx2 = int(line[:6])
                rnx2_types += [line[10 + 6 * k : 12 + 6 * k].strip() for k in range(9)]
                rnx2_types = [t for t in rnx2_types if t]
            elif label == "SYS / # / OBS TYPES":
                if line[0] != " ":
                    pending_sys = line[0]
                    counts[pending_sys] = int(line[3:6])
                    hdr.obs_types[pending_sys] = []
                types = [line[7 + 4 * k : 10 + 4 * k].strip() for k in range(13)]
                hdr.obs_types[pending_sys] += [t for t in types if t]
            elif label == "APPROX POSITION XYZ":
                hdr.approx_xyz_m = np.array([float(line[14 * k : 14 * k + 14]) for k in range(3)])
            elif label == "ANTENNA: DELTA H/E/N":
                hdr.antenna_delta_hen_m = np.array(
                    [float(line[14 * k : 14 * k + 14]) for k in range(3)]
                )
            elif label == "INTERVAL":
                hdr.interval_s = float(line[:10])
            elif label == "TIME OF FIRST OBS":
                # (5I6, F13.7, 5X, A3); writers that widen the seconds by a column still
                # name the system after them, before the label
                rest = line[30:60].split()
                hdr.time_system = rest[1] if len(rest) > 1 else _DEFAULT_TIME.get(system, system)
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
    """Accumulates rows; shared by the RINEX 2 and 3 parsers. A satellite's fields are kept as
    text and parsed in blocks (`fgnss.gnss.rinex_fields`) at epoch boundaries; a field that is
    not a number costs its epoch, reported as the structural damage is."""

    BLOCK = 20_000  # records parsed at once (bounds the text kept)

    def __init__(self, path: Path, hdr: ObsHeader) -> None:
        self.path = path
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
        # loss-of-lock indicators of the phase columns (RINEX: the digit after each value)
        self.phase_cols = np.array([t.startswith("L") for t in self.types])
        self.values = array("d")  # NaN rows, filled by `flush`
        self.lli = array("b")
        self._nan_row = array("d", [float("nan")] * self.n_types)
        self._zero_row = array("b", [0] * self.n_types)
        self.fields_per_line = 5 if hdr.version < 3 else 1_000  # RINEX 2: 5 a line
        # per system: the rows and field text not parsed yet
        self.pending: dict[str, tuple[array[int], list[str]]] = {}
        self.n_pending = 0
        self.bad_epochs: dict[int, str] = {}
        self.warnings: list[str] = []

    def add_epoch(self, t_ns: int, flag: int, line_no: int, status: str = "") -> int:
        if self.n_pending >= self.BLOCK:
            self.flush()
        self.epoch_time.append(t_ns)
        self.epoch_flag.append(flag)
        self.epoch_line.append(line_no)
        self.epoch_status.append(status)
        return len(self.epoch_time) - 1

    def add_sat(self, ep: int, sys: str, prn: int, line_no: int, text: str) -> None:
        """A satellite's record: its fields' text from the first field."""
        p = self.pending.get(sys)
        if p is None:
            p = self.pending[sys] = (array("i"), [])
        p[0].append(len(self.sat_epoch))
        p[1].append(text)
        self.n_pending += 1
        self.values.extend(self._nan_row)
        self.lli.extend(self._zero_row)
        self.sat_epoch.append(ep)
        self.sat_sys.append(sys)
        self.sat_prn.append(prn)
        self.sat_line.append(line_no)

    def drop_rows_of(self, epoch: int) -> None:
        """Forget the current epoch's rows (still pending: blocks are parsed between epochs)."""
        while self.sat_epoch and self.sat_epoch[-1] == epoch:
            self.sat_epoch.pop()
            self.sat_sys.pop()
            self.sat_prn.pop()
            self.sat_line.pop()
        n = len(self.sat_epoch)
        del self.values[n * self.n_types :]
        del self.lli[n * self.n_types :]
        for rows, texts in self.pending.values():
            while rows and rows[-1] >= n:
                rows.pop()
                texts.pop()
                self.n_pending -= 1

    def flush(self) -> None:
        fpl = self.fields_per_line
        for sys, (rows, texts) in self.pending.items():
            if not rows:
                continue
            cols = self.col_of.get(sys, self.col_of.get("G", []))
            values, lli, bad = parse_fields(texts, len(cols))
            r = np.frombuffer(rows, dtype=np.int32).astype(np.int64)
            # views into the flat arrays, released before they grow again
            v_all = np.frombuffer(self.values, dtype=np.float64).reshape(-1, self.n_types)
            v_all[r[:, None], cols] = values
            f_all = np.frombuffer(self.lli, dtype=np.int8).reshape(-1, self.n_types)
            f_all[r[:, None], cols] = lli
            del v_all, f_all
            for i, k, text in bad:
                ep = self.sat_epoch[r[i]]
                if ep in self.bad_epochs:
                    continue
                line = self.sat_line[r[i]] + k // fpl
                err = RinexError(
                    self.path,
                    f"observation field {k % fpl + 1} {text.strip()!r} is not a number",
                    line,
                )
                self.bad_epochs[ep] = str(err)
        self.pending = {}
        self.n_pending = 0

    def build(self, hdr: ObsHeader) -> ObsData:
        self.flush()
        path = self.path
        n = len(self.sat_epoch)
        if n:
            values = np.frombuffer(self.values, dtype=np.float64).reshape(n, self.n_types)
            lli = np.frombuffer(self.lli, dtype=np.int8).reshape(n, self.n_types).copy()
        else:
            values = np.zeros((0, self.n_types))
            lli = np.zeros((0, self.n_types), dtype=np.int8)
        lli[:, ~self.phase_cols] = 0
        sat_epoch = np.array(self.sat_epoch, dtype=np.int32)
        keep: slice | npt.NDArray[np.bool_] = slice(None)  # no copy unless an epoch is dropped
        if self.bad_epochs:
            keep = ~np.isin(sat_epoch, np.fromiter(self.bad_epochs, dtype=np.int64))
        for ep, why in self.bad_epochs.items():
            line = self.epoch_line[ep]
            self.epoch_status[ep] = f"corrupt_record: {path.name}:{line}"
            self.warnings.append(f"{path}:{line}: {why}; epoch skipped")
        return ObsData(
            path=path,
            header=hdr,
            epoch_time_ns=np.array(self.epoch_time, dtype=np.int64),
            epoch_flag=np.array(self.epoch_flag, dtype=np.int8),
            epoch_line=np.array(self.epoch_line, dtype=np.int32),
            epoch_status=self.epoch_status,
            sat_epoch=sat_epoch[keep],
            sat_sys=np.array(self.sat_sys, dtype="<U1")[keep],
            sat_prn=np.array(self.sat_prn, dtype=np.int16)[keep],
            sat_line=np.array(self.sat_line, dtype=np.int32)[keep],
            types=self.types,
            values=values[keep],
            warnings=self.warnings,
            lli=lli[keep] if self.phase_cols.any() and n else None,
        )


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
            b.add_sat(ep, sys, prn, j + 1, sl[3:])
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
            if _RNX2_EPOCH.match(lines[j]):
                bad = str(
                    RinexError(
                        path,
                        f"epoch record at line {i + 1} announces {nsat} satellites but "
                        f"a new epoch starts here",
                        j + 1,
                    )
                )
                break
            text = "".join(lines[j + m][:80].ljust(80) for m in range(lines_per_sat))
            b.add_sat(ep, sys, prn, j + 1, text)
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
    lines = rinex_lines(p)
    hdr, end = _parse_obs_header(p, lines)
    if hdr.time_system not in _READ_TIME:
        raise RinexError(
            p, f"time system {hdr.time_system} is not supported (GPS, GAL, QZS or BDT time tags)"
        )
    b = _ObsBuilder(p, hdr)
    b.warnings += hdr.warnings
    if hdr.version >= 3:
        _parse_obs3(p, lines, end, hdr, b)
    else:
        _parse_obs2(p, lines, end, hdr, b)
    for w in b.warnings:
        log.warning(w)
    obs = b.build(hdr)
    if hdr.time_system == "BDT":  # the tags to GPST, as every other time fgnss keeps
        obs.epoch_time_ns = bdt_to_gpst_ns(obs.epoch_time_ns)
    if obs.n_epochs == 0:
        raise RinexError(p, "no observation epochs after the header", end + 1)
    return obs
