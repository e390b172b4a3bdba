"""RINEX 3.04 writers (observation and GPS/BeiDou navigation), read back by fgnss.gnss.rinex."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
import numpy.typing as npt

from fgnss.gnss.ephemeris_types import KEPLER_FIELDS, KeplerEphemerides
from fgnss.gnss.time import BDT_MINUS_GPST_S, NS_PER_S, ns_to_datetime
from fgnss.io.results import atomic_write


def _hdr(f: IO[str], text: str, label: str) -> None:
    f.write(f"{text:<60s}{label:<20s}\n")


def _epoch_fields(t_ns: int) -> str:
    t = ns_to_datetime(t_ns)
    return f"{t.year:04d} {t.month:02d} {t.day:02d} {t.hour:02d} {t.minute:02d} {t.second:02d}"


def _num(v: float) -> str:
    return f"{v:19.12E}"


def write_nav(
    path: Path, kep: KeplerEphemerides, iono: dict[str, npt.NDArray[np.float64]], leap_s: int
) -> None:
    """RINEX 3.04 mixed navigation file of Kepler records (GPS, Galileo, BeiDou, QZSS)."""
    with atomic_write(path) as f:
        _hdr(f, "     3.04           N: GNSS NAV DATA    M: MIXED", "RINEX VERSION / TYPE")
        _hdr(f, "fgnss simulate", "PGM / RUN BY / DATE")
        for model, a_key, b_key in (("GPS", "GPSA", "GPSB"), ("BDS", "BDSA", "BDSB")):
            if model in iono:
                c = [float(x) for x in iono[model]]
                for key, vals in ((a_key, c[:4]), (b_key, c[4:])):
                    _hdr(f, f"{key} " + "".join(f"{v:12.4E}" for v in vals), "IONOSPHERIC CORR")
        _hdr(f, f"{leap_s:6d}", "LEAP SECONDS")
        _hdr(f, "", "END OF HEADER")
        for i in range(len(kep)):
            sys = str(kep.sys[i])
            toc = int(kep.toc_ns[i]) + (BDT_MINUS_GPST_S * NS_PER_S if sys == "C" else 0)
            vals = [float(kep.values[k][i]) for k in KEPLER_FIELDS]
            f.write(
                f"{sys}{int(kep.prn[i]):02d} {_epoch_fields(toc)}"
                + "".join(_num(v) for v in vals[:3])
                + "\n"
            )
            for k in range(3, len(vals), 4):
                f.write("    " + "".join(_num(v) for v in vals[k : k + 4]) + "\n")


@dataclass
class ObsRecord:
    """One satellite's observations at one epoch, in the order of the header's types."""

    sat: str  # e.g. "G05"
    values: list[float]  # NaN = blank
    lli: list[int] | None = None  # per value: the loss-of-lock digit (0: none written)


def write_obs(
    path: Path,
    obs_types: dict[str, list[str]],
    epochs: Iterable[tuple[int, list[ObsRecord]]],
    approx_xyz_m: npt.ArrayLike,
    marker: str = "FGNSS-SIM",
    interval_s: float = 1.0,
) -> int:
    """RINEX 3.04 observation file; epochs are (GPST ns, records). Returns the epoch count."""
    n = 0
    xyz = np.asarray(approx_xyz_m, dtype=np.float64)
    with atomic_write(path) as f:
        _hdr(f, "     3.04           OBSERVATION DATA    M: MIXED", "RINEX VERSION / TYPE")
        _hdr(f, "fgnss simulate", "PGM / RUN BY / DATE")
        _hdr(f, marker, "MARKER NAME")
        _hdr(f, "".join(f"{v:14.4f}" for v in xyz), "APPROX POSITION XYZ")
        _hdr(f, "".join(f"{0.0:14.4f}" for _ in range(3)), "ANTENNA: DELTA H/E/N")
        for sys, types in obs_types.items():
            _hdr(f, f"{sys}  {len(types):3d} " + " ".join(types), "SYS / # / OBS TYPES")
        _hdr(f, f"{interval_s:10.3f}", "INTERVAL")
        first = True
        body: list[str] = []
        for t_ns, recs in epochs:
            t = ns_to_datetime(t_ns)
            if first:
                _hdr(
                    f,
                    f"  {t.year:04d}    {t.month:02d}    {t.day:02d}    {t.hour:02d}"
                    f"    {t.minute:02d}"
                    f"   {t.second + (t_ns % NS_PER_S) / 1e9:10.7f}     GPS",
                    "TIME OF FIRST OBS",
                )
                _hdr(f, "", "END OF HEADER")
                first = False
            sec = t.second + (t_ns % NS_PER_S) / NS_PER_S
            body.append(
                f"> {t.year:04d} {t.month:02d} {t.day:02d} {t.hour:02d} {t.minute:02d}"
                f"{sec:11.7f}  0{len(recs):3d}\n"
            )
            for r in recs:
                lli = r.lli or [0] * len(r.values)
                fields = "".join(
                    f"{v:14.3f}{str(f) if f else ' '} " if np.isfinite(v) else " " * 16
                    for v, f in zip(r.values, lli, strict=True)
                ).rstrip()
                body.append(f"{r.sat}{fields}\n")
            n += 1
            if len(body) > 5000:
                f.write("".join(body))
                body.clear()
        if first:
            _hdr(f, "", "END OF HEADER")
        f.write("".join(body))
    return n
