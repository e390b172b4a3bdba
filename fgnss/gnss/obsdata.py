"""Observations in memory (`ObsData`: one row per epoch and satellite, every observation
type) as the RINEX and UBX readers produce them, and their ordering (`order_epochs`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt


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
    warnings: list[str] = field(default_factory=list)  # what the header got wrong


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
    # per row and type, for the phase (L) columns; None when the source has none:
    lli: npt.NDArray[np.int8] | None = None  # RINEX loss-of-lock indicator (bit 0: slip)
    lock_s: npt.NDArray[np.float64] | None = None  # u-blox lock time (s), NaN if unknown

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
            lli=None if self.lli is None else self.lli[rows],
            lock_s=None if self.lock_s is None else self.lock_s[rows],
        )

    def column(self, obs_type: str) -> npt.NDArray[np.float64]:
        """One observation type for every row (NaN where absent)."""
        if obs_type not in self.types:
            return np.full(self.values.shape[0], np.nan)
        return self.values[:, self.types.index(obs_type)]


OUTLIER_MIN_S = 2 * 86400.0  # an epoch this far from the drive's median time (at least)


def _quartiles(s: npt.NDArray[np.float64]) -> tuple[float, float]:
    """The first and third quartiles of sorted values (np.percentile's linear rule, without
    the 20 ms import of numpy.ma it costs)."""
    out = []
    for q in (0.25, 0.75):
        pos = q * (s.size - 1)
        lo = int(pos)
        hi = min(lo + 1, s.size - 1)
        out.append(float(s[lo] + (s[hi] - s[lo]) * (pos - lo)))
    return out[0], out[1]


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
        q1, q3 = _quartiles(np.sort(t.astype(np.float64)))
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
        lli=None if obs.lli is None else obs.lli[rows],
        lock_s=None if obs.lock_s is None else obs.lock_s[rows],
    )
