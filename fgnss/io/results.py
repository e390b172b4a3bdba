"""Result writers: `<method>.csv`, `<method>.pos` (RTKLIB layout), `satellites.csv`,
`metrics.json`, `config.yaml`. Files are written to a temporary name and renamed, so an
interrupted run never leaves a half-written file."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from fgnss import __version__
from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation

SOLUTION_COLUMNS = (
    "gps_week",
    "tow_s",
    "x_ecef_m",
    "y_ecef_m",
    "z_ecef_m",
    "lat_deg",
    "lon_deg",
    "h_m",
    "n_sats",
    "n_excluded",
    "hdop",
    "status",
)


@contextmanager
def atomic_write(path: Path) -> Iterator[IO[str]]:
    """Write `path` through a temporary file renamed on success."""
    tmp = path.with_name(path.name + ".part")
    with tmp.open("w", newline="\n") as f:
        yield f
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def _num(v: float, fmt: str) -> str:
    return "nan" if not np.isfinite(v) else format(v, fmt)


def write_solution_csv(
    path: Path,
    week: npt.ArrayLike,
    tow_s: npt.ArrayLike,
    x_ecef_m: npt.NDArray[np.float64],
    n_sats: npt.ArrayLike,
    n_excluded: npt.ArrayLike,
    hdop: npt.ArrayLike,
    status: npt.ArrayLike,
) -> None:
    """One row per input epoch, failures included (NaN coordinates, status says why)."""
    llh = ecef_to_geodetic(np.where(np.isfinite(x_ecef_m), x_ecef_m, 0.0))
    llh[~np.all(np.isfinite(x_ecef_m), axis=1)] = np.nan
    with atomic_write(path) as f:
        f.write(",".join(SOLUTION_COLUMNS) + "\n")
        for i, (w, t) in enumerate(zip(np.asarray(week), np.asarray(tow_s), strict=True)):
            x = x_ecef_m[i]
            f.write(
                f"{int(w)},{t:.3f},{_num(x[0], '.4f')},{_num(x[1], '.4f')},{_num(x[2], '.4f')},"
                f"{_num(llh[i, 0], '.9f')},{_num(llh[i, 1], '.9f')},{_num(llh[i, 2], '.4f')},"
                f"{int(np.asarray(n_sats)[i])},{int(np.asarray(n_excluded)[i])},"
                f"{_num(float(np.asarray(hdop)[i]), '.2f')},{np.asarray(status)[i]}\n"
            )


def write_pos(
    path: Path,
    week: npt.ArrayLike,
    tow_s: npt.ArrayLike,
    x_ecef_m: npt.NDArray[np.float64],
    cov_ecef_m2: npt.NDArray[np.float64],
    n_sats: npt.ArrayLike,
    method: str,
    inputs: list[str],
) -> None:
    """RTKLIB .pos (lat/lon/height, GPST week/TOW, Q=5 single) of the solved epochs."""
    good = np.all(np.isfinite(x_ecef_m), axis=1)
    llh = ecef_to_geodetic(np.where(good[:, None], x_ecef_m, 0.0))
    rot = enu_rotation(llh[:, 0], llh[:, 1])
    cov = np.where(np.isfinite(cov_ecef_m2), cov_ecef_m2, 0.0)
    q = np.einsum("nij,njk,nlk->nil", rot, cov, rot)  # ENU covariance
    with atomic_write(path) as f:
        f.write(f"% program   : fgnss {__version__} ({method})\n")
        for p in inputs:
            f.write(f"% inp file  : {p}\n")
        f.write(
            "% pos mode  : Single\n% (lat/lon/height=WGS84/ellipsoidal,Q=1:fix,2:float,"
            "3:sbas,4:dgps,5:single,6:ppp,ns=# of satellites)\n"
        )
        f.write(
            "%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   "
            "sdn(m)   sde(m)   sdu(m)  sdne(m)  sdeu(m)  sdun(m) age(s)  ratio\n"
        )
        wk, tw, ns = np.asarray(week), np.asarray(tow_s), np.asarray(n_sats)
        for i in np.flatnonzero(good):
            qi = q[i]
            sd = np.sqrt(np.maximum(np.diag(qi), 0.0))

            def sgn(v: float) -> float:
                return float(np.sign(v) * np.sqrt(abs(v)))

            f.write(
                f"{int(wk[i]):4d} {tw[i]:11.3f}   {llh[i, 0]:14.9f} {llh[i, 1]:14.9f} "
                f"{llh[i, 2]:10.4f}   5 {int(ns[i]):3d} {sd[1]:8.4f} {sd[0]:8.4f} {sd[2]:8.4f} "
                f"{sgn(qi[1, 0]):8.4f} {sgn(qi[0, 2]):8.4f} {sgn(qi[2, 1]):8.4f}   0.00    0.0\n"
            )


RUN_MARKER = ".fgnss-run"


def prepare_out_dir(out: Path, force: bool = False) -> None:
    """Create the output folder, refusing one that holds files fgnss did not write there
    (an earlier fgnss run in it is overwritten; `force` allows any folder)."""
    from fgnss.errors import FgnssError

    if out.exists() and not out.is_dir():
        raise FgnssError(f"{out}: output path exists and is not a folder")
    if out.is_dir() and not force and not (out / RUN_MARKER).exists() and any(out.iterdir()):
        raise FgnssError(
            f"{out}: output folder already exists and holds files fgnss did not write; "
            "choose a new --out or pass --force to write into it"
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / RUN_MARKER).write_text(f"fgnss {__version__}\n")


def write_json(path: Path, data: dict[str, Any]) -> None:
    with atomic_write(path) as f:
        json.dump(data, f, indent=2, allow_nan=False, default=_json_default)
        f.write("\n")


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_text(path: Path, text: str) -> None:
    with atomic_write(path) as f:
        f.write(text)
