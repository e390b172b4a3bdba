"""One paired frame (GNSS epoch + LiDAR scan + INS attitude) to what the gate needs: the
stage the batch pipeline and the live engine share (no I/O)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fgnss.config import Config
from fgnss.gating.criteria import obstacles_to_enu, panorama_image
from fgnss.gating.gate import EpochObstacles
from fgnss.gating.skyplot import Extrinsics, to_enu
from fgnss.lidar.detect import Obstacle, detect
from fgnss.lidar.tracking import Tracker
from fgnss.sources.drive import Frame


@dataclass
class FrameResult:
    obstacles: EpochObstacles | None  # ENU at the antenna; None without a scan or a yaw
    tracked: list[Obstacle] = field(default_factory=list)  # LiDAR frame, after tracking
    detection: Any = None  # the detector's result (None without a scan)
    status: str = "ok"


class FrameObstacles:
    """Detection, tracking across scans (rotated by the yaw change) and the projection to
    ENU at the antenna with the frame's attitude and `extrinsics.*`, one frame at a time."""

    def __init__(self, cfg: Config) -> None:
        ex = cfg.extrinsics
        self.cfg = cfg
        self.extr = Extrinsics(
            ex.lidar_xyz_m, tuple(np.radians(ex.lidar_rpy_deg)), ex.antenna_xyz_m
        )
        self.tracker = Tracker(cfg.lidar.track_gate_m, cfg.lidar.track_max_missed)
        self.prev_yaw = np.nan

    def step(self, fr: Frame) -> FrameResult:
        status = fr.status or "ok"
        if fr.scan is None:
            return FrameResult(None, status=status)
        res = detect(fr.scan, self.cfg.lidar)
        if res.warnings:
            status = (status + ";" + ";".join(res.warnings)).replace(",", " ")
        yaw = fr.yaw_rad
        d_yaw = 0.0 if np.isnan(self.prev_yaw) or np.isnan(yaw) else yaw - self.prev_yaw
        self.prev_yaw = yaw
        tracked = self.tracker.update(fr.t_ns / 1e9, res.obstacles, d_yaw)
        if np.isnan(yaw):
            return FrameResult(None, tracked, res, status)
        r, t = self.extr.lidar_to_antenna_enu(fr.roll_rad, fr.pitch_rad, yaw)
        pano = None
        if self.cfg.gating.detector == "panorama":
            xyz = np.column_stack([fr.scan["x"], fr.scan["y"], fr.scan["z"]]).astype(np.float64)
            pano = panorama_image(to_enu(xyz[np.all(np.isfinite(xyz), axis=1)], r, t))
        ob = EpochObstacles(obstacles_to_enu(tracked, r, t), pano, yaw_rad=float(yaw))
        return FrameResult(ob, tracked, res, status)
