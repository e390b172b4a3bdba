"""The map gate (no I/O): the accumulated static map seen from the antenna, as a height map's
skyline (an exact test of the antenna -> satellite ray against solid columns) or as Kumar's
panorama image (`criteria.panorama_image` on the map's points).

Height map: the map's points (antenna-centred ENU, m) fall into vertical columns of
`gating.map_cell_m`; a column is solid from the ground to its highest point, so the ray at
elevation `el` towards azimuth `az` is blocked when some column along that azimuth reaches
above it: when `el` is below the skyline (the highest column elevation per azimuth bin).
A column whose highest voxel was only ever seen at the scanner's top beam (`cut`) goes on
above what was seen, as a bus cut by the top beam does in Wen et al.; unlike a bus's class,
a facade's height is unknown, so the sky between the seen top and the top raised by
`gating.facade_extension_m` is decided by C/N0 (`skyline_criterion`), and only where the
raised part is wider than a pole (`_EXT_MIN_WIDTH_M` across).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

EMPTY_DEG = -90.0  # the skyline where the map has nothing
_EXT_MIN_WIDTH_M = 2.0  # a raised (extended) top counts only this wide, or wider (m)
BUILDING = "nlos_building"


@dataclass
class Skyline:
    """Per azimuth bin (deg from north, clockwise): the highest elevation (deg) of the map's
    columns as seen (`el_deg`), as raised where the top beam cut them (`raised_deg`, >=
    `el_deg`), and the horizontal distance of the highest seen column (m)."""

    bin_deg: float
    el_deg: FloatArray
    dist_m: FloatArray
    raised_deg: FloatArray

    def at(self, az_deg: FloatArray) -> FloatArray:
        """The skyline elevation (deg) at azimuths."""
        n = self.el_deg.size
        return np.asarray(self.el_deg[np.floor(az_deg / self.bin_deg).astype(int) % n])


def _bins(
    n: int, bin_deg: float, az: FloatArray, el: FloatArray, d: FloatArray, cell_m: float
) -> tuple[FloatArray, FloatArray]:
    """The highest `el` per azimuth bin and its `d` (EMPTY_DEG / nan where empty); each
    column covers the bins of its width (`cell_m` at distance `d`), not only its centre's."""
    sky = np.full(n, EMPTY_DEG)
    dist = np.full(n, np.nan)
    if az.size:
        half = np.degrees(np.arctan2(0.5 * cell_m, d))
        b0 = np.floor((az - half) / bin_deg).astype(np.int64)
        b1 = np.floor((az + half) / bin_deg).astype(np.int64)
        width = np.minimum(b1 - b0 + 1, n)
        col = np.repeat(np.arange(az.size), width)
        offs = np.arange(col.size) - np.repeat(np.cumsum(width) - width, width)
        b = (b0[col] + offs) % n
        e = el[col]
        order = np.lexsort((e, b))  # by bin, then elevation: the last of a bin is its top
        bs = b[order]
        last = np.flatnonzero(np.r_[bs[1:] != bs[:-1], True])
        sky[bs[last]] = e[order][last]
        dist[bs[last]] = d[col][order][last]
    return sky, dist


def _wide_runs(
    mask: BoolArray, dist_m: FloatArray, bin_deg: float, min_width_m: float
) -> BoolArray:
    """The runs of a circular 1-D mask that span at least `min_width_m` across at their
    median distance (a facade, not a pole or a sign)."""
    n = mask.size
    if mask.all() or not mask.any():
        return mask.copy()
    start = int(np.flatnonzero(~mask)[0])  # rotate so that no run wraps around
    m = np.roll(mask, -start)
    d = np.roll(dist_m, -start)
    edges = np.diff(np.r_[0, m.astype(np.int8), 0])
    keep = np.zeros(n, dtype=bool)
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
        width_m = np.radians((b - a) * bin_deg) * float(np.nanmedian(d[a:b]))
        keep[a:b] = width_m >= min_width_m
    return np.roll(keep, start)


CUT_REACH_CELLS = 2  # a column's top counts as cut when a cut top this many cells away ...
CUT_DZ_M = 1.0  # ... lies within this height of it


def _cut_along(ij: npt.NDArray[np.int64], top_m: FloatArray, cut: BoolArray) -> BoolArray:
    """Column tops cut by the top beam, including those next to a cut top at about their
    height: along a facade the top beam's returns fall into every second or third column
    (1 Hz scans, beams 1.33 deg apart), the columns between them get their highest point from
    the next beam down, and a facade whose top was never seen would break into runs too
    short to be raised."""
    out = cut.copy()
    if not cut.any() or cut.all():
        return out
    cut_key = (ij[cut, 0] << 32) + (ij[cut, 1] & 0xFFFFFFFF)
    order = np.argsort(cut_key)
    keys, z_cut = cut_key[order], top_m[cut][order]
    todo = np.flatnonzero(~cut)
    r = CUT_REACH_CELLS
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            if not todo.size:
                return out
            q = ((ij[todo, 0] + di) << 32) + ((ij[todo, 1] + dj) & 0xFFFFFFFF)
            j = np.minimum(np.searchsorted(keys, q), keys.size - 1)
            hit = (keys[j] == q) & (np.abs(z_cut[j] - top_m[todo]) <= CUT_DZ_M)
            out[todo[hit]] = True
            todo = todo[~hit]
    return out


def skyline(
    points_enu: FloatArray,
    cut: BoolArray,
    cell_m: float = 0.5,
    extension_m: float = 20.0,
    bin_deg: float = 0.5,
    max_range_m: float = 60.0,
) -> Skyline:
    """The skyline of map points (N, 3; ENU at the antenna, m) with their `cut` flags."""
    n = round(360.0 / bin_deg)
    d_h = np.hypot(points_enu[:, 0], points_enu[:, 1])
    # below the antenna nothing hides a satellite above the horizon, nor changes a top above it
    keep = (d_h > cell_m) & (d_h <= max_range_m) & (points_enu[:, 2] > 0.0)
    p, c = points_enu[keep], cut[keep]
    if not p.size:
        empty = np.full(n, EMPTY_DEG)
        return Skyline(bin_deg, empty, np.full(n, np.nan), empty.copy())
    ij = np.floor(p[:, :2] / cell_m).astype(np.int64)
    key = (ij[:, 0] << 32) + (ij[:, 1] & 0xFFFFFFFF)
    order = np.lexsort((p[:, 2], key))
    ks = key[order]
    top = order[np.flatnonzero(np.r_[ks[1:] != ks[:-1], True])]  # each column's highest point
    tp, tc = p[top], _cut_along(ij[top], p[top, 2], c[top])
    d = np.hypot(tp[:, 0], tp[:, 1])
    az = np.degrees(np.arctan2(tp[:, 0], tp[:, 1])) % 360.0
    el_seen = np.degrees(np.arctan2(tp[:, 2], d))
    sky, dist = _bins(n, bin_deg, az, el_seen, d, cell_m)
    raised = sky.copy()
    if extension_m > 0 and np.any(tc):
        el_up = np.degrees(np.arctan2(tp[tc, 2] + extension_m, d[tc]))
        sky_up, d_up = _bins(n, bin_deg, az[tc], el_up, d[tc], cell_m)
        wide = _wide_runs(sky_up > sky, d_up, bin_deg, _EXT_MIN_WIDTH_M)
        raised = np.where(wide, sky_up, sky)
    return Skyline(bin_deg, sky, dist, raised)


def behind_vehicles(sky: Skyline, corners_enu: list[FloatArray], near_m: float) -> Skyline:
    """The sky behind vehicles closer than `near_m`: where a vehicle hides the street side
    and the map knows nothing higher behind it (its seen skyline no higher than the
    vehicle's top edge), the scene above is unknown; it is marked raised to the zenith, so
    C/N0 decides there as above a facade's unseen top. `corners_enu`: per vehicle its
    footprint's top corners (4, 3; ENU at the antenna, m)."""
    raised = sky.raised_deg.copy()
    n = raised.size
    for c in corners_enu:
        d = np.hypot(c[:, 0], c[:, 1])
        if float(d.min()) > near_m:
            continue
        az = np.degrees(np.arctan2(c[:, 0], c[:, 1])) % 360.0
        rel = (az - az[0] + 540.0) % 360.0 - 180.0
        lo, hi = az[0] + rel.min(), az[0] + rel.max()
        top = float(np.degrees(np.arctan2(c[:, 2], d)).min())
        b = np.arange(int(np.floor(lo / sky.bin_deg)), int(np.floor(hi / sky.bin_deg)) + 1) % n
        hidden = b[sky.el_deg[b] <= top + 1.0]
        raised[hidden] = 90.0
    return Skyline(sky.bin_deg, sky.el_deg, sky.dist_m, raised)


LOS_QUANTILE = 75.0  # the line-of-sight level: this percentile of the candidates' C/N0
MIN_LEVEL_SATS = 3  # fewer candidates: no level (the unknown band stays uncertain)


def los_cn0_offset(
    cn0_dbhz: FloatArray,
    el_deg: FloatArray,
    candidates: BoolArray,
    slope_db: float,
    quantile: float = LOS_QUANTILE,
    min_sats: int = MIN_LEVEL_SATS,
) -> float:
    """The epoch's line-of-sight C/N0 level (dB-Hz at the horizon): the `quantile`
    percentile of C/N0 - slope x sin(el) over the `candidates`, NaN with fewer than
    `min_sats`. Over every satellite the map does not block (open sky and the unknown band)
    an upper quantile: the NLOS among them are the weak ones, and line of sight is the
    strongest a signal gets; over clear sky alone (all line of sight) the median."""
    ok = candidates & np.isfinite(cn0_dbhz)
    if ok.sum() < min_sats:
        return float("nan")
    rel = cn0_dbhz[ok] - slope_db * np.sin(np.radians(el_deg[ok]))
    return float(np.percentile(rel, quantile))


def skyline_criterion(
    az_deg: FloatArray,
    el_deg: FloatArray,
    cn0_dbhz: FloatArray,
    sky: Skyline,
    yaw_sigma_deg: float = 0.2,
    pos_sigma_m: float = 0.3,
    margin_deg: float = 1.0,
    cn0_slope_db: float = 12.0,
    cn0_drop_db: float = 5.0,
) -> tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]:
    """Labels from the skyline, within the azimuth uncertainty (yaw sigma plus half a bin)
    and an elevation margin (`margin_deg` plus the angle `pos_sigma_m` subtends at the
    blocking column):

    - below the seen skyline: `nlos_building` (`map_ray`); at it: `uncertain` (`map_margin`);
    - between the seen top and the raised one (a facade whose top the scanner never saw):
      the height is unknown, so C/N0 decides: `nlos_building` (`map_facade`) when it is more
      than `cn0_drop_db` below the epoch's line-of-sight level (`los_cn0_offset`: the median
      over the satellites above even the raised skyline when there are two, else the upper
      quartile over all the map does not block; + `cn0_slope_db` x sin(el)), else `los`
      (`facade_cn0_los`); `uncertain` (`map_facade`) when too few satellites give a level;
    - above: `los`."""
    n_sat = az_deg.shape[0]
    label = np.full(n_sat, "los", dtype="<U13")
    reason = np.full(n_sat, "", dtype="<U14")
    n = sky.el_deg.size
    half = int(np.ceil(yaw_sigma_deg / sky.bin_deg))
    centre = np.floor(az_deg / sky.bin_deg).astype(np.int64)
    win = (centre[:, None] + np.arange(-half, half + 1)[None, :]) % n
    lo = sky.el_deg[win].min(axis=1)
    hi_bin = win[np.arange(n_sat), np.argmax(sky.el_deg[win], axis=1)]
    hi = sky.el_deg[hi_bin]
    raised = sky.raised_deg[win].max(axis=1)
    d_hi = np.nan_to_num(sky.dist_m[hi_bin], nan=1e9)
    m = margin_deg + np.degrees(np.arctan(pos_sigma_m / np.maximum(d_hi, 1e-3)))
    nlos = el_deg < lo - m
    unc = ~nlos & (el_deg <= hi + m) & (hi > EMPTY_DEG)
    band = ~nlos & ~unc & (el_deg <= raised + m) & (raised > hi)
    # the line-of-sight level from the satellites above even the raised skyline (clear sky:
    # line of sight), else from every satellite the map does not block
    clear = ~nlos & ~unc & ~band & np.isfinite(cn0_dbhz)
    level = (
        los_cn0_offset(cn0_dbhz, el_deg, clear, cn0_slope_db, quantile=50.0, min_sats=2)
        if clear.sum() >= 2
        else los_cn0_offset(cn0_dbhz, el_deg, ~nlos & ~unc, cn0_slope_db)
    )
    label[nlos] = BUILDING
    reason[nlos] = "map_ray"
    label[unc] = "uncertain"
    reason[unc] = "map_margin"
    if np.isfinite(level):
        weak = cn0_dbhz < level + cn0_slope_db * np.sin(np.radians(el_deg)) - cn0_drop_db
        label[band & weak] = BUILDING
        reason[band] = np.where(weak[band], "map_facade", "facade_cn0_los")
    else:
        label[band] = "uncertain"
        reason[band] = "map_facade"
    return label, reason
