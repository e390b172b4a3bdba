"""fgnss's LiDAR odometry against kiss-icp's own public pipeline on the same scans (issue 36).

    python tools/odometry_upstream.py DRIVE_FOLDER [DRIVE_FOLDER ...]

For each drive written by `fgnss simulate` (or an embedded dataset's cache folder): every
scan of the bag through `kiss_icp.kiss_icp.KissICP.register_frame` with its default config
(voxel = max_range / 100 as its `load_config` sets it; no seeds: its constant-velocity
guess; and again with fgnss's Doppler + INS seed as its guess), read at the GNSS epochs
(the scan paired with each epoch), and fgnss's `drive_odometry` as `fgnss solve` runs it;
all scored against the simulator's truth by `fgnss.eval.odometry.score_odometry` (per epoch
error in % of the distance, per body axis, KITTI's sub-sequence error). One JSON per drive.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def upstream_epochs(
    folder: Path, t_epochs_ns: np.ndarray, cfg: Any, v_enu: np.ndarray | None = None
) -> list[Any]:
    """kiss-icp's public pipeline over every scan; per GNSS epoch the body motion since the
    previous one between the poses of the scans nearest each epoch (within 50 ms). With the
    epochs' ENU velocities `v_enu`, each scan's guess is fgnss's seed (the Doppler velocity
    and the INS attitude change, `seed_motion`) instead of the constant-velocity model."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    from fgnss.lidar.odometry import OK, OdometryEpoch, body_T_lidar, cloud_xyz
    from fgnss.sources.drive import sim_drive

    kc = KISSConfig()
    kc.mapping.voxel_size = kc.data.max_range / 100.0
    kiss = KissICP(kc)
    btl = body_T_lidar(cfg.extrinsics.lidar_xyz_m, cfg.extrinsics.lidar_rpy_deg)
    from fgnss.stages.mapstage import seed_motion
    from fgnss.stages.odometry import nav_r_body_rpy

    drive = sim_drive(folder)
    att = drive.attitude()
    if att is None:
        raise ValueError(f"{folder}: the bag has no attitude")
    t_scan, poses = [], []
    r_prev = None
    for t_ns, load in drive.scans():
        xyz = cloud_xyz(load())
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        r_nav_body = nav_r_body_rpy(*(float(a[0]) for a in att.at(np.array([t_ns]))))
        if v_enu is not None and r_prev is not None:
            v = np.array([np.interp(t_ns, t_epochs_ns, v_enu[:, i]) for i in range(3)])
            if np.all(np.isfinite(v)):
                kiss.last_delta = seed_motion(r_prev, r_nav_body, v, (t_ns - t_scan[-1]) * 1e-9,
                                              btl)  # fmt: skip
        r_prev = r_nav_body
        kiss.register_frame(xyz, np.array([]))  # no per-point times: no deskew, as upstream
        t_scan.append(t_ns)
        poses.append(kiss.last_pose.copy() @ np.linalg.inv(btl))  # odom <- body
    t = np.array(t_scan, dtype=np.int64)
    out: list[Any] = [None] * len(t_epochs_ns)
    prev = None
    for k, te in enumerate(t_epochs_ns.tolist()):
        j = int(np.argmin(np.abs(t - te)))
        cur = poses[j] if abs(int(t[j]) - te) <= 50_000_000 else None
        if cur is not None and prev is not None:
            out[k] = OdometryEpoch(np.linalg.inv(prev) @ cur, OK, 1.0, 1)
        prev = cur
    return out


def compare(folder: Path) -> dict[str, Any]:
    from fgnss.config import load_config
    from fgnss.eval.odometry import score_odometry
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.gnss.frames import ecef_to_enu, geodetic_to_ecef
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs
    from fgnss.io.truth import read_truth
    from fgnss.methods import REFERENCE, epoch_options
    from fgnss.sources.drive import sim_drive
    from fgnss.stages.odometry import drive_odometry, epoch_velocities_enu

    cfg = load_config(None, [])
    batch = prepare_epochs(read_obs(folder / "rover.obs"), read_navs([folder / "rover.nav"]),
                           cfg.gnss)  # fmt: skip
    ref = solve_epochs(batch, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    drive = sim_drive(folder)
    att = drive.attitude()
    assert att is not None
    llh = read_truth(folder / "truth.csv").at(batch.t_ns)
    first = int(np.flatnonzero(np.all(np.isfinite(llh), axis=1))[0])
    enu = ecef_to_enu(geodetic_to_ecef(llh), llh[first])
    rpy = np.column_stack(att.at(batch.t_ns))
    ours = drive_odometry(drive, batch, ref, cfg, 0.05)
    assert ours is not None
    keys = ("translation_error_pct", "axis_error_pct", "segment_error_pct", "epochs_ok")
    fg = score_odometry(ours.epochs, enu, rpy).as_dict()
    up = score_odometry(upstream_epochs(folder, batch.t_ns, cfg), enu, rpy).as_dict()
    v = epoch_velocities_enu(batch, ref)
    ups = score_odometry(upstream_epochs(folder, batch.t_ns, cfg, v), enu, rpy).as_dict()
    return {"drive": folder.name, "fgnss": {k: fg[k] for k in keys},
            "kiss_icp_upstream": {k: up[k] for k in keys},
            "kiss_icp_upstream_seeded": {k: ups[k] for k in keys}}  # fmt: skip


def main() -> int:
    logging.disable(logging.WARNING)
    for arg in sys.argv[1:]:
        print(json.dumps(compare(Path(arg))), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
