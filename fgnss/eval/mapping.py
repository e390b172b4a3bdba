"""The local map against the simulator's scene (no I/O beyond reading scene.json): how much
of the true façade surface near the vehicle the map covers, and how many map points lie
inside true vehicles (moving and parked buses and cars)."""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.gnss.frames import ecef_to_enu, enu_to_ecef
from fgnss.lidar.detect import in_oriented_box
from fgnss.sim.scene import Box

FloatArray = npt.NDArray[np.float64]
VEHICLES = ("bus", "car")


@dataclass(frozen=True)
class SceneTruth:
    """The scene in the map's ENU frame: façade surface samples (with their height above the
    road) and the vehicle boxes (street frame, with what turns them into the map frame)."""

    facade_enu_m: FloatArray  # (N, 3) samples of every street-facing façade
    facade_height_m: FloatArray  # (N,) above the road
    r_map_street: FloatArray  # (3, 3)
    t_map_street: FloatArray  # (3,) the street origin in the map frame
    parked: list[Box]
    moving: list[Box]
    street_len_m: float
    slope: float


def load_scene_truth(
    scene_json: str | Path, map_origin_llh: npt.ArrayLike, step_m: float = 0.25
) -> SceneTruth:
    """scene.json's façades sampled every `step_m` and its vehicles, in ENU at the map's
    origin."""
    s: dict[str, Any] = json.loads(Path(scene_json).read_text())
    sc = s["scenario"]
    slope = float(sc["street"]["slope_pct"]) / 100.0
    yaw = float(s["street_yaw_enu_rad"])
    c, si = np.cos(yaw), np.sin(yaw)
    r_enu_street = np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])
    # street frame -> ENU at the scenario origin -> ECEF -> ENU at the map origin (a rotation
    # and a translation at city scale: taken from three points)
    origin = np.asarray(sc["origin_llh"], dtype=np.float64)
    basis = np.array([[0.0, 0, 0], [1000.0, 0, 0], [0, 1000.0, 0], [0, 0, 1000.0]])
    mapped = ecef_to_enu(enu_to_ecef(basis @ r_enu_street.T, origin), map_origin_llh)
    t = mapped[0]
    r = ((mapped[1:] - t) / 1000.0).T
    pts, hgt = [], []
    for f in s["facades"]:
        xs = np.arange(f["x0_m"], f["x1_m"], step_m)
        zs = np.arange(0.0, f["height_m"], step_m)
        gx, gz = np.meshgrid(xs, zs)
        p = np.stack([gx.ravel(), np.full(gx.size, f["y_m"]), gz.ravel() + slope * gx.ravel()], 1)
        pts.append(p)
        hgt.append(gz.ravel())
    fac = np.concatenate(pts) if pts else np.zeros((0, 3))
    names = {f.name for f in fields(Box)}

    def boxes(key: str) -> list[Box]:
        return [Box(**{k: v for k, v in b.items() if k in names}) for b in s[key]
                if b["kind"] in VEHICLES]  # fmt: skip

    return SceneTruth(
        fac @ r.T + t, np.concatenate(hgt) if hgt else np.zeros(0), r, t,
        boxes("static_boxes"), boxes("moving_boxes"), float(sc["street"]["length_m"]), slope,
    )  # fmt: skip


def facade_coverage(
    map_enu_m: FloatArray,
    truth: SceneTruth,
    antenna_enu_m: FloatArray,
    radius_m: float = 30.0,
    max_height_m: float = 25.0,
    tol_m: float = 0.3,
) -> float:
    """The share of the façade samples within `radius_m` (horizontally) of the antenna and
    below `max_height_m` that have a map point within `tol_m` (NaN if there are none)."""
    from scipy.spatial import cKDTree

    near = np.linalg.norm(truth.facade_enu_m[:, :2] - antenna_enu_m[None, :2], axis=1) <= radius_m
    near &= truth.facade_height_m < max_height_m
    if not np.any(near) or not len(map_enu_m):
        return float("nan") if not np.any(near) else 0.0
    d, _ = cKDTree(map_enu_m).query(truth.facade_enu_m[near], distance_upper_bound=tol_m)
    return float(np.mean(np.isfinite(d)))


def share_in_vehicles(
    map_enu_m: FloatArray,
    truth: SceneTruth,
    t_s: float,
    grow_m: float = 0.1,
    above_m: float = 0.3,
) -> float:
    """The share of map points inside a true vehicle box (parked, or moving at `t_s`), the
    boxes grown by `grow_m` sideways and on top, from `above_m` over the road up (the road
    under a vehicle that drove onto mapped ground is not the vehicle)."""
    if not len(map_enu_m):
        return 0.0
    p = (map_enu_m - truth.t_map_street) @ truth.r_map_street  # back to the street frame
    inside = np.zeros(len(p), dtype=bool)
    moving = [b.at(t_s, truth.street_len_m, truth.slope) for b in truth.moving]
    for b in truth.parked + moving:
        half = (b.length_m / 2 + grow_m, b.width_m / 2 + grow_m)
        zr = (b.base_z_m + above_m, b.base_z_m + b.height_m + grow_m)
        inside |= in_oriented_box(p, (b.x_m, b.y_m), b.yaw_rad, half, zr)
    return float(np.mean(inside))
