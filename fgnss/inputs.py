"""The run's inputs beyond the GNSS files themselves: observations from RINEX or a u-blox
log (by content), static obstacle boxes (CSV) and the epochs an RTKLIB .pos holds."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.errors import FgnssError, InputError
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.files import DESCRIPTION, content_kind, require_text
from fgnss.gnss.obsdata import ObsData
from fgnss.gnss.observables import EpochBatch, prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_nav, read_navs
from fgnss.io.ubx import UbxLog, is_ubx, read_ubx

if TYPE_CHECKING:  # the gate is imported where used (scipy.ndimage via the LiDAR stage)
    from fgnss.gating.gate import EpochObstacles


log = logging.getLogger(__name__)


def read_drive(
    obs_path: Path, nav_paths: list[Path], cfg: Config
) -> tuple[EpochBatch, NavData, UbxLog | None, dict[str, float]]:
    """A drive's GNSS files (read_inputs) through the measurement model, with the time each
    step took (s)."""
    t0 = time.perf_counter()
    obs, nav, ubx = read_inputs(obs_path, nav_paths)
    t1 = time.perf_counter()
    batch = prepare_epochs(obs, nav, cfg.gnss)
    return batch, nav, ubx, {"read_s": t1 - t0, "model_s": time.perf_counter() - t1}


def read_inputs(obs_path: Path, nav_paths: list[Path]) -> tuple[ObsData, NavData, UbxLog | None]:
    """Observations from RINEX or a u-blox log (by content), ephemerides from the nav files
    and/or the log's RXM-SFRBX."""
    kind = content_kind(obs_path)  # a gzip'd u-blox log is a u-blox log
    if kind in ("missing", "folder", "empty", "zeros", "nmea", "rinex_nav", "binary"):
        what = "observation file not found" if kind == "missing" else DESCRIPTION[kind]
        hint = "" if kind == "missing" else "; --obs takes RINEX observations or a u-blox log"
        raise InputError(obs_path, what + hint)
    for p in nav_paths:
        k = content_kind(p)
        if k in ("missing", "folder", "empty", "zeros", "nmea", "rinex_obs", "ubx", "binary"):
            what = "navigation file not found" if k == "missing" else DESCRIPTION[k]
            raise InputError(p, what + ("" if k == "missing" else "; --nav takes RINEX nav files"))
    if kind == "ubx" and is_ubx(obs_path):
        ubx = read_ubx(obs_path)
        if ubx.obs is None:
            raise InputError(
                obs_path, f"u-blox log holds no RXM-RAWX observations ({ubx.stats.by_type})"
            )
        parts = [ubx.nav] + [read_nav(p) for p in nav_paths]
        nav = NavData.merge(parts)
        if len(nav.kepler) == 0 and len(nav.glonass) == 0:
            raise InputError(
                obs_path, "no ephemeris: the log has no decodable RXM-SFRBX and no --nav was given"
            )
        return ubx.obs, nav, ubx
    if not nav_paths:
        raise FgnssError(f"{obs_path}: no navigation file given (--nav)")
    return read_obs(obs_path), read_navs(list(nav_paths)), None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


OBSTACLE_COLUMNS = ("e_m", "n_m", "u_m", "length_m", "width_m", "height_m", "yaw_deg")


def read_obstacles_file(path: Path, n_epochs: int) -> list[EpochObstacles | None]:
    """Static boxes for every epoch: CSV `e_m,n_m,u_m,length_m,width_m,height_m,yaw_deg` (base
    centre in ENU relative to the antenna, yaw of the long axis counter-clockwise from east)."""
    from fgnss.gating.criteria import BoxENU
    from fgnss.gating.gate import EpochObstacles

    require_text(path, "an obstacles CSV")
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as err:
        raise InputError(path, f"cannot read obstacles: {err.strerror}") from err
    rows = [(i, ln) for i, ln in enumerate(lines, start=1) if ln.strip() and not ln.startswith("#")]
    if rows and not any(_is_number(c) for c in rows[0][1].split(",")):
        rows = rows[1:]  # a header row: no field is a number (later rows must be all numbers)
    boxes = []
    for i, ln in rows:
        try:
            vals = [float(x) for x in ln.split(",")]
        except ValueError as err:
            raise InputError(
                path, f"expected numbers {','.join(OBSTACLE_COLUMNS)}: {ln[:80]!r}", i
            ) from err
        if len(vals) != len(OBSTACLE_COLUMNS) or not all(np.isfinite(vals)):
            raise InputError(
                path, f"expected 7 finite numbers {','.join(OBSTACLE_COLUMNS)}: {ln[:80]!r}", i
            )
        e, n, u, ln_m, w, h, yaw = vals
        if ln_m <= 0 or w <= 0 or h <= 0:
            raise InputError(path, f"length, width and height must be > 0: {ln[:80]!r}", i)
        yr = np.radians(yaw)
        perp = np.array([-np.sin(yr), np.cos(yr)])
        side = 1.0 if float(np.dot([e, n], perp)) >= 0 else -1.0  # the antenna is on the other side
        near = np.array([e, n]) - side * w / 2 * perp
        ax = np.array([np.cos(yr), np.sin(yr)]) * ln_m / 2
        edge = np.array([[*(near - ax), u + h], [*(near + ax), u + h]])
        boxes.append(BoxENU(np.array([e, n, u + h / 2]), float(yr), ln_m, w, u, u + h, edge))
    if not boxes:
        raise InputError(path, "no obstacle rows")
    ob = EpochObstacles(boxes)
    return [ob] * n_epochs


def rtklib_epochs(pos_path: Path, t_ns: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """Epochs (by receiver time, nearest within 0.5 s) that an RTKLIB .pos file holds."""
    from fgnss.io.rtklib import read_rtklib_pos

    ref = read_rtklib_pos(pos_path)
    j = np.clip(np.searchsorted(t_ns, ref.t_ns), 1, len(t_ns) - 1)
    j = np.where(np.abs(t_ns[j - 1] - ref.t_ns) < np.abs(t_ns[j] - ref.t_ns), j - 1, j)
    close = np.abs(t_ns[j] - ref.t_ns) < 500_000_000
    mask = np.zeros(len(t_ns), dtype=bool)
    mask[j[close]] = True
    return mask
