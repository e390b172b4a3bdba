"""One paired frame (GNSS epoch + LiDAR scan + INS attitude) to what the gate needs: the
stage the batch pipeline and the live engine share (no I/O)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fgnss.config import Config
from fgnss.gating.criteria import box_corners, box_points, obstacles_to_enu, panorama_image
from fgnss.gating.detectors import detector_of, panorama_ceiling
from fgnss.gating.gate import EpochObstacles
from fgnss.gating.skyline import Skyline, behind_vehicles, skyline
from fgnss.gating.skyplot import Extrinsics, to_enu
from fgnss.lidar.detect import Obstacle, detect
from fgnss.lidar.odometry import cloud_xyz
from fgnss.lidar.tracking import Tracker
from fgnss.sources.drive import Frame
from fgnss.stages.mapstage import MapStage, MapView, at_top_beam, facade_above, facade_in_line


@dataclass
class FrameResult:
    obstacles: EpochObstacles | None  # ENU at the antenna; None without a scan or a yaw
    tracked: list[Obstacle] = field(default_factory=list)  # LiDAR frame, after tracking
    detection: Any = None  # the detector's result (None without a scan)
    status: str = "ok"
    map_view: MapView | None = None  # map detectors: the map seen from this scan
    facade_buses: int = 0  # detections rejected as a facade's foot (map detectors)


class FrameObstacles:
    """Detection, tracking across scans (rotated by the yaw change) and the projection to
    ENU at the antenna with the frame's attitude and `extrinsics.*`, one frame at a time;
    with a map detector also the causal static map (`fgnss.stages.mapstage`): detections
    with the map's facade right above them dropped, the map's skyline (or panorama)."""

    def __init__(self, cfg: Config) -> None:
        ex = cfg.extrinsics
        self.cfg = cfg
        self.extr = Extrinsics(
            ex.lidar_xyz_m, tuple(np.radians(ex.lidar_rpy_deg)), ex.antenna_xyz_m
        )
        self.tracker = Tracker(cfg.lidar.track_gate_m, cfg.lidar.track_max_missed)
        self.prev_yaw = np.nan
        self.detector = detector_of(cfg)
        self.map = MapStage(cfg) if self.detector.builds_map else None

    def step(self, fr: Frame, v_enu_mps: Any = None) -> FrameResult:
        """One frame; `v_enu_mps`: the ENU velocity (m/s) of the previous epoch, which seeds
        the map's scan registration (map detectors only)."""
        status = fr.status or "ok"
        if fr.scan is None:
            return FrameResult(None, status=status)
        res = detect(fr.scan, self.cfg.lidar)
        if res.warnings:
            status = (status + ";" + ";".join(res.warnings)).replace(",", " ")
        detections, facades = res.obstacles, []
        if self.map is not None:
            assert fr.scan_t_ns is not None
            self.map.register(fr.scan, fr.scan_t_ns, (fr.roll_rad, fr.pitch_rad, fr.yaw_rad),
                              v_enu_mps)  # fmt: skip
            if self.cfg.gating.reject_facade_buses and detections:
                before = self.map.view()
                is_facade = [facade_above(o, before) or facade_in_line(o, before)
                             for o in detections]  # fmt: skip
                facades = [o for o, f in zip(detections, is_facade, strict=True) if f]
                detections = [o for o, f in zip(detections, is_facade, strict=True) if not f]
        n_facade = len(facades)
        yaw = fr.yaw_rad
        d_yaw = 0.0 if np.isnan(self.prev_yaw) or np.isnan(yaw) else yaw - self.prev_yaw
        self.prev_yaw = yaw
        tracked = self.tracker.update(fr.t_ns / 1e9, detections, d_yaw)
        view = None if self.map is None else self.map.insert(fr.scan, tracked, facades)
        if np.isnan(yaw):
            return FrameResult(None, tracked, res, status, view, n_facade)
        r, t = self.extr.lidar_to_antenna_enu(fr.roll_rad, fr.pitch_rad, yaw)
        boxes = obstacles_to_enu(tracked, r, t)
        pano, sky, map_ok, ceiling = None, None, False, None
        if self.detector.scan_panorama:
            scan_enu, top = self._scan_top(fr.scan, r, t)
            pano = panorama_image(scan_enu)
            ceiling = panorama_ceiling(pano, panorama_image(scan_enu[top]))
        elif view is not None:
            pano, sky, map_ok, ceiling = self._map_scene(view, fr.scan, r, t, boxes)
        ob = EpochObstacles(boxes, pano, yaw_rad=float(yaw), skyline=sky, map_ok=map_ok,
                            ceiling_deg=ceiling)  # fmt: skip
        return FrameResult(ob, tracked, res, status, view, n_facade)

    def _scan_top(self, scan: Any, r: Any, t: Any) -> tuple[Any, Any]:
        """A scan's finite points in ENU at the antenna, and which are at its top beam
        (`lidar.top_beam_deg` less `gating.top_beam_tol_deg`, in the LiDAR frame): where
        the surfaces went on above the view."""
        xyz = cloud_xyz(scan)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        return to_enu(xyz, r, t), at_top_beam(xyz, self.cfg)

    def _map_scene(
        self, view: MapView, scan: Any, r: Any, t: Any, boxes: list[Any]
    ) -> tuple[Any, Skyline | None, bool, Any]:
        """The map detectors' view at the antenna: Kumar's panorama (the map, the scan as it
        is and the vehicles at their extended height: this scanner does not see a bus's top)
        or the skyline (with the sky behind near vehicles unknown); and whether the map is
        big enough to trust; with the panorama its ceiling (`panorama_ceiling`)."""
        g = self.cfg.gating
        p_enu = to_enu(view.points_lidar, r, t)
        map_ok = len(p_enu) >= g.map_min_voxels
        if g.map_test == "panorama":
            scan_enu, top = self._scan_top(scan, r, t)
            parts = [p_enu, scan_enu, *(box_points(b) for b in boxes)]
            img = panorama_image(np.vstack(parts), max_range_m=g.map_range_m)
            cut = panorama_image(np.vstack([p_enu[view.cut], scan_enu[top]]),
                                 max_range_m=g.map_range_m)  # fmt: skip
            return img, None, map_ok, panorama_ceiling(img, cut)
        sky = skyline(p_enu, view.cut, g.map_cell_m, g.facade_extension_m, g.map_az_bin_deg,
                      g.map_range_m)  # fmt: skip
        if boxes and g.occlusion_range_m > 0:
            sky = behind_vehicles(sky, [box_corners(b) for b in boxes], g.occlusion_range_m)
        return None, sky, map_ok, None
