"""Tall-vehicle detection in one LiDAR scan (Wen, Zhang & Hsu 2019, Section III), no I/O.

Pipeline: sanitise (NaN/inf, units, size) -> range and ego crop -> ground removal -> Euclidean
clustering -> oriented boxes -> classification (Alg. 2) -> height extension -> top edge E-F.

- Ground removal: a local ground height per 1 m cell (the lowest point of the 5 x 5 cells
  around it, or the scan's road plane where that lowest point is no road), so slopes and
  kerbs (lower than `ground_height_m`) are handled; points higher
  than `max_height_m` above the ground are dropped (trees, upper facades).
- Euclidean clustering (Alg. 1) as connected components of occupied `cluster_cell_m` cells
  (8-connectivity): points closer than one cell end up in one cluster; scipy.ndimage.label does
  it in a few milliseconds where a point-wise DBSCAN takes most of a second.
- Boxes (eq. 1): the rectangle whose edges the points hug best (L-shape closeness criterion;
  it finds the orientation of a bus seen as an "L" or as one side), z from the local ground to
  the top.
  A bus seen from one side is completed away from the sensor to the class width.
- Classification (Alg. 2): footprint within a class's length/width ranges, enough points, a
  point spread along the long axis above `min_spread_m` (eq. 2-3), an observed height that
  is plausible for a vehicle (not a facade), reached along half its length or more (a car
  merged with a pole is tall at one spot only). The class decides the true height ("height
  extension"): the HDL-32E's +10.67 deg upper beam sees only ~2.5 m of a bus 3 m away, so a
  long vehicle whose top is cut by the field of view takes `default_tall_class`.
- The top edge E-F is the top edge of the box face that looks at the sensor.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from fgnss.config import LidarConfig

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]
_ANGLES = np.radians(np.arange(0.0, 90.0, 1.0))
_ROT = np.stack([np.cos(_ANGLES), np.sin(_ANGLES)])  # (2, A)
_ROT_PERP = np.stack([-np.sin(_ANGLES), np.cos(_ANGLES)])


@dataclass
class Obstacle:
    """A detected vehicle in the LiDAR frame (m, rad). `height_m` is after height extension."""

    cls: str
    score: float
    center_m: FloatArray  # centre of the extended box
    yaw_rad: float  # of the long axis, in (-pi/2, pi/2]
    length_m: float
    width_m: float
    height_m: float
    base_z_m: float
    observed_height_m: float
    n_points: int
    spread_m: float
    top_edge_m: FloatArray  # (2, 3): E and F
    track_id: int = -1
    predicted: bool = False

    def corners_xy(self) -> FloatArray:
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        hl, hw = self.length_m / 2, self.width_m / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return self.center_m[:2] + local @ np.array([[c, s], [-s, c]])


@dataclass
class ScanResult:
    obstacles: list[Obstacle]
    n_points: int
    n_ground: int
    n_clusters: int
    warnings: list[str] = field(default_factory=list)
    clusters: list[dict[str, Any]] = field(default_factory=list)  # every box, for plots


def sanitize(points: npt.NDArray[Any], cfg: LidarConfig) -> tuple[FloatArray, list[str]]:
    """xyz (N, 3) float64 of the finite points, in metres; warnings for what was changed."""
    warn: list[str] = []
    if points.size == 0:
        return np.zeros((0, 3)), ["empty scan"]
    xyz = (
        np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64)
        if points.dtype.names
        else np.asarray(points, dtype=np.float64)[:, :3]
    )
    ok = np.all(np.isfinite(xyz), axis=1)
    if not np.all(ok):
        warn.append(f"{int((~ok).sum())} NaN/inf points dropped")
        xyz = xyz[ok]
    if xyz.shape[0] == 0:
        return xyz, [*warn, "no finite points"]
    med = float(np.median(np.linalg.norm(xyz[:, :2], axis=1)))
    if cfg.units == "mm" or (cfg.units == "auto" and med > 500.0):
        warn.append(
            f"median range {med:.0f} looks like millimetres: scaled by 1e-3 (set lidar.units)"
        )
        xyz = xyz * 1e-3
    if xyz.shape[0] > cfg.max_points:
        step = int(np.ceil(xyz.shape[0] / cfg.max_points))
        warn.append(f"{xyz.shape[0]} points > lidar.max_points: kept every {step}th")
        xyz = xyz[::step]
    return xyz, warn


def in_ego_box(xyz: FloatArray, box_m: tuple[float, float, float, float]) -> npt.NDArray[np.bool_]:
    """Points inside the ego-vehicle box x0, x1, y0, y1 (LiDAR frame, m)."""
    x0, x1, y0, y1 = box_m
    return np.asarray((xyz[:, 0] > x0) & (xyz[:, 0] < x1) & (xyz[:, 1] > y0) & (xyz[:, 1] < y1))


def in_oriented_box(
    xyz: FloatArray,
    centre_xy: tuple[float, float],
    yaw_rad: float,
    half_lw: tuple[float, float],
    z_range: tuple[float, float],
) -> npt.NDArray[np.bool_]:
    """Points inside a box: footprint centred at `centre_xy`, long axis at `yaw_rad` (from
    x), half length and width `half_lw`, between heights `z_range` (all m)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    dx, dy = xyz[:, 0] - centre_xy[0], xyz[:, 1] - centre_xy[1]
    u, v = c * dx + s * dy, -s * dx + c * dy
    z = xyz[:, 2]
    return np.asarray(
        (np.abs(u) <= half_lw[0])
        & (np.abs(v) <= half_lw[1])
        & (z >= z_range[0])
        & (z <= z_range[1])
    )


def crop(xyz: FloatArray, cfg: LidarConfig) -> FloatArray:
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = (r >= cfg.min_range_m) & (r <= cfg.max_range_m) & ~in_ego_box(xyz, cfg.ego_box_m)
    out = xyz[keep]
    if cfg.voxel_m > 0 and out.shape[0]:
        key = np.floor(out / cfg.voxel_m).astype(np.int64)
        _, first = np.unique(key, axis=0, return_index=True)
        out = out[np.sort(first)]
    return out


def _road_plane(
    x_m: FloatArray, y_m: FloatArray, zmin_m: FloatArray, radius_m: float = 30.0
) -> FloatArray | None:
    """z = a + b x + c y (m) through the cells' lowest points that lie on the road: started
    at the lower quartile of the cells within `radius_m` of the sensor, then refitted twice
    to the cells within _ROAD_FIT_M of it. None when too few cells fit."""
    near = np.hypot(x_m, y_m) <= radius_m
    if np.count_nonzero(near) < 10:
        return None
    a = np.column_stack([np.ones(x_m.size), x_m, y_m])
    coef = np.array([np.percentile(zmin_m[near], 25), 0.0, 0.0])
    for _ in range(3):
        fit = near & (np.abs(zmin_m - a @ coef) < _ROAD_FIT_M)
        if np.count_nonzero(fit) < 10:
            return None
        coef = np.linalg.lstsq(a[fit], zmin_m[fit], rcond=None)[0]
    return np.asarray(coef, dtype=np.float64)


_ROAD_FIT_M = 0.3  # cells this close to the road plane fit it (m)
_ROAD_TOL_M = 1.0  # a local ground this far above the road plane is no ground seen (m)


def ground_heights(xyz: FloatArray, cfg: LidarConfig, road_plane: bool = False) -> FloatArray:
    """Local ground height (m) under every point: the lowest point of the 5 x 5 cells around
    it; with `road_plane`, not where that is more than _ROAD_TOL_M above the scan's road
    plane — no ground was seen there (a facade seen over a bus, a pole behind a car) and
    the plane is the ground. The detector uses the plane; the movable filter of odometry
    and the map does not yet (docs/lidar.md: it costs the map gate raised facade tops)."""
    c = cfg.ground_cell_m
    ij = np.floor(xyz[:, :2] / c).astype(np.int64)
    lo = ij.min(axis=0)
    ij -= lo
    shape = tuple(ij.max(axis=0) + 1)
    zmin = np.full(shape, np.inf)
    np.minimum.at(zmin, (ij[:, 0], ij[:, 1]), xyz[:, 2])
    ground = ndimage.minimum_filter(zmin, size=5, mode="constant", cval=np.inf)
    if road_plane:
        cells = np.flatnonzero(np.isfinite(zmin))
        ci, cj = np.unravel_index(cells, shape)
        cx, cy = (ci + lo[0] + 0.5) * c, (cj + lo[1] + 0.5) * c
        plane = _road_plane(cx, cy, zmin.ravel()[cells])
        if plane is not None:  # per occupied cell: the plane where the window saw no road
            road = plane[0] + plane[1] * cx + plane[2] * cy
            flat = ground.ravel()
            flat[cells] = np.where(flat[cells] > road + _ROAD_TOL_M, road, flat[cells])
            ground = flat.reshape(shape)
    g = ground[ij[:, 0], ij[:, 1]]
    return np.where(np.isfinite(g), g, xyz[:, 2])


def grid_clusters(xy: FloatArray, cell_m: float) -> tuple[npt.NDArray[np.intp], int]:
    """Euclidean clusters of points by grid connectivity (8-neighbour cells of `cell_m`):
    a label per point (1..n) and n."""
    ij = np.floor(xy / cell_m).astype(np.int64)
    ij -= ij.min(axis=0)
    grid = np.zeros(tuple(ij.max(axis=0) + 1), dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    lab, n_lab = ndimage.label(grid, structure=np.ones((3, 3), dtype=bool))
    return np.asarray(lab[ij[:, 0], ij[:, 1]]), int(n_lab)


def movable_mask(
    xyz: FloatArray,
    cfg: LidarConfig,
    max_size_m: float,
    max_top_m: float,
    hag: FloatArray | None = None,
) -> npt.NDArray[np.bool_]:
    """Points of things that may move (N,): clusters of the points between the ground and
    `lidar.max_height_m` whose footprint fits within `max_size_m` and whose top stays below
    `max_top_m` above the ground (vehicles, people). The ground, buildings, poles and trees
    (taller, or longer) stay: the static scene odometry and maps are made of. `hag`: the
    points' heights above the ground (m) when already known (`ground_heights`)."""
    out = np.zeros(len(xyz), dtype=bool)
    if len(xyz) == 0:
        return out
    if hag is None:
        hag = xyz[:, 2] - ground_heights(xyz, cfg)
    band = np.flatnonzero((hag >= cfg.ground_height_m) & (hag < cfg.max_height_m))
    if band.size == 0:
        return out
    lab, n = grid_clusters(xyz[band, :2], cfg.cluster_cell_m)
    lo = np.full((n + 1, 2), np.inf)
    hi = np.full((n + 1, 2), -np.inf)
    np.minimum.at(lo, lab, xyz[band, :2])
    np.maximum.at(hi, lab, xyz[band, :2])
    top = np.full(n + 1, -np.inf)
    np.maximum.at(top, lab, hag[band])
    small = (np.hypot(*(hi - lo).T) <= max_size_m) & (top < max_top_m)
    out[band] = small[lab]
    return out


def _fit_rect(xy: FloatArray, max_points: int = 150) -> tuple[float, float, float, float, float]:
    """(yaw, u0, u1, v0, v1) of the rectangle whose edges the points hug best.

    The closeness criterion of L-shape fitting (Zhang et al., IV 2017): a LiDAR sees one or two
    faces of a vehicle, so the right orientation puts the points on the rectangle's edges; the
    minimum-area rectangle instead tilts towards the diagonal of an "L".
    """
    pts = xy if xy.shape[0] <= max_points else xy[:: int(np.ceil(xy.shape[0] / max_points))]
    u = pts @ _ROT
    v = pts @ _ROT_PERP
    du = np.minimum(u - u.min(axis=0), u.max(axis=0) - u)
    dv = np.minimum(v - v.min(axis=0), v.max(axis=0) - v)
    d = np.maximum(np.minimum(du, dv), 0.05)
    k = int(np.argmax((1.0 / d).sum(axis=0)))
    uu, vv = xy @ _ROT[:, k], xy @ _ROT_PERP[:, k]
    return float(_ANGLES[k]), float(uu.min()), float(uu.max()), float(vv.min()), float(vv.max())


def detect(points: npt.NDArray[Any], cfg: LidarConfig) -> ScanResult:
    """Detect tall vehicles in one scan (points in the LiDAR frame)."""
    xyz, warn = sanitize(points, cfg)
    n_in = xyz.shape[0]
    if n_in == 0:
        return ScanResult([], 0, 0, 0, warn)
    xyz = crop(xyz, cfg)
    if xyz.shape[0] == 0:
        return ScanResult([], n_in, 0, 0, [*warn, "no points after cropping"])
    gz = ground_heights(xyz, cfg, road_plane=True)
    hag = xyz[:, 2] - gz
    is_ground = hag < cfg.ground_height_m
    near = is_ground & (np.hypot(xyz[:, 0], xyz[:, 1]) < 15.0)
    ground_ref = (
        float(np.median(xyz[near, 2])) if np.any(near) else float(np.percentile(xyz[:, 2], 5))
    )
    keep = ~is_ground & (hag < cfg.max_height_m)
    obj, obj_g = xyz[keep], gz[keep]
    if obj.shape[0] == 0:
        return ScanResult([], n_in, int(is_ground.sum()), 0, warn)
    pl, n_lab = grid_clusters(obj[:, :2], cfg.cluster_cell_m)
    counts = np.bincount(pl, minlength=n_lab + 1)
    order = np.argsort(pl, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    obstacles: list[Obstacle] = []
    clusters: list[dict[str, Any]] = []
    tan_top = np.tan(np.radians(cfg.top_beam_deg))
    # candidate clusters (stats for all clusters at once): not too large, standing on the road
    srt = obj[order]
    starts = bounds[:-1]
    nonempty = counts > 0
    st = starts[nonempty]
    mins = np.minimum.reduceat(srt, st, axis=0)
    maxs = np.maximum.reduceat(srt, st, axis=0)
    sums = np.add.reduceat(srt[:, :2], st, axis=0)
    labels_ne = np.flatnonzero(nonempty)
    diag = np.hypot(*(maxs[:, :2] - mins[:, :2]).T)
    mean_xy = sums / counts[nonempty][:, None]
    floating = mins[:, 2] > ground_ref + 1.0 + 0.05 * np.hypot(mean_xy[:, 0], mean_xy[:, 1])
    cand = (labels_ne > 0) & (counts[nonempty] >= 10) & (diag <= 20.0) & ~floating
    for k in np.flatnonzero((labels_ne > 0) & (counts[nonempty] >= 10) & ~cand):
        clusters.append(
            {
                "xy": mean_xy[k],
                "bus": False,
                "len": float(diag[k]),
                "why": "floating" if floating[k] else "large",
            }
        )
    segs = [order[bounds[k] : bounds[k + 1]] for k in labels_ne[cand]]
    for idx in _merge_fragments(obj, segs):
        p = obj[idx]
        if idx.size < cfg.min_points:
            continue
        yaw, u0, u1, v0, v1 = _fit_rect(p[:, :2])
        du, dv = u1 - u0, v1 - v0
        if dv > du:  # long axis
            yaw += np.pi / 2
            u0, u1, v0, v1 = v0, v1, -u1, -u0
            du, dv = dv, du
        base = float(np.median(obj_g[idx]))
        top = float(p[:, 2].max())
        obs_h = top - base
        # the top beam hit the object: its true top may be higher than what is seen
        cut = bool(np.any(p[:, 2] >= np.hypot(p[:, 0], p[:, 1]) * tan_top - 0.15))
        axis = np.array([np.cos(yaw), np.sin(yaw)])
        spread = float(np.std(p[:, :2] @ axis))
        cls = classify(du, dv, obs_h, cut, spread, idx.size, cfg)
        if cls is not None and _tall_share(p[:, :2] @ axis, p[:, 2] - base, du) < _MIN_TALL_SHARE:
            cls = None  # tall at one spot only: a car against a pole, a sign, a tree trunk
        clusters.append(
            {
                "xy": p[:, :2].mean(axis=0),
                "len": du,
                "wid": dv,
                "h": obs_h,
                "yaw": yaw,
                "bus": cls is not None,
            }
        )
        if cls is None:
            continue
        obstacles.append(
            _extended_box(cls, cfg, yaw, u0, u1, v0, v1, base, obs_h, idx.size, spread)
        )
    return ScanResult(obstacles, n_in, int(is_ground.sum()), int(n_lab), warn, clusters)


_TALL_M = 1.7  # a tall vehicle's side is this high above its base ...
_MIN_TALL_SHARE = 0.5  # ... along this share of its length (1 m bins)


def _tall_share(u_m: FloatArray, h_m: FloatArray, length_m: float) -> float:
    """The share of a cluster's length (1 m bins along its long axis, points at `u_m`) where
    it stands `_TALL_M` above its base (`h_m`: the points' heights above it)."""
    n_bins = max(int(np.ceil(length_m)), 1)
    b = np.clip(np.floor(u_m - u_m.min()).astype(np.int64), 0, n_bins - 1)
    return float(np.unique(b[h_m >= _TALL_M]).size / n_bins)


def _merge_fragments(
    obj: FloatArray, segs: list[npt.NDArray[np.intp]]
) -> list[npt.NDArray[np.intp]]:
    """Join collinear pieces of one vehicle side (split by window gaps or grazing-angle sparsity):
    same orientation within 6 deg, lateral offset under 0.5 m, end-to-end gap under 2 m."""
    items = [(idx, _fit_rect(obj[idx, :2])) for idx in segs]
    cent = [obj[idx, :2].mean(axis=0) for idx in segs]
    merged = True
    while merged:
        merged = False
        for a in range(len(items)):
            ia, (ya, u0a, u1a, v0a, v1a) = items[a]
            if u1a - u0a < v1a - v0a:
                continue
            ax = np.array([np.cos(ya), np.sin(ya)])
            pe = np.array([-np.sin(ya), np.cos(ya)])
            for b in range(a + 1, len(items)):
                if float(np.hypot(*(cent[a] - cent[b]))) > 14.0:
                    continue
                ib, (yb, _u0b, _u1b, v0b, v1b) = items[b]
                dyaw = abs(np.angle(np.exp(2j * (ya - yb)))) / 2
                if dyaw > np.radians(6.0) and (v1b - v0b) > 0.6:
                    continue
                pb = obj[ib, :2]
                ub, vb = pb @ ax, pb @ pe
                lateral = max(v0a, vb.min()) - min(v1a, vb.max())  # > 0: gap across
                gap = max(u0a - ub.max(), ub.min() - u1a)
                if lateral < 0.5 and gap < 2.0 and (max(u1a, ub.max()) - min(u0a, ub.min())) < 14.0:
                    idx = np.concatenate([ia, ib])
                    items[a] = (idx, _fit_rect(obj[idx, :2]))
                    cent[a] = obj[idx, :2].mean(axis=0)
                    del items[b]
                    del cent[b]
                    merged = True
                    break
            if merged:
                break
    return [i for i, _ in items]


def _extended_box(
    cls: str,
    cfg: LidarConfig,
    yaw: float,
    u0: float,
    u1: float,
    v0: float,
    v1: float,
    base: float,
    obs_h: float,
    n: int,
    spread: float,
) -> Obstacle:
    """The class box: completed away from the sensor to the class width, class height."""
    vc = cfg.classes[cls]
    axis = np.array([np.cos(yaw), np.sin(yaw)])
    perp = np.array([-np.sin(yaw), np.cos(yaw)])
    width = max(v1 - v0, 0.5 * (vc.width_m[0] + vc.width_m[1]))
    if abs(v0) <= abs(v1):  # the face at v0 looks at the sensor
        near_v, v1 = v0, v0 + width
    else:
        near_v, v0 = v1, v1 - width
    centre_xy = 0.5 * (u0 + u1) * axis + 0.5 * (v0 + v1) * perp
    height = vc.height_m
    centre = np.array([centre_xy[0], centre_xy[1], base + height / 2])
    e = near_v * perp + u0 * axis
    f = near_v * perp + u1 * axis
    top_edge = np.array([[e[0], e[1], base + height], [f[0], f[1], base + height]])
    score = float(min(1.0, n / 400.0) * min(1.0, (u1 - u0) / vc.length_m[0]))
    yaw_n = float(np.angle(np.exp(2j * yaw)) / 2)
    return Obstacle(
        cls,
        score,
        centre,
        yaw_n,
        float(u1 - u0),
        float(width),
        height,
        base,
        obs_h,
        int(n),
        spread,
        top_edge,
    )


def classify(
    length: float,
    width: float,
    obs_height: float,
    top_cut: bool,
    spread: float,
    n: int,
    cfg: LidarConfig,
) -> str | None:
    """Alg. 2 with classes: None when not a tall vehicle."""
    if n < cfg.min_points or spread < cfg.min_spread_m or obs_height > cfg.max_observed_height_m:
        return None
    if obs_height < 1.7:  # cars, kerbs, low walls
        return None
    for name in (cfg.default_tall_class, *[c for c in cfg.classes if c != cfg.default_tall_class]):
        vc = cfg.classes[name]
        # a partly visible side is enough for the default (tall) class; others need 60 %
        min_len = vc.length_m[0] * (0.4 if name == cfg.default_tall_class else 0.6)
        if not (min_len <= length <= vc.length_m[1] and width <= vc.width_m[1] + 0.3):
            continue
        if obs_height >= vc.min_observed_height_m or (top_cut and name == cfg.default_tall_class):
            return name
        if not top_cut and abs(obs_height - vc.height_m) < 0.5 and vc.length_m[0] <= length:
            return name
    return None
