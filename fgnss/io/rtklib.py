"""Readers of RTKLIB outputs: `.pos` solutions (ECEF or geodetic, GPST week/TOW) and the
`$SAT` records of `.pos.stat` files, for parity checks against RTKLIB."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError
from fgnss.gnss.files import require_text
from fgnss.gnss.frames import geodetic_to_ecef
from fgnss.gnss.time import from_week_tow


@dataclass
class RtklibPos:
    t_ns: npt.NDArray[np.int64]  # solution time (GPST)
    x_ecef_m: npt.NDArray[np.float64]
    q: npt.NDArray[np.int64]
    ns: npt.NDArray[np.int64]


def read_rtklib_pos(path: str | Path) -> RtklibPos:
    """Read an RTKLIB .pos file in `week tow` time format (ECEF or lat/lon/height)."""
    p = Path(path)
    require_text(p, "an RTKLIB .pos file")
    try:
        lines = p.read_text(errors="replace").splitlines()
    except OSError as err:
        raise InputError(p, f"cannot read: {err.strerror}") from err
    ecef = any("x-ecef" in ln for ln in lines if ln.startswith("%"))
    rows = []
    for i, ln in enumerate(lines, start=1):
        if not ln.strip() or ln.startswith("%"):
            continue
        parts = ln.split()
        try:
            rows.append([float(v) for v in parts[:7]])
        except ValueError as err:
            raise InputError(p, f"not a week/TOW solution row: {ln[:40]!r}", i) from err
    a = np.array(rows, dtype=np.float64).reshape(-1, 7)
    t = from_week_tow(a[:, 0].astype(np.int64), a[:, 1])
    xyz = a[:, 2:5] if ecef else geodetic_to_ecef(a[:, 2:5])
    return RtklibPos(t, xyz, a[:, 5].astype(np.int64), a[:, 6].astype(np.int64))


@dataclass
class RtklibSat:
    t_ns: npt.NDArray[np.int64]
    sat: npt.NDArray[np.str_]
    az_deg: npt.NDArray[np.float64]
    el_deg: npt.NDArray[np.float64]
    residual_m: npt.NDArray[np.float64]
    valid: npt.NDArray[np.bool_]


def read_rtklib_stat(path: str | Path) -> RtklibSat:
    """The `$SAT` records (per satellite az/el/residual) of an RTKLIB .pos.stat file."""
    p = Path(path)
    week, tow, sat, az, el, res, vs = [], [], [], [], [], [], []
    with p.open() as f:
        for ln in f:
            if not ln.startswith("$SAT"):
                continue
            v = ln.split(",")
            week.append(int(v[1]))
            tow.append(float(v[2]))
            sat.append(v[3])
            az.append(float(v[5]))
            el.append(float(v[6]))
            res.append(float(v[7]))
            vs.append(v[9] == "1")
    return RtklibSat(
        from_week_tow(np.array(week), np.array(tow)),
        np.array(sat),
        np.array(az),
        np.array(el),
        np.array(res),
        np.array(vs, dtype=bool),
    )
