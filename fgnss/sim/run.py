"""`fgnss simulate`: a scenario and seed to the files real drives come in.

Writes `rover.obs` (RINEX 3.04), `rover.nav`, `drive.bag` (ROS1: /velodyne_points
PointCloud2 x y z intensity ring in the LiDAR frame, /imu/data Imu with orientation
body->ENU, stamps UTC), `truth.csv` (week,SOW,lat,lon,h of the antenna), `labels.csv` (per
observation: los | nlos_bus | nlos_building and the extra delay), `slips.csv` (the cycle slips
injected, and whether LLI flags them), `objects.csv` (per scan the true bus boxes in the LiDAR
frame) and `scene.json`. Deterministic for a seed.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fgnss.gnss.ephemeris import select_kepler
from fgnss.gnss.ephemeris_types import KeplerEphemerides
from fgnss.gnss.frames import ecef_to_geodetic
from fgnss.gnss.rinex_nav import read_navs
from fgnss.gnss.time import (
    NS_PER_S,
    datetime_to_ns,
    gpst_to_unix_ns,
    leap_seconds_at_gpst_ns,
    week_tow,
)
from fgnss.io.results import atomic_write, note_written
from fgnss.io.rinex_write import ObsRecord, write_nav, write_obs
from fgnss.io.rosbag import BagWriter, imu_msg, pointcloud2_msg, rpy_to_quat
from fgnss.sim.constellation import IONO_BDS, IONO_GPS, synthetic_constellation
from fgnss.sim.gnss import OBS_TYPES, GnssSimulator, epoch_ns
from fgnss.sim.lidar import LidarSimulator
from fgnss.sim.scenario import Scenario
from fgnss.sim.scene import build_scene

LIDAR_TOPIC = "/velodyne_points"
IMU_TOPIC = "/imu/data"
IMU_RATE_HZ = 50.0


@dataclass
class SimSummary:
    out: Path
    n_epochs: int
    n_scans: int
    n_obs: int
    label_counts: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def _start_ns(sc: Scenario) -> int:
    import datetime as dt

    return datetime_to_ns(dt.datetime.fromisoformat(sc.gnss.start_gpst))


def one_record_per_satellite(
    kep: KeplerEphemerides, systems: Sequence[str], t_ns: int
) -> KeplerEphemerides:
    """Of a real navigation file's records (a day holds a dozen per satellite), each satellite
    of `systems` once: the record the receiver would select at GPST `t_ns` (none: left out)."""
    on = np.isin(kep.sys, systems)
    pairs = sorted({(str(s), int(p)) for s, p in zip(kep.sys[on], kep.prn[on], strict=True)})
    if not pairs:
        return kep.take(np.zeros(0, dtype=np.intp))
    sys = np.array([s for s, _ in pairs], dtype="<U1")
    prn = np.array([p for _, p in pairs], dtype=np.int16)
    idx = select_kepler(kep, sys, prn, np.full(len(pairs), t_ns, dtype=np.int64))
    return kep.take(idx[idx >= 0])


def simulate(
    sc: Scenario, seed: int, out: Path, nav: list[Path] | None = None, progress: bool = True
) -> SimSummary:
    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    scene = build_scene(sc, seed)
    start = _start_ns(sc)
    if nav:
        real = read_navs(list(nav)).at(start)
        kep: KeplerEphemerides = one_record_per_satellite(
            real.kepler, sc.gnss.systems, start + int(sc.duration_s * NS_PER_S) // 2
        )
        iono = {k: v for k, v in real.iono.items() if k in ("GPS", "BDS")} or {"GPS": IONO_GPS}
    else:
        kep = synthetic_constellation(start, seed, list(sc.gnss.systems))
        iono = {"GPS": IONO_GPS, "BDS": IONO_BDS}
    write_nav(out / "rover.nav", kep, iono, leap_seconds_at_gpst_ns(start))
    gsim = GnssSimulator(scene, kep, iono, seed)
    lsim = LidarSimulator(scene, seed)
    rng = np.random.default_rng(seed + 3)
    f = sc.faults
    g_times = np.arange(0.0, sc.duration_s + 1e-9, 1.0 / sc.gnss.rate_hz)
    l_times = np.arange(0.0, sc.duration_s + 1e-9, 1.0 / sc.lidar.rate_hz)
    imu_times = np.arange(0.0, sc.duration_s + 1e-9, 1.0 / IMU_RATE_HZ)

    labels_rows: list[str] = []
    slip_rows: list[str] = []
    truth_rows: list[str] = []
    epochs: list[tuple[int, list[ObsRecord]]] = []
    counts: dict[str, int] = {}
    n_obs = 0
    approx = gsim.street_to_ecef(gsim.antenna(0.0)[0])
    for t in tqdm(g_times, desc="gnss", disable=not progress, leave=False):
        t_ns = epoch_ns(start, float(t))
        week, tow = week_tow(t_ns)
        r_s, _ = gsim.antenna(float(t))
        llh = ecef_to_geodetic(gsim.street_to_ecef(r_s))
        truth_rows.append(f"{int(week)},{float(tow):.3f},{llh[0]:.9f},{llh[1]:.9f},{llh[2]:.4f}\n")
        ep = gsim.epoch(float(t), t_ns)
        if f.drop_epoch_prob > 0 and rng.random() < f.drop_epoch_prob:
            continue
        phase_col = [t.startswith("L") for t in OBS_TYPES["G"]]  # the same layout per system
        recs = [
            ObsRecord(s, v, [f if ph else 0 for ph in phase_col])
            for s, v, f in zip(ep.sats, ep.values, ep.lli, strict=True)
        ]
        epochs.append((t_ns, recs))
        for sat, cycles, flagged in ep.slips:
            slip_rows.append(
                f"{int(week)},{float(tow):.3f},{sat[0]},{int(sat[1:])},{cycles},{int(flagged)}\n"
            )
        for sat, lab, delay, blk, az, el in ep.labels:
            labels_rows.append(
                f"{int(week)},{float(tow):.3f},{sat[0]},{int(sat[1:])},{lab},{delay:.3f},{blk},"
                f"{az:.3f},{el:.3f}\n"
            )
            counts[lab] = counts.get(lab, 0) + 1
            n_obs += 1
    n_ep = write_obs(
        out / "rover.obs",
        {s: OBS_TYPES[s] for s in sc.gnss.systems},
        epochs,
        approx,
        interval_s=1.0 / sc.gnss.rate_hz,
    )
    with atomic_write(out / "truth.csv") as fh:
        fh.writelines(truth_rows)
    with atomic_write(out / "labels.csv") as fh:
        fh.write("gps_week,tow_s,sys,prn,label,extra_delay_m,blocker_id,az_deg,el_deg\n")
        fh.writelines(labels_rows)
    with atomic_write(out / "slips.csv") as fh:  # the cycle slips injected (truth)
        fh.write("gps_week,tow_s,sys,prn,cycles,lli_flagged\n")
        fh.writelines(slip_rows)

    # bag: scans and IMU interleaved in time
    note_written(out / "drive.bag")
    bag_tmp = out / "drive.bag.part"
    bw = BagWriter(bag_tmp)
    yaw_street = scene.street_yaw_rad()
    obj_rows: list[str] = []
    li = 0
    n_scans = 0
    off_ns = round(f.lidar_time_offset_s * 1e9)
    for k, t in enumerate(tqdm(imu_times, desc="lidar+imu", disable=not progress, leave=False)):
        while li < len(l_times) and l_times[li] <= t + 1e-9:
            tl = float(l_times[li])
            li += 1
            if f.drop_scan_prob > 0 and rng.random() < f.drop_scan_prob:
                continue
            scan = lsim.scan(tl)
            stamp = gpst_to_unix_ns(epoch_ns(start, tl)) + off_ns
            bw.write(
                LIDAR_TOPIC,
                "sensor_msgs/msg/PointCloud2",
                stamp,
                pointcloud2_msg(scan.points, stamp, "velodyne", n_scans),
            )
            n_scans += 1
            obj_rows += _object_rows(scene, scan, start)
        _, _, pitch = scene.ego.pose(float(t))
        yaw = yaw_street + np.radians(
            f.yaw_bias_deg + (rng.normal(0, f.yaw_noise_deg) if f.yaw_noise_deg else 0.0)
        )
        q = rpy_to_quat(0.0, pitch, yaw)
        a_long = (
            scene.ego.pose(float(t) + 0.05)[1] - scene.ego.pose(max(float(t) - 0.05, 0.0))[1]
        ) / 0.1
        acc = np.array([a_long + 9.80665 * np.sin(-pitch), 0.0, 9.80665 * np.cos(pitch)])
        stamp = gpst_to_unix_ns(epoch_ns(start, float(t)))
        bw.write(
            IMU_TOPIC,
            "sensor_msgs/msg/Imu",
            stamp,
            imu_msg(stamp, q, np.zeros(3), acc, "imu_link", k),
        )
    bw.close()
    bag_tmp.replace(out / "drive.bag")
    with atomic_write(out / "objects.csv") as fh:
        fh.write(
            "gps_week,tow_s,box_id,class,x_m,y_m,z_m,yaw_deg,length_m,width_m,height_m,n_points,missed\n"
        )
        fh.writelines(obj_rows)
    meta = scene.to_json()
    meta["start_gpst_ns"] = start
    meta["lidar_topic"], meta["imu_topic"] = LIDAR_TOPIC, IMU_TOPIC
    meta["label_counts"] = counts
    with atomic_write(out / "scene.json") as fh:
        json.dump(meta, fh, indent=1)
    return SimSummary(out, n_ep, n_scans, n_obs, counts, time.perf_counter() - t_start)


def _object_rows(scene, scan, start: int) -> list[str]:  # type: ignore[no-untyped-def]
    """True bus boxes (and a phantom) in the LiDAR frame of a scan."""
    origin, r_l = scan.lidar_pose
    week, tow = week_tow(epoch_ns(start, scan.t_s))
    L = scene.scenario.street.length_m
    boxes = [b for b in scene.static if b.kind == "bus"] + [
        b.at(scan.t_s, L, scene.slope) for b in scene.moving if b.kind == "bus"
    ]
    if scan.phantom is not None:
        boxes.append(scan.phantom)
    rows = []
    for b in boxes:
        c_s = np.array([b.x_m, b.y_m, b.base_z_m + b.height_m / 2])
        if np.hypot(*(c_s[:2] - origin[:2])) > 60.0:
            continue
        c_l = r_l.T @ (c_s - origin)
        hx = r_l.T @ np.array([np.cos(b.yaw_rad), np.sin(b.yaw_rad), 0.0])
        yaw_l = float(np.degrees(np.arctan2(hx[1], hx[0])))
        n = scan.hits_per_box.get(b.id, 0)
        rows.append(
            f"{int(week)},{float(tow):.3f},{b.id},{b.cls or b.kind},"
            f"{c_l[0]:.3f},{c_l[1]:.3f},{c_l[2]:.3f},"
            f"{yaw_l:.2f},{b.length_m:.3f},{b.width_m:.3f},{b.height_m:.3f},{n},"
            f"{int(b.id in scan.missed_box_ids)}\n"
        )
    return rows
