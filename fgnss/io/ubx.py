"""u-blox UBX logs: our own frame synchronisation (robust to NMEA, RTCM3 and corrupt bytes),
RXM-RAWX and RXM-SFRBX decoded with numpy/bit tables (fast path), NAV-SAT / NAV-PVT / MON-VER
parsed by pyubx2 from the frames we hand it.

Every UBX frame whose Fletcher checksum is valid is used; everything else is skipped and
counted in `UbxStats` (bad checksums, impossible lengths, truncated frames, NMEA sentences,
RTCM3 frames with a valid CRC, other bytes).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError
from fgnss.gnss.ephemeris import check_ephemerides
from fgnss.gnss.ephemeris_types import KEPLER_FIELDS, GlonassEphemerides, KeplerEphemerides, NavData
from fgnss.gnss.files import cut_short, open_decompressed
from fgnss.gnss.navmsg import NavDecoder, crc24q
from fgnss.gnss.obsdata import ObsData, ObsHeader
from fgnss.gnss.time import NS_PER_S, SECONDS_PER_WEEK

log = logging.getLogger(__name__)

SYNC = b"\xb5\x62"
MAX_PAYLOAD = 8192
GNSS_LETTER = {0: "G", 1: "S", 2: "E", 3: "C", 5: "J", 6: "R", 7: "I"}
# (gnssId, sigId) -> RINEX 3 observation code suffix (u-blox interface description, RXM-RAWX)
SIGNAL_CODE = {
    (0, 0): "1C",
    (0, 3): "2L",
    (0, 4): "2S",
    (0, 6): "5I",
    (0, 7): "5Q",
    (1, 0): "1C",
    (2, 0): "1C",
    (2, 1): "1B",
    (2, 3): "5I",
    (2, 4): "5Q",
    (2, 5): "7I",
    (2, 6): "7Q",
    (3, 0): "2I",
    (3, 1): "2I",
    (3, 2): "7I",
    (3, 3): "7I",
    (3, 5): "1P",
    (3, 7): "5P",
    (5, 0): "1C",
    (5, 1): "1Z",
    (5, 4): "2S",
    (5, 5): "2L",
    (5, 8): "5I",
    (5, 9): "5Q",
    (6, 0): "1C",
    (6, 2): "2C",
}
RAWX_MEAS = np.dtype(
    [
        ("pr", "<f8"),
        ("cp", "<f8"),
        ("do", "<f4"),
        ("gnss", "u1"),
        ("sv", "u1"),
        ("sig", "u1"),
        ("freq", "u1"),
        ("lock", "<u2"),
        ("cno", "u1"),
        ("prstd", "u1"),
        ("cpstd", "u1"),
        ("dostd", "u1"),
        ("trk", "u1"),
        ("res", "u1"),
    ]
)


@dataclass
class UbxStats:
    frames: int = 0
    by_type: Counter[str] = field(default_factory=Counter)
    bad_checksum: int = 0
    bad_length: int = 0
    truncated: int = 0
    nmea: int = 0
    rtcm3: int = 0
    other_bytes: int = 0
    parse_errors: int = 0
    cut_short: str = ""  # why the (compressed) file's bytes ended early, if they did

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["by_type"] = dict(self.by_type)
        return d


class _Fletcher:
    """UBX Fletcher-8 checksums of any byte range in O(1) from two prefix sums of the file."""

    def __init__(self, data: bytes) -> None:
        d = np.frombuffer(data, dtype=np.uint8).astype(np.int64)
        self.s1 = np.concatenate([[0], np.cumsum(d)])
        self.s2 = np.concatenate([[0], np.cumsum(d * np.arange(d.size, dtype=np.int64))])

    def __call__(self, start: int, end: int) -> bytes:
        a = int(self.s1[end] - self.s1[start])
        b = end * a - int(self.s2[end] - self.s2[start])
        return bytes((a & 0xFF, b & 0xFF))


def _count_gap(gap: bytes, stats: UbxStats) -> None:
    """Count NMEA sentences and valid RTCM3 frames in bytes between UBX frames."""
    if not gap:
        return
    stats.nmea += gap.count(b"$G") + gap.count(b"$P") + gap.count(b"$B")
    k = gap.find(b"\xd3")
    used = 0
    while k >= 0 and k + 6 <= len(gap):
        ln = ((gap[k + 1] & 0x03) << 8) | gap[k + 2]
        end = k + 3 + ln + 3
        if end <= len(gap) and crc24q(gap[k : k + 3 + ln]) == int.from_bytes(
            gap[end - 3 : end], "big"
        ):
            stats.rtcm3 += 1
            used += end - k
            k = gap.find(b"\xd3", end)
        else:
            k = gap.find(b"\xd3", k + 1)
    stats.other_bytes += max(len(gap) - used, 0)


BLOCK_BYTES = 1 << 20  # file reading: 1 MB at a time (checksum sums of one block only)


def iter_frames(
    data: bytes, stats: UbxStats, stop: int | None = None
) -> Generator[tuple[int, int, bytes, int], None, int]:
    """(class, id, payload, offset) of every UBX frame with a valid checksum. With `stop`,
    only frames starting before it (the rest of a block that continues in the next one);
    returns where the scan stopped."""
    n = len(data)
    i = 0
    gap_start = 0
    fletcher = _Fletcher(data)
    while True:
        j = data.find(SYNC, i)
        if stop is not None and (j < 0 or j >= stop):
            _count_gap(data[gap_start:stop], stats)
            return stop
        if j < 0:
            _count_gap(data[gap_start:], stats)
            return n
        if j + 8 > n:  # a frame header cut by the end of the file
            stats.truncated += 1
            _count_gap(data[gap_start:], stats)
            return n
        length = data[j + 4] | (data[j + 5] << 8)
        end = j + 8 + length
        if length > MAX_PAYLOAD:
            stats.bad_length += 1
            i = j + 1
            continue
        if end > n:
            stats.truncated += 1
            i = j + 1
            continue
        if fletcher(j + 2, j + 6 + length) != data[end - 2 : end]:
            stats.bad_checksum += 1
            i = j + 1
            continue
        _count_gap(data[gap_start:j], stats)
        stats.frames += 1
        yield data[j + 2], data[j + 3], data[j + 6 : j + 6 + length], j
        i = gap_start = end
        if stop is not None and i >= stop:
            return i


def file_frames(path: Path, stats: UbxStats) -> Iterator[tuple[int, int, bytes, bytes]]:
    """(class, id, payload, frame) of every valid UBX frame of a file, read a block at a
    time: memory does not grow with the file (a frame that crosses a block's end is read
    with the next block)."""
    try:
        f = open_decompressed(path)  # a gzip'd log as it is
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror}") from err
    with f:
        buf = b""
        while True:
            try:
                chunk = f.read(BLOCK_BYTES)
            except OSError as err:
                raise InputError(path, f"cannot read: {err.strerror}") from err
            if not chunk:  # a compressed log cut short: every frame before the damage is read
                stats.cut_short = cut_short(f)
            data = buf + chunk
            last = not chunk
            stop = None if last else max(len(data) - (MAX_PAYLOAD + 8), 0)
            frames = iter_frames(data, stats, stop)
            while True:
                try:
                    cls, mid, pl, off = next(frames)
                except StopIteration as done:
                    resume = int(done.value)
                    break
                yield cls, mid, pl, data[off : off + 8 + len(pl)]
            if last:
                return
            buf = data[resume:]


@dataclass
class UbxLog:
    """What fgnss takes from a UBX log."""

    path: Path
    obs: ObsData | None
    nav: NavData
    stats: UbxStats
    nav_sat: dict[str, npt.NDArray[Any]] = field(default_factory=dict)
    pvt: list[dict[str, Any]] = field(default_factory=list)
    receiver: dict[str, Any] = field(default_factory=dict)
    clock_resets: int = 0


def _parse_with_pyubx2(frame: bytes, stats: UbxStats) -> Any:
    from pyubx2 import UBXReader

    try:
        return UBXReader.parse(frame)
    except Exception:  # pyubx2 raises several types on unusual payloads
        stats.parse_errors += 1
        return None


def is_ubx(path: Path) -> bool:
    """True when the file (or what its compression holds) contains UBX frames (decided by
    content, not by name)."""
    try:
        with open_decompressed(path) as f:
            head = f.read(65536)
    except (InputError, OSError, EOFError, ValueError):
        return False
    return (
        SYNC in head
        and not head.lstrip().startswith(b"     ")
        and b"RINEX VERSION" not in head[:100]
    )


def read_ubx(path: str | Path) -> UbxLog:
    """Read a UBX log: observations (RAWX), ephemerides (SFRBX), NAV-SAT, NAV-PVT, MON-VER."""
    p = Path(path)
    try:
        if p.stat().st_size == 0:
            raise InputError(p, "file is empty")
    except OSError as err:
        raise InputError(p, f"cannot read: {err.strerror}") from err
    stats = UbxStats()
    dec = NavDecoder()
    epochs: list[tuple[int, npt.NDArray[Any], int]] = []  # (t_ns, meas, recStat)
    sat_rows: list[tuple[int, int, int, int, int, int, float, int]] = []
    pvt: list[dict[str, Any]] = []
    receiver: dict[str, Any] = {}
    week_hint = 0
    t_last = 0
    for cls, mid, pl, frame in file_frames(p, stats):
        if cls == 0x02 and mid == 0x15 and len(pl) >= 16:  # RXM-RAWX
            ep = _rawx_epoch(pl, stats)
            if ep is not None:
                epochs.append(ep)
                week_hint, t_last = ep[0] // (SECONDS_PER_WEEK * NS_PER_S), ep[0]
        elif cls == 0x02 and mid == 0x13 and len(pl) >= 8:  # RXM-SFRBX
            _sfrbx(pl, stats, dec, week_hint, t_last)
        elif cls == 0x01 and mid == 0x35:  # NAV-SAT
            stats.by_type["NAV-SAT"] += 1
            itow = int.from_bytes(pl[0:4], "little")
            nsv = pl[5]
            for k in range(nsv):
                b = pl[8 + 12 * k : 20 + 12 * k]
                if len(b) < 12:
                    break
                el = int.from_bytes(b[3:4], "little", signed=True)
                az = int.from_bytes(b[4:6], "little", signed=True)
                prres = int.from_bytes(b[6:8], "little", signed=True) * 0.1
                flags = int.from_bytes(b[8:12], "little")
                sat_rows.append((itow, b[0], b[1], b[2], el, az, prres, flags))
        elif cls == 0x01 and mid == 0x07:  # NAV-PVT (pyubx2)
            stats.by_type["NAV-PVT"] += 1
            m = _parse_with_pyubx2(frame, stats)
            if m is not None:
                pvt.append(
                    {
                        k: getattr(m, k)
                        for k in (
                            "iTOW",
                            "year",
                            "month",
                            "day",
                            "hour",
                            "min",
                            "second",
                            "fixType",
                            "numSV",
                            "lon",
                            "lat",
                            "height",
                            "hMSL",
                            "hAcc",
                            "vAcc",
                            "gSpeed",
                            "headMot",
                        )
                        if hasattr(m, k)
                    }
                )
        elif cls == 0x0A and mid == 0x04:  # MON-VER (pyubx2)
            stats.by_type["MON-VER"] += 1
            m = _parse_with_pyubx2(frame, stats)
            if m is not None:
                receiver = {
                    "swVersion": _text(getattr(m, "swVersion", b"")),
                    "hwVersion": _text(getattr(m, "hwVersion", b"")),
                    "extensions": [
                        _text(getattr(m, a)) for a in dir(m) if a.startswith("extension_")
                    ],
                }
        else:
            stats.by_type[f"UBX-{cls:02X}-{mid:02X}"] += 1
    nav = _nav_from_decoder(dec, p)
    obs, resets = _obs_from_rawx(p, epochs)
    nav_sat = {}
    if sat_rows:
        a = np.array(sat_rows, dtype=np.float64)
        nav_sat = {
            "itow_ms": a[:, 0].astype(np.int64),
            "gnss_id": a[:, 1].astype(np.int64),
            "sv_id": a[:, 2].astype(np.int64),
            "cn0_dbhz": a[:, 3],
            "el_deg": a[:, 4],
            "az_deg": a[:, 5],
            "pr_res_m": a[:, 6],
            "flags": a[:, 7].astype(np.int64),
        }
        stats.by_type["NAV-SAT-svs"] = len(sat_rows)
    if dec.rejected:
        nav.warnings.append(f"{p}: SFRBX words rejected: {dict(dec.rejected)}")
    if stats.cut_short:
        said = f"{p}: the log ends early ({stats.cut_short}); read up to there"
        (nav.warnings if obs is None else obs.warnings).append(said)
    return UbxLog(p, obs, nav, stats, nav_sat, pvt, receiver, resets)


def _rawx_epoch(pl: bytes, stats: UbxStats) -> tuple[int, npt.NDArray[Any], int] | None:
    """(t_ns GPST, measurements, recStat) of an RXM-RAWX payload; None when its length is
    short of its own measurement count."""
    stats.by_type["RXM-RAWX"] += 1
    tow = float(np.frombuffer(pl[:8], "<f8")[0])
    week = pl[8] | (pl[9] << 8)
    n_meas = pl[11]
    if len(pl) < 16 + 32 * n_meas:
        stats.bad_length += 1
        return None
    meas = np.frombuffer(pl[16 : 16 + 32 * n_meas], dtype=RAWX_MEAS)
    return (week * SECONDS_PER_WEEK) * NS_PER_S + round(tow * NS_PER_S), meas, pl[12]


def _sfrbx(pl: bytes, stats: UbxStats, dec: NavDecoder, week_hint: int, t_last_ns: int) -> None:
    """Hand an RXM-SFRBX payload to the navigation-message decoder (once a RAWX gave the
    week)."""
    stats.by_type["RXM-SFRBX"] += 1
    nw = pl[4]
    words = np.frombuffer(pl[8 : 8 + 4 * nw], "<u4").tolist()
    if week_hint:
        dec.add(pl[0], pl[1], pl[2], pl[3], words, week_hint, t_last_ns)


class UbxStream:
    """Incremental UBX decoding for live sources (a TCP socket, a serial port): `feed()`
    bytes as they arrive and get each RXM-RAWX epoch as a one-epoch ObsData, with the
    ephemerides decoded from RXM-SFRBX before it (so the result does not depend on how the
    bytes were cut into chunks); `nav()` holds all decoded so far."""

    def __init__(self, name: str = "stream") -> None:
        self.path = Path(name)
        self.stats = UbxStats()
        self.dec = NavDecoder()
        self.buf = b""
        self.week = 0
        self.t_last_ns = 0
        self._nav: tuple[int, NavData] | None = None

    def feed(self, chunk: bytes) -> list[tuple[ObsData, NavData]]:
        data = self.buf + chunk
        scratch = UbxStats()  # a frame cut by the chunk's end is not an error here
        out: list[tuple[ObsData, NavData]] = []
        end = 0
        for cls, mid, pl, off in iter_frames(data, scratch):
            end = off + 8 + len(pl)
            self.stats.frames += 1
            if cls == 0x02 and mid == 0x15 and len(pl) >= 16:
                ep = _rawx_epoch(pl, self.stats)
                if ep is not None:
                    self.week, self.t_last_ns = ep[0] // (SECONDS_PER_WEEK * NS_PER_S), ep[0]
                    obs, _ = _obs_from_rawx(self.path, [ep])
                    if obs is not None:
                        out.append((obs, self.nav()))
            elif cls == 0x02 and mid == 0x13 and len(pl) >= 8:
                _sfrbx(pl, self.stats, self.dec, self.week, self.t_last_ns)
        tail = data[end:]
        k = tail.find(SYNC)  # keep a frame still arriving, drop bytes before it
        if k < 0:  # a sync pair may be cut by the chunk's end
            k = len(tail) - 1 if tail.endswith(SYNC[:1]) else len(tail)
        self.buf = tail[k:] if len(tail) - k < MAX_PAYLOAD + 8 else b""
        self.stats.other_bytes += scratch.other_bytes
        return out

    def nav(self) -> NavData:
        """Ephemerides decoded so far (rebuilt only when new ones arrived)."""
        n = len(self.dec.kepler) + len(self.dec.glonass)
        if self._nav is None or self._nav[0] != n:
            self._nav = (n, _nav_from_decoder(self.dec, self.path))
        return self._nav[1]


def _text(v: Any) -> str:
    if isinstance(v, bytes):
        return v.replace(b"\x00", b"").decode("ascii", "replace").strip()
    return str(v)


def _nav_from_decoder(dec: NavDecoder, p: Path) -> NavData:
    kep = KeplerEphemerides.empty()
    if dec.kepler:
        recs = dec.kepler
        kep = KeplerEphemerides(
            sys=np.array([r.sys for r in recs], dtype="<U1"),
            prn=np.array([r.prn for r in recs], dtype=np.int16),
            toc_ns=np.array([r.toc_ns for r in recs], dtype=np.int64),
            toe_ns=np.array([r.toe_ns for r in recs], dtype=np.int64),
            line=np.zeros(len(recs), dtype=np.int32),
            values={
                f: np.array([r.values.get(f, 0.0) for r in recs], dtype=np.float64)
                for f in KEPLER_FIELDS
            },
        )
    glo = GlonassEphemerides.empty()
    if dec.glonass:
        g = dec.glonass
        glo = GlonassEphemerides(
            prn=np.array([x.prn for x in g], dtype=np.int16),
            toe_ns=np.array([x.toe_ns for x in g], dtype=np.int64),
            line=np.zeros(len(g), dtype=np.int32),
            taun_s=np.array([x.taun_s for x in g]),
            gamn=np.array([x.gamn for x in g]),
            pos_m=np.array([x.pos_m for x in g]),
            vel_mps=np.array([x.vel_mps for x in g]),
            acc_mps2=np.array([x.acc_mps2 for x in g]),
            svh=np.array([float(x.svh) for x in g]),
            freq_num=np.array([x.freq_num for x in g], dtype=np.int16),
            age_d=np.array([float(x.age_d) for x in g]),
        )
    iono = {m: np.array(c, dtype=np.float64) for m, c in dec.iono.items()}
    source = {m: f"{p}: {w}" for m, w in dec.iono_source.items()}
    return check_ephemerides(NavData(kep, glo, iono, None, [p], [], source))


def _obs_from_rawx(
    p: Path, epochs: list[tuple[int, npt.NDArray[Any], int]]
) -> tuple[ObsData | None, int]:
    """RAWX epochs to an ObsData with one row per (epoch, satellite), RINEX 3 type columns."""
    if not epochs:
        return None, 0
    meas = np.concatenate([m for _, m, _ in epochs])
    ep = np.repeat(np.arange(len(epochs)), [m.shape[0] for _, m, _ in epochs])
    resets = sum(1 for _, _, st in epochs if st & 0x02)
    g, sig = meas["gnss"].astype(np.int64), meas["sig"].astype(np.int64)
    letters = np.array([GNSS_LETTER.get(k, "") for k in range(8)] + [""] * 248, dtype="<U1")
    sys = letters[g]
    code_lut = {k: v for k, v in SIGNAL_CODE.items()}
    code = np.array(
        [code_lut.get((a, b), "") for a, b in zip(g.tolist(), sig.tolist(), strict=True)],
        dtype="<U2",
    )
    keep = (sys != "") & (sys != "S") & (code != "") & ~((sys == "R") & (meas["sv"] == 255))
    meas, ep, sys, code = meas[keep], ep[keep], sys[keep], code[keep]
    prn = meas["sv"].astype(np.int64)
    types: dict[str, list[str]] = {}
    for s_, c_ in sorted(
        set(zip(sys.tolist(), code.tolist(), strict=True)),
        key=lambda x: ("GRECJI".find(x[0]), x[1]),
    ):
        types.setdefault(s_, []).extend(k + c_ for k in "CLDS")
    union = list(dict.fromkeys(t for ts in types.values() for t in ts))
    col = {t: i for i, t in enumerate(union)}
    sys_code = np.frombuffer(sys.astype("<U1").tobytes(), dtype=np.uint32).astype(np.int64)
    key = (ep.astype(np.int64) * 256 + sys_code) * 1024 + prn
    uniq, row = np.unique(key, return_inverse=True)
    values = np.full((uniq.size, len(union)), np.nan)
    lli = np.zeros((uniq.size, len(union)), dtype=np.int8)
    lock_s = np.full((uniq.size, len(union)), np.nan)
    trk = meas["trk"].astype(np.int64)
    for c in np.unique(code):
        for s_ in np.unique(sys[code == c]):
            m = (code == c) & (sys == s_)
            r = row[m]
            pr = np.where(trk[m] & 0x01, meas["pr"][m], np.nan)
            cp = np.where(trk[m] & 0x02, meas["cp"][m], np.nan)
            values[r, col["C" + c]] = pr
            values[r, col["L" + c]] = cp
            # trkStat bit 2: half cycle resolved (else LLI bit 1, half-cycle ambiguity);
            # bit 3: half a cycle subtracted (our bit 3: a change between epochs is a jump)
            lc = col["L" + c]
            lli[r, lc] = np.where(trk[m] & 0x04, 0, 2) | np.where(trk[m] & 0x08, 8, 0)
            lock_s[r, lc] = meas["lock"][m] / 1000.0
            values[r, col["D" + c]] = meas["do"][m]
            values[r, col["S" + c]] = meas["cno"][m]
    first = np.unique(row, return_index=True)[1]
    glo = sys == "R"
    glo_slots = {int(k): int(v) - 7 for k, v in zip(prn[glo], meas["freq"][glo], strict=True)}
    hdr = ObsHeader(
        version=3.04, system="M", obs_types=types, time_system="GPS", glonass_slots=glo_slots
    )
    obs = ObsData(
        path=p,
        header=hdr,
        epoch_time_ns=np.array([t for t, _, _ in epochs], dtype=np.int64),
        epoch_flag=np.zeros(len(epochs), dtype=np.int8),
        epoch_line=np.zeros(len(epochs), dtype=np.int32),
        epoch_status=[""] * len(epochs),
        sat_epoch=ep[first].astype(np.int32),
        sat_sys=sys[first],
        sat_prn=prn[first].astype(np.int16),
        sat_line=np.zeros(uniq.size, dtype=np.int32),
        types=union,
        values=values,
        warnings=[f"{p}: {resets} receiver clock resets (RXM-RAWX recStat)"] if resets else [],
        lli=lli,
        lock_s=lock_s,
    )
    return obs, resets
