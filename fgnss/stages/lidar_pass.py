"""The batch's passes over a drive's frames (no I/O): the detection pass (`scan_pass`: each
paired frame through `FrameObstacles`, the map detectors seeded with the previous epoch's
Doppler velocity as live has it) and the local map placed with a method's fixes
(`local_map_pass`). Each yields per frame; the writers in `fgnss.drive_outputs` write as
they go."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gating.criteria import BoxENU
from fgnss.gating.detectors import EpochObstacles, detector_of
from fgnss.gnss.epoch_solvers import EpochSolutions
from fgnss.gnss.frames import ecef_to_enu, rot_rpy
from fgnss.gnss.observables import EpochBatch
from fgnss.lidar.detect import in_oriented_box
from fgnss.lidar.localmap import LocalMap
from fgnss.lidar.odometry import body_T_lidar, cloud_xyz, scan_xyz
from fgnss.sources.drive import DriveSource, Frame, PairingStats, iter_frames
from fgnss.stages.obstacles import FrameObstacles, FrameResult
from fgnss.stages.odometry import epoch_velocities_enu

FloatArray = npt.NDArray[np.float64]


def scan_pass(
    batch: EpochBatch,
    drive: DriveSource,
    cfg: Config,
    tolerance_s: float,
    stats: PairingStats,
    ref: EpochSolutions | None = None,
) -> Iterator[tuple[Frame, FrameResult]]:
    """Every epoch's frame (`stats` counts the pairing) and what the LiDAR stage made of it.
    The ungated reference `ref` gives the map detectors' registration seeds."""
    v_enu_mps = None
    if ref is not None and detector_of(cfg).builds_map:
        v_enu_mps = epoch_velocities_enu(batch, ref)
    stage = FrameObstacles(cfg)
    for fr in iter_frames(batch.t_ns, drive.scans(), drive.attitude(), tolerance_s, stats):
        v_prev = None
        if v_enu_mps is not None and fr.epoch > 0:
            v_prev = v_enu_mps[fr.epoch - 1]
        yield fr, stage.step(fr, v_prev)


def local_map_pass(
    batch: EpochBatch,
    drive: DriveSource,
    x_ecef_m: FloatArray,
    cfg: Config,
    origin_llh: npt.ArrayLike,
    tolerance_s: float,
    obstacles: list[EpochObstacles | None] | None = None,
) -> Iterator[tuple[int, float, FloatArray, LocalMap]]:
    """The local map built epoch by epoch (`fgnss.lidar.localmap`): every paired scan, the
    movable objects, the ego box, the road (unless `map.ground`: the fixes' errors between
    epochs blur it upwards into the vehicles' volumes) and the epoch's tracked vehicles
    (`obstacles`, grown by `map.vehicle_margin_m`) cut out, placed with the antenna fixes
    `x_ecef_m`, the INS attitude and the extrinsics, in ENU at `origin_llh`; yields (epoch,
    t_s, the body's ENU position, the map) after each scan placed."""
    ex = cfg.extrinsics
    btl = body_T_lidar(ex.lidar_xyz_m, ex.lidar_rpy_deg)
    lever = np.asarray(ex.antenna_xyz_m, dtype=np.float64)
    lm = LocalMap(cfg.map)
    # every low object goes, whatever its length (a queue of buses is one long cluster)
    cut = cfg.odometry.model_copy(
        update={"movable_size_m": cfg.map.movable_size_m, "movable_top_m": cfg.map.movable_top_m}
    )
    have = np.all(np.isfinite(x_ecef_m), axis=1)
    ant_enu = np.full((batch.n_epochs, 3), np.nan)
    if np.any(have):
        ant_enu[have] = ecef_to_enu(x_ecef_m[have], origin_llh)
    t0 = int(batch.t_ns[0])
    for fr in iter_frames(batch.t_ns, drive.scans(), drive.attitude(), tolerance_s):
        e = fr.epoch
        if fr.scan is None or not have[e] or not np.isfinite(fr.yaw_rad):
            continue
        r_nav_body = rot_rpy(np.nan_to_num(fr.roll_rad), np.nan_to_num(fr.pitch_rad), fr.yaw_rad)
        body = ant_enu[e] - r_nav_body @ lever
        sp = scan_xyz(fr.scan, cut, cfg.lidar)
        xyz = sp.xyz if cfg.map.ground else sp.xyz[~sp.ground]
        p_body = xyz @ btl[:3, :3].T + btl[:3, 3]
        t_s = (int(batch.t_ns[e]) - t0) * 1e-9
        p_map = p_body @ r_nav_body.T + body
        ob = None if obstacles is None else obstacles[e]
        if ob is not None and ob.boxes:
            p_map = p_map[~_in_boxes(p_map - ant_enu[e], ob.boxes, cfg.map.vehicle_margin_m)]
        # the whole scan (vehicles in it too) says where the beams went: carve first
        r_map_lidar = r_nav_body @ btl[:3, :3]
        beams = cloud_xyz(fr.scan)
        beams = beams[np.all(np.isfinite(beams), axis=1) & (np.linalg.norm(beams, axis=1) > 1.0)]
        lm.carve(r_nav_body @ btl[:3, 3] + body, r_map_lidar, beams)
        lm.insert(p_map, t_s, body)
        yield e, t_s, body, lm


def _in_boxes(p_enu: FloatArray, boxes: list[BoxENU], grow_m: float) -> Any:
    """Points (ENU at the antenna) inside any of the boxes grown by `grow_m`."""
    inside = np.zeros(len(p_enu), dtype=bool)
    for b in boxes:
        half = (b.length_m / 2 + grow_m, b.width_m / 2 + grow_m)
        zr = (b.z_bottom_m - grow_m, b.z_top_m + grow_m)
        inside |= in_oriented_box(p_enu, (b.center[0], b.center[1]), b.yaw_rad, half, zr)
    return inside
