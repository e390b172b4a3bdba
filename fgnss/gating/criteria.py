"""Per-satellite NLOS decisions from obstacles (no I/O): the paper's criterion, an exact ray
test, and the panorama method. Labels: "los", "nlos_bus" (a vehicle), "nlos_building"
(the panorama of one scan: the static scene), "uncertain"."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.gating.skyplot import azel_to_enu, skyplot_xy
from fgnss.gnss.frames import enu_to_azel
from fgnss.lidar.detect import Obstacle

FloatArray = npt.NDArray[np.float64]


@dataclass
class BoxENU:
    """An obstacle box in ENU relative to the antenna (m); yaw of the long axis from east."""

    center: FloatArray
    yaw_rad: float
    length_m: float
    width_m: float
    z_bottom_m: float
    z_top_m: float
    top_edge: FloatArray  # (2, 3) E, F
    confidence: float = 1.0


def obstacles_to_enu(obstacles: list[Obstacle], r: FloatArray, t: FloatArray) -> list[BoxENU]:
    """LiDAR-frame detections (after height extension) to antenna-centred ENU boxes."""
    out = []
    yaw_off = float(np.arctan2(r[1, 0], r[0, 0]))
    for o in obstacles:
        c = r @ o.center_m + t
        edge = o.top_edge_m @ r.T + t
        out.append(
            BoxENU(
                c,
                o.yaw_rad + yaw_off,
                o.length_m,
                o.width_m,
                c[2] - o.height_m / 2,
                c[2] + o.height_m / 2,
                edge,
                o.score,
            )
        )
    return out


def _tri_area(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    return 0.5 * np.abs(
        (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
        - (c[..., 0] - a[..., 0]) * (b[..., 1] - a[..., 1])
    )


def paper_criterion(
    az_deg: FloatArray,
    el_deg: FloatArray,
    cn0_dbhz: FloatArray,
    boxes: list[BoxENU],
    s_threshold: float = 10.0,
    theta_thres_deg: float = 5.0,
    snr_threshold_dbhz: float = 45.0,
) -> tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]:
    """Algorithm 3 of Wen, Zhang & Hsu 2019, as published.

    Geometry: the top edge E-F of each box is projected to the skyplot (radius 90 - el, azimuth
    clockwise from north); O is the skyplot centre (zenith). The edge E-F and the two beams
    O-E, O-F bound the sky the vehicle leaves open (triangle E-O-F, higher than the edge); the
    vehicle hides the sky beyond E-F within the beams' azimuths theta1..theta2, widened by
    theta_thres. With S the satellite, dS = S(E,O,S) + S(S,O,F) - S(E,O,F) is the area by which
    S lies beyond E-F (deg^2): > S_threshold -> NLOS, within +-S_threshold -> uncertain (on the
    boundary), otherwise LOS. A satellite received at C/N0 >= SNR_threshold is taken as LOS.

    Known weaknesses: a straight 3D edge projects to a curve, not a straight skyplot segment (the
    chord misjudges satellites low near the vehicle's ends); the vertical ends of the box are
    ignored (the theta_thres widening stands in for them); areas in deg^2 weigh low elevations
    more; strong reflections can exceed the SNR threshold and pass as LOS.
    """
    n = az_deg.shape[0]
    label = np.full(n, "los", dtype="<U13")
    reason = np.full(n, "", dtype="<U12")
    s = skyplot_xy(az_deg, el_deg)
    o = np.zeros(2)
    for b in boxes:
        ea, ee = enu_to_azel(b.top_edge)
        e, f = skyplot_xy(ea[0], ee[0]), skyplot_xy(ea[1], ee[1])
        span = (ea[1] - ea[0] + 540.0) % 360.0 - 180.0  # signed azimuth span E -> F
        rel = (az_deg - ea[0] + 540.0) % 360.0 - 180.0  # satellite azimuth from E
        lo, hi = min(0.0, span), max(0.0, span)
        in_sector = (rel >= lo - theta_thres_deg) & (rel <= hi + theta_thres_deg)
        # areas are computed against the edge clipped to the sector (beyond its ends: widened beams)
        d_s = _tri_area(e, o, s) + _tri_area(s, o, f) - _tri_area(e, o, f)
        in_core = (rel >= lo) & (rel <= hi)
        # outside the core sector the area test degenerates; use the edge's lower elevation there
        edge_el = np.minimum(ee[0], ee[1])
        beyond = np.where(in_core, d_s > s_threshold, el_deg < edge_el)
        near = np.where(in_core, np.abs(d_s) <= s_threshold, False)
        nlos = in_sector & beyond & (label != "nlos_bus")
        unc = in_sector & near & (label == "los")
        label[nlos] = "nlos_bus"
        reason[nlos] = np.where(in_core[nlos], "bus_edge", "edge_beam")
        label[unc] = "uncertain"
        reason[unc] = "near_edge"
    strong = np.isfinite(cn0_dbhz) & (cn0_dbhz >= snr_threshold_dbhz) & (label != "los")
    label[strong] = "los"
    reason[strong] = "snr_high"
    return label, reason


def ray_hits(
    dirs: FloatArray, boxes: list[BoxENU], grow_m: FloatArray | float = 0.0
) -> npt.NDArray[np.bool_]:
    """(n_dirs, n_boxes): does the ray from the antenna along `dirs` hit each (grown) box?"""
    n = dirs.shape[0]
    out = np.zeros((n, len(boxes)), dtype=bool)
    g = np.broadcast_to(np.asarray(grow_m, dtype=np.float64), (len(boxes),))
    for k, b in enumerate(boxes):
        c, s = np.cos(-b.yaw_rad), np.sin(-b.yaw_rad)
        o = -b.center
        ox, oy = c * o[0] - s * o[1], s * o[0] + c * o[1]
        dx, dy = c * dirs[:, 0] - s * dirs[:, 1], s * dirs[:, 0] + c * dirs[:, 1]
        dz = dirs[:, 2]
        half = np.array([b.length_m / 2 + g[k], b.width_m / 2 + g[k]])
        zlo, zhi = b.z_bottom_m - b.center[2] - g[k], b.z_top_m - b.center[2] + g[k]
        oz = o[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.stack([(-half[0] - ox) / dx, (-half[1] - oy) / dy, (zlo - oz) / dz])
            t2 = np.stack([(half[0] - ox) / dx, (half[1] - oy) / dy, (zhi - oz) / dz])
        tmin = np.nanmax(np.minimum(t1, t2), axis=0)
        tmax = np.nanmin(np.maximum(t1, t2), axis=0)
        out[:, k] = (tmax >= np.maximum(tmin, 0.0)) & (tmax > 0)
    return out


def ray_criterion(
    az_deg: FloatArray,
    el_deg: FloatArray,
    boxes: list[BoxENU],
    yaw_sigma_deg: float = 1.0,
    margin_m: float = 0.15,
) -> tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]:
    """Exact: the antenna->satellite ray against each extended 3D box. A ray that hits the box
    grown by the uncertainty (margin + distance x yaw sigma) but misses it shrunk by the same
    amount is `uncertain`."""
    n = az_deg.shape[0]
    label = np.full(n, "los", dtype="<U13")
    reason = np.full(n, "", dtype="<U12")
    if not boxes:
        return label, reason
    dirs = azel_to_enu(az_deg, el_deg)
    dist = np.array([float(np.hypot(*b.center[:2])) for b in boxes])
    u = margin_m + dist * np.radians(yaw_sigma_deg)
    hit_in = ray_hits(dirs, boxes, -u).any(axis=1)
    hit_out = ray_hits(dirs, boxes, u).any(axis=1)
    label[hit_in] = "nlos_bus"
    reason[hit_in] = "bus_box"
    unc = hit_out & ~hit_in
    label[unc] = "uncertain"
    reason[unc] = "box_margin"
    return label, reason


def box_corners(b: BoxENU) -> FloatArray:
    """The four top corners of a box (4, 3; ENU at the antenna, m)."""
    c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
    hl, hw = b.length_m / 2, b.width_m / 2
    uv = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.column_stack(
        [b.center[0] + c * uv[:, 0] - s * uv[:, 1], b.center[1] + s * uv[:, 0] + c * uv[:, 1],
         np.full(4, b.z_top_m)]
    )  # fmt: skip


def box_points(b: BoxENU, step_m: float = 0.3) -> FloatArray:
    """Points on the faces of a box (ENU at the antenna, `step_m` apart): to render a
    vehicle's extended box into a panorama the scanner saw only the lower part of."""
    u = np.arange(-b.length_m / 2, b.length_m / 2 + 1e-9, step_m)
    v = np.arange(-b.width_m / 2, b.width_m / 2 + 1e-9, step_m)
    z = np.arange(b.z_bottom_m, b.z_top_m + 1e-9, step_m)
    faces = [np.stack(np.meshgrid(u, v, [b.z_top_m]), -1).reshape(-1, 3)]
    for vv in (v[0], v[-1]):
        faces.append(np.stack(np.meshgrid(u, [vv], z), -1).reshape(-1, 3))
    for uu in (u[0], u[-1]):
        faces.append(np.stack(np.meshgrid([uu], v, z), -1).reshape(-1, 3))
    p = np.concatenate(faces)
    c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
    return np.column_stack(
        [b.center[0] + c * p[:, 0] - s * p[:, 1], b.center[1] + s * p[:, 0] + c * p[:, 1], p[:, 2]]
    )


def panorama_image(
    points_enu: FloatArray, cell_deg: float = 1.0, max_range_m: float = 60.0
) -> npt.NDArray[np.bool_]:
    """Kumar et al.: the scan rendered into an elevation x azimuth occupancy image around the
    antenna; a surface hides the sky below its top, so occupancy extends down to the horizon."""
    n_az, n_el = round(360.0 / cell_deg), round(90.0 / cell_deg)
    img = np.zeros((n_el, n_az), dtype=bool)
    if points_enu.size:
        r = np.linalg.norm(points_enu, axis=1)
        a, e = enu_to_azel(points_enu)
        ok = (e > 0) & (r < max_range_m)
        ia = np.floor(a[ok] / cell_deg).astype(int) % n_az
        ie = np.clip(np.floor(e[ok] / cell_deg).astype(int), 0, n_el - 1)
        img[ie, ia] = True
        img = np.maximum.accumulate(img[::-1], axis=0)[::-1]
    return img


def panorama_criterion(
    img: npt.NDArray[np.bool_],
    az_deg: FloatArray,
    el_deg: FloatArray,
    window_deg: float = 2.0,
    threshold: float = 0.3,
) -> tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]:
    """Average the occupancy in a window around each satellite; NLOS above `threshold`."""
    n_el, n_az = img.shape
    cell = 360.0 / n_az
    w = round(window_deg / cell)
    label = np.full(az_deg.shape[0], "los", dtype="<U13")
    reason = np.full(az_deg.shape[0], "", dtype="<U12")
    for i, (a_, e_) in enumerate(zip(az_deg, el_deg, strict=True)):
        ie = int(np.clip(np.floor(e_ / cell), 0, n_el - 1))
        ia = int(np.floor(a_ / cell)) % n_az
        rows = img[max(ie - w, 0) : ie + w + 1]
        cols = [(ia + k) % n_az for k in range(-w, w + 1)]
        if rows.size and float(rows[:, cols].mean()) > threshold:
            label[i] = "nlos_building"
            reason[i] = "panorama"
    return label, reason
