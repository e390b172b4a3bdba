"""Live and replayed observation sources for `fgnss live`: a u-blox stream from a TCP
socket, or a RINEX / UBX file replayed at a chosen pace. Each yields one epoch at a time
with the ephemerides known at that moment."""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from fgnss.errors import FgnssError, InputError
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.files import open_decompressed
from fgnss.gnss.obsdata import ObsData, order_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.io.ubx import UbxStream, is_ubx
from fgnss.sources.drive import SCANS_SINCE_S, DriveSource, Frame, iter_frames

log = logging.getLogger(__name__)

CHUNK = 4096


class _NavMerge:
    """A stream's decoded ephemerides merged with the --nav files (re-merged only when
    the stream decoded new ones)."""

    def __init__(self, files: NavData | None) -> None:
        self.files = files
        self._cache: tuple[NavData, NavData] | None = None  # (stream's, merged)

    def __call__(self, nav: NavData) -> NavData:
        if self.files is None:
            return nav
        if self._cache is None or self._cache[0] is not nav:
            self._cache = (nav, NavData.merge([nav, self.files]))
        return self._cache[1]


def parse_tcp(source: str) -> tuple[str, int] | None:
    """(host, port) of a `tcp://host:port` source, None for a file path."""
    if not source.startswith("tcp://"):
        return None
    host, _, port = source[len("tcp://") :].rpartition(":")
    if not host or not port.isdigit():
        raise FgnssError(f"{source}: expected tcp://HOST:PORT")
    return host, int(port)


def check_bag_source(source: str) -> None:
    """A bag is replayed along a RINEX file (its epoch times pair the scans)."""
    p = Path(source)
    if parse_tcp(source) is not None or (p.exists() and is_ubx(p)):
        raise FgnssError(f"{source}: --bag replays with a RINEX observation file only")


def _pace(t_ns: int, state: dict[str, float], pace: float) -> None:
    """Sleep until epoch `t_ns` is due at `pace` x real time (0: no waiting)."""
    if pace <= 0:
        return
    now = time.monotonic()
    if "t0" not in state:
        state["t0"], state["w0"] = t_ns * 1e-9, now
    due = state["w0"] + (t_ns * 1e-9 - state["t0"]) / pace
    if due > now:
        time.sleep(due - now)


def iter_epochs(
    source: str,
    nav_paths: list[Path],
    pace: float = 1.0,
    timeout_s: float = 10.0,
    drive: DriveSource | None = None,
    tolerance_s: float = 0.05,
) -> Iterator[tuple[ObsData, NavData, Frame | None]]:
    """Epochs of `source` (tcp://host:port, a UBX log or a RINEX observation file) one at
    a time, with the ephemerides known then (--nav files, plus RXM-SFRBX decoded so far)
    and, for a RINEX file replayed with a `drive` (a bag), the epoch's paired frame (scan
    and attitude, as the batch pipeline pairs them)."""
    files = read_navs(list(nav_paths)) if nav_paths else None
    tcp = parse_tcp(source)
    if drive is not None:
        check_bag_source(source)
    if tcp is not None:
        stream = UbxStream(source)
        merge = _NavMerge(files)
        try:
            sock = socket.create_connection(tcp, timeout=timeout_s)
        except OSError as err:
            raise FgnssError(f"{source}: cannot connect: {err}") from err
        with sock:
            while True:
                try:
                    chunk = sock.recv(CHUNK)
                except TimeoutError as err:
                    raise FgnssError(f"{source}: no data for {timeout_s:.0f} s") from err
                if not chunk:  # the sender closed the stream
                    return
                for obs, nav in stream.feed(chunk):
                    yield obs, merge(nav), None
    path = Path(source)
    if not path.exists():
        raise InputError(path, "observation file not found")
    state: dict[str, float] = {}
    if is_ubx(path):
        stream = UbxStream(str(path))
        merge = _NavMerge(files)
        with open_decompressed(path) as f:
            data = f.read()
        for i in range(0, len(data), CHUNK):
            for obs, nav in stream.feed(data[i : i + CHUNK]):
                _pace(int(obs.epoch_time_ns[0]), state, pace)
                yield obs, merge(nav), None
        return
    if files is None:
        raise FgnssError(f"{path}: no navigation file given (--nav)")
    obs_all = read_obs(path)
    n_warn = len(obs_all.warnings)
    obs_all = order_epochs(obs_all)  # sorted, de-duplicated, misdated epochs flagged
    for w in obs_all.warnings[n_warn:]:
        log.warning(w)
    frames = None
    if drive is not None:
        frames = iter_frames(  # with the scans since the last epoch, for online odometry
            obs_all.epoch_time_ns, drive.scans(), drive.attitude(), tolerance_s,
            since_s=SCANS_SINCE_S,
        )  # fmt: skip
    for e in range(obs_all.n_epochs):
        fr = None if frames is None else next(frames)
        if obs_all.epoch_status[e]:
            continue  # a damaged record: the reader already warned
        _pace(int(obs_all.epoch_time_ns[e]), state, pace)
        yield obs_all.epoch(e), files, fr
