"""Velodyne HDL-32E-like scans of the scene: 32 beams from -30.67 to +10.67 deg, one firing
every `azimuth_step_deg`, range noise, returns beyond `max_range_m` lost, rays through bus
windows lost with probability `window_loss`; fault injection (missed buses, phantoms)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.gnss.frames import rot_rpy
from fgnss.sim.raycast import BoxScene
from fgnss.sim.scene import Box, Scene

FloatArray = npt.NDArray[np.float64]

HDL32E_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
POINT_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")]
)
_INTENSITY = {
    "ground": 8.0,
    "sidewalk": 15.0,
    "building": 40.0,
    "pole": 60.0,
    "car": 70.0,
    "bus": 90.0,
    "phantom": 90.0,
}


def beam_directions(azimuth_step_deg: float) -> tuple[FloatArray, npt.NDArray[np.uint16]]:
    """Unit ray directions (N, 3) in the LiDAR frame and their ring numbers (0 = lowest)."""
    el = np.radians(HDL32E_ELEVATIONS_DEG)
    az = np.radians(np.arange(0.0, 360.0, azimuth_step_deg))
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(32, dtype=np.uint16), az.size)
    return d, ring


@dataclass
class Scan:
    t_s: float
    points: npt.NDArray[Any]  # POINT_DTYPE, LiDAR frame
    lidar_pose: tuple[FloatArray, FloatArray]  # position (street frame), rotation street<-lidar
    hits_per_box: dict[int, int] = field(default_factory=dict)
    missed_box_ids: list[int] = field(default_factory=list)
    phantom: Box | None = None


class LidarSimulator:
    def __init__(self, scene: Scene, seed: int) -> None:
        self.scene = scene
        self.cfg = scene.scenario.lidar
        self.rng = np.random.default_rng(seed + 1)
        self.dirs, self.ring = beam_directions(self.cfg.azimuth_step_deg)
        L = scene.scenario.street.length_m
        self.static = BoxScene(scene.static, ground=(scene.slope, L + 200.0))
        self.static_kinds = [b.kind for b in scene.static]

    def lidar_pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        ext = self.scene.scenario.extrinsics
        p, _, pitch = self.scene.ego.pose(t)
        r_b = rot_rpy(0.0, pitch, 0.0)
        r_l = r_b @ rot_rpy(*np.radians(ext.lidar_rpy_deg))
        return p + r_b @ np.array(ext.lidar_xyz_m), r_l

    def _rough_ground(self, origin: FloatArray, d: FloatArray, t_m: FloatArray) -> FloatArray:
        """The ranges at which rays that hit the plane z = slope * x (at `t_m`) meet the
        uneven road instead: z = slope * x + relief(x, y), by fixed-point iteration from the
        plane (damped: at grazing incidence the relief's slope nears the ray's)."""
        if not len(t_m) or not len(self.scene.ground_waves):
            return t_m
        s = self.scene.slope
        den = d[:, 2] - s * d[:, 0]  # < 0 for rays going down onto the road
        t = t_m.copy()
        for _ in range(4):
            p = origin + d * t[:, None]
            h = self.scene.ground_relief_m(p[:, 0], p[:, 1])
            t_new = (s * origin[0] + h - origin[2]) / np.where(den < -1e-6, den, -1e-6)
            t = 0.5 * t + 0.5 * np.maximum(t_new, 0.0)
        return t

    def scan(self, t: float) -> Scan:
        cfg = self.cfg
        faults = self.scene.scenario.faults
        origin, r_l = self.lidar_pose(t)
        dyn = [
            b.at(t, self.scene.scenario.street.length_m, self.scene.slope)
            for b in self.scene.moving
        ]
        dyn = [
            b for b in dyn if np.hypot(b.x_m - origin[0], b.y_m - origin[1]) < cfg.max_range_m + 15
        ]
        phantom = None
        if faults.phantom_prob > 0 and self.rng.random() < faults.phantom_prob:
            ang = self.rng.uniform(0, 2 * np.pi)
            dist = self.rng.uniform(6.0, 15.0)
            px, py = origin[0] + dist * np.cos(ang), origin[1] + dist * np.sin(ang)
            phantom = Box(
                -1,
                "phantom",
                11.5,
                2.55,
                4.5,
                float(px),
                float(py),
                self.scene.slope * px,
                float(self.rng.uniform(-0.3, 0.3)),
                0.0,
                "phantom",
            )
            dyn.append(phantom)
        d_s = self.dirs @ r_l.T
        hs = self.static.cast(origin, d_s)
        t_hit = hs.t_m
        on_ground = hs.box_index == -2
        t_hit[on_ground] = self._rough_ground(origin, d_s[on_ground], t_hit[on_ground])
        kind = np.where(on_ground, "ground", "")
        box_id = np.full(t_hit.shape, -1, dtype=np.int64)
        st_hit = hs.box_index >= 0
        if np.any(st_hit):
            kinds = np.array(self.static_kinds)
            kind = np.where(st_hit, kinds[np.maximum(hs.box_index, 0)], kind)
            ids = np.array([b.id for b in self.scene.static])
            box_id = np.where(st_hit, ids[np.maximum(hs.box_index, 0)], box_id)
        if dyn:
            hd = BoxScene(dyn).cast(origin, d_s)
            closer = hd.t_m < t_hit
            t_hit = np.where(closer, hd.t_m, t_hit)
            dk = np.array([b.kind for b in dyn])
            did = np.array([b.id for b in dyn])
            kind = np.where(closer, dk[np.maximum(hd.box_index, 0)], kind)
            box_id = np.where(closer, did[np.maximum(hd.box_index, 0)], box_id)
        keep = np.isfinite(t_hit) & (t_hit >= cfg.min_range_m) & (t_hit <= cfg.max_range_m)
        # bus windows: side faces between the decks' window bands lose most rays
        by_id = {b.id: b for b in dyn}
        if cfg and dyn:
            is_bus = keep & ((kind == "bus") | (kind == "phantom"))
            if np.any(is_bus):
                idx = np.flatnonzero(is_bus)
                hit_s = origin + d_s[idx] * t_hit[idx, None]
                lost = np.zeros(idx.size, dtype=bool)
                for bid in np.unique(box_id[idx]):
                    b = by_id.get(int(bid))
                    if b is None:
                        continue
                    m = box_id[idx] == bid
                    c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
                    dx, dy = hit_s[m, 0] - b.x_m, hit_s[m, 1] - b.y_m
                    lx, ly = c * dx + s * dy, -s * dx + c * dy
                    lz = hit_s[m, 2] - b.base_z_m
                    side = np.abs(np.abs(ly) - b.width_m / 2) < 0.05
                    band = ((lz > 1.1) & (lz < 2.0)) | ((lz > 2.6) & (lz < 3.8))
                    col = np.mod(lx + b.length_m / 2, 1.4) < 1.2
                    inner = np.abs(lx) < b.length_m / 2 - 0.8
                    window = side & band & col & inner
                    lost[m] = window & (
                        self.rng.random(int(m.sum())) < self.scene.scenario.buses.window_loss
                    )
                keep[idx[lost]] = False
        missed: list[int] = []
        if faults.missed_detection_prob > 0:
            for b in dyn:
                if b.kind == "bus" and self.rng.random() < faults.missed_detection_prob:
                    missed.append(b.id)
            if missed:
                keep &= ~np.isin(box_id, missed)
        n = int(keep.sum())
        rng_m = t_hit[keep] + self.rng.normal(0.0, cfg.range_noise_m, n)
        p_l = self.dirs[keep] * rng_m[:, None]
        pts: npt.NDArray[Any] = np.zeros(n, dtype=POINT_DTYPE)
        pts["x"], pts["y"], pts["z"] = p_l[:, 0], p_l[:, 1], p_l[:, 2]
        inten = np.array(
            [
                _INTENSITY.get(k, 30.0)
                for k in ("ground", "sidewalk", "building", "pole", "car", "bus", "phantom")
            ]
        )
        kind_k = kind[keep]
        base = np.select(
            [
                kind_k == k
                for k in ("ground", "sidewalk", "building", "pole", "car", "bus", "phantom")
            ],
            list(inten),
            30.0,
        )
        pts["intensity"] = np.clip(base + self.rng.normal(0, 5.0, n), 0, 255)
        pts["ring"] = self.ring[keep]
        ids, counts = np.unique(box_id[keep], return_counts=True)
        hits = {int(i): int(c) for i, c in zip(ids, counts, strict=True) if i >= 0}
        return Scan(t, pts, (origin, r_l), hits, missed, phantom)
