#!/usr/bin/env python3
"""fgnss benchmarks: prints every speed figure with its baseline measured in the same run.

    python tools/bench.py [--data DIR] [--json FILE] [--repeat N]

Sections skip (with a note) when their data is absent. Figures are medians over --repeat runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent


def _median_time(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def bench_gnss(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 2: reading the 1.9 MB tst2019 RINEX 3 file (vs georinex) and the whole drive."""
    from fgnss.config import load_config
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.gnss.model import EpochSolverOptions
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs

    d = data / "tst2019"
    obs_path = d / "COM3_190428_124409.obs"
    navs: list[str | Path] = [d / "hksc1180.19n", d / "hksc1180.19b"]
    if not obs_path.exists():
        return {"skipped": f"{obs_path} not found"}
    out: dict[str, Any] = {"file_mb": obs_path.stat().st_size / 1e6}
    t_read, obs = _median_time(lambda: read_obs(obs_path), repeat)
    out["read_obs_s"] = t_read
    try:
        import georinex

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t_geo, _ = _median_time(lambda: georinex.load(obs_path), 1)
        out["georinex_read_obs_s"] = t_geo
        out["read_speedup_vs_georinex"] = t_geo / t_read
    except ImportError:
        out["georinex_read_obs_s"] = None
    cfg = load_config(None, ["gnss.systems=[G,C]"])

    def drive() -> int:
        o = read_obs(obs_path)
        nav = read_navs(navs)
        batch = prepare_epochs(o, nav, cfg.gnss)
        sol = solve_epochs(
            batch,
            cfg.gnss,
            cfg.solver,
            EpochSolverOptions(cfg.gnss.elevation_mask_deg, cfg.gnss.weighting),
        )
        return int((sol.status == "ok").sum())

    t_drive, n_ok = _median_time(drive, repeat)
    out["drive_epochs"] = obs.n_epochs
    out["drive_solved"] = n_ok
    out["drive_wls_ef_s"] = t_drive
    out["drive_epochs_per_s"] = obs.n_epochs / t_drive
    out["targets"] = {"drive_wls_ef_s": "<= 3", "read_obs_s": "<= 1"}
    return out


def bench_sim(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 3: one simulated HDL-32E scan (57,600 rays, Embree ray casting), one GNSS epoch."""
    del data
    from fgnss.sim.constellation import IONO_BDS, IONO_GPS, synthetic_constellation
    from fgnss.sim.gnss import GnssSimulator
    from fgnss.sim.lidar import LidarSimulator
    from fgnss.sim.run import _start_ns
    from fgnss.sim.scenario import load_scenario
    from fgnss.sim.scene import build_scene

    sc = load_scenario("dynamic_drive")
    scene = build_scene(sc, 4)
    lsim = LidarSimulator(scene, 4)
    times = []
    n_pts = []
    for k in range(max(repeat, 5) * 4):
        t0 = time.perf_counter()
        scan = lsim.scan(5.0 * k)
        times.append(time.perf_counter() - t0)
        n_pts.append(len(scan.points))
    kep = synthetic_constellation(_start_ns(sc), 4, ["G", "C"])
    gsim = GnssSimulator(scene, kep, {"GPS": IONO_GPS, "BDS": IONO_BDS}, 4)
    gt = []
    for k in range(20):
        t0 = time.perf_counter()
        gsim.epoch(float(k), _start_ns(sc) + k * 1_000_000_000)
        gt.append(time.perf_counter() - t0)
    return {
        "rays_per_scan": int(lsim.dirs.shape[0]),
        "points_per_scan_median": int(statistics.median(n_pts)),
        "scan_s_median": statistics.median(times),
        "scan_s_max": max(times),
        "gnss_epoch_s_median": statistics.median(gt),
        "targets": {"scan_s_median": "<= 0.3"},
    }


def bench_ingest(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 4: UBX extraction (RAWX + SFRBX) vs a plain pyubx2 loop; PointCloud2 decoding."""
    import numpy as np

    from fgnss.io.rosbag import pointcloud2_msg, pointcloud2_to_array
    from fgnss.io.ubx import read_ubx

    out: dict[str, Any] = {}
    f = data / "ubx" / "f9p_rawx_sfrbx.ubx"
    if f.exists():
        from pyubx2 import UBXReader

        def pyubx2_loop() -> int:
            n = 0
            with f.open("rb") as fh:
                for _raw, _msg in UBXReader(fh, protfilter=2):
                    n += 1
            return n

        t_py, n_msgs = _median_time(pyubx2_loop, repeat)
        t_ours, log = _median_time(lambda: read_ubx(f), repeat)
        out["ubx_messages"] = n_msgs
        out["pyubx2_loop_msgs_per_s"] = n_msgs / t_py
        out["fgnss_ubx_msgs_per_s"] = log.stats.frames / t_ours
        out["ubx_speedup_vs_pyubx2"] = (log.stats.frames / t_ours) / (n_msgs / t_py)
    rng = np.random.default_rng(0)
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "ring"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2"],
            "offsets": [0, 4, 8, 16, 20],
            "itemsize": 32,
        }
    )
    pts = np.zeros(64000, dtype=dt)
    for k in ("x", "y", "z", "intensity"):
        pts[k] = rng.normal(0, 10, pts.size)
    msg = pointcloud2_msg(pts, 0, "velodyne")
    t_pc, _ = _median_time(lambda: pointcloud2_to_array(msg), max(repeat, 20))
    out["pointcloud2_64k_decode_ms"] = 1e3 * t_pc
    out["targets"] = {"ubx_speedup_vs_pyubx2": ">= 10", "pointcloud2_64k_decode_ms": "<= 5"}
    return out


def bench_drive_memory(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 4: an hour-long bag (36,000 scans at 10 Hz) streamed into 1 Hz frames: peak RSS."""
    del data, repeat
    import resource
    import tempfile

    import numpy as np

    from fgnss.gnss.time import NS_PER_S, unix_to_gpst_ns
    from fgnss.io.rosbag import BagWriter, imu_msg, pointcloud2_msg
    from fgnss.sources.drive import BagDrive, PairingStats, iter_frames

    n_scans, n_pts = int(os.environ.get("FGNSS_BENCH_SCANS", "36000")), 2000
    t0 = 1_556_426_674_000_000_000
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "hour.bag"
        w = BagWriter(bag)
        rng = np.random.default_rng(0)
        dt = np.dtype(
            [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")]
        )
        base = np.zeros(n_pts, dtype=dt)
        for k in ("x", "y", "z"):
            base[k] = rng.normal(0, 20, n_pts)
        q = np.array([0.0, 0.0, 0.0, 1.0])
        t_write = time.perf_counter()
        for i in range(n_scans):
            t = t0 + i * 100_000_000
            w.write(
                "/velodyne_points",
                "sensor_msgs/msg/PointCloud2",
                t,
                pointcloud2_msg(base, t, "velodyne", i),
            )
            w.write(
                "/imu/data",
                "sensor_msgs/msg/Imu",
                t,
                imu_msg(t, q, np.zeros(3), np.zeros(3), "imu", i),
            )
        w.close()
        t_write = time.perf_counter() - t_write
        size_mb = bag.stat().st_size / 1e6
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        epochs = np.arange(
            unix_to_gpst_ns(t0),
            unix_to_gpst_ns(t0) + n_scans * 100_000_000,
            NS_PER_S,
            dtype=np.int64,
        )
        drive = BagDrive(Path("-"), [], bag)
        st = PairingStats()
        t_read = time.perf_counter()
        n_pts_seen = 0
        for fr in iter_frames(epochs, drive.scans(), drive.attitude(), 0.05, st):
            n_pts_seen += 0 if fr.scan is None else fr.scan.size
        t_read = time.perf_counter() - t_read
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "scans": n_scans,
        "points_per_scan": n_pts,
        "bag_mb": size_mb,
        "write_s": t_write,
        "frames": st.epochs,
        "frames_with_scan": st.with_scan,
        "stream_s": t_read,
        "peak_rss_mb_before_streaming": rss0,
        "peak_rss_mb_after_streaming": rss1,
        "targets": {"peak_rss_mb_after_streaming": "<= 1500"},
    }


def bench_detection(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 5: the whole detection on the real 64,672-point HDL-32E frame vs open3d DBSCAN."""
    import numpy as np
    import open3d as o3d

    from fgnss.config import load_config
    from fgnss.io.pcd import read_pcd
    from fgnss.lidar.detect import crop, detect, ground_heights, sanitize

    f = data / "lidar" / "urbannav_hk_hdl32e_frame.pcd"
    if not f.exists():
        return {"skipped": f"{f} not found"}
    cfg = load_config().lidar
    pts = read_pcd(f)
    detect(pts, cfg)
    t_det, res = _median_time(lambda: detect(pts, cfg), max(repeat, 21))
    xyz = crop(sanitize(pts, cfg)[0], cfg)
    ng = xyz[(xyz[:, 2] - ground_heights(xyz, cfg)) >= cfg.ground_height_m]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ng))
    t_db, labels = _median_time(
        lambda: np.asarray(pc.cluster_dbscan(eps=cfg.cluster_cell_m * 1.5, min_points=5)), 3
    )
    return {
        "points": int(res.n_points),
        "non_ground_points": int(ng.shape[0]),
        "detect_ms_median": 1e3 * t_det,
        "open3d_cluster_dbscan_ms": 1e3 * t_db,
        "speedup_vs_open3d_dbscan_clustering_only": t_db / t_det,
        "clusters_fgnss": int(res.n_clusters),
        "clusters_open3d": int(labels.max() + 1),
        "targets": {"detect_ms_median": "<= 30"},
    }


def bench_gating(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 6: gating all satellites of an epoch (20) against all obstacles (10)."""
    del data
    import numpy as np

    from fgnss.gating.criteria import BoxENU, paper_criterion, ray_criterion

    rng = np.random.default_rng(0)
    boxes = []
    for _ in range(10):
        c = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 0.35])
        yaw = rng.uniform(0, np.pi)
        ax = np.array([np.cos(yaw), np.sin(yaw), 0.0]) * 6.0
        edge = np.array([c - ax, c + ax])
        edge[:, 2] = 2.6  # the top edge E-F at the roof
        boxes.append(BoxENU(c, yaw, 12.0, 2.55, -1.9, 2.6, edge))
    az, el = rng.uniform(0, 360, 20), rng.uniform(5, 85, 20)
    cn0 = rng.uniform(25, 50, 20)
    t_ray, _ = _median_time(lambda: ray_criterion(az, el, boxes), max(repeat, 200))
    t_paper, _ = _median_time(lambda: paper_criterion(az, el, cn0, boxes), max(repeat, 200))
    return {
        "satellites": 20,
        "obstacles": 10,
        "bus_ray_ms": 1e3 * t_ray,
        "bus_paper_ms": 1e3 * t_paper,
        "targets": {"bus_ray_ms": "<= 1", "bus_paper_ms": "<= 1"},
    }


def bench_graph(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 7: the batch smoother on tst2019 (1760 epochs) vs the numpy WLS of the same
    drive, and the online iSAM2 per-epoch update latency, with the peak RSS."""
    import resource

    import numpy as np

    from fgnss.config import load_config
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs
    from fgnss.graph.solve import solve_graph
    from fgnss.methods import REFERENCE, epoch_options

    d = data / "tst2019"
    obs_path = d / "COM3_190428_124409.obs"
    if not obs_path.exists():
        return {"skipped": f"{obs_path} not found"}
    cfg = load_config(None)
    batch = prepare_epochs(
        read_obs(obs_path), read_navs([d / "hksc1180.19n", d / "hksc1180.19b"]), cfg.gnss
    )
    opts = epoch_options(REFERENCE, cfg)
    t_wls, ref = _median_time(lambda: solve_epochs(batch, cfg.gnss, cfg.solver, opts), repeat)
    rep = max(1, min(repeat, 3))
    t_fgo, _ = _median_time(lambda: solve_graph(batch, cfg, opts, ref, "batch"), rep)
    t_isam, (_, run) = _median_time(lambda: solve_graph(batch, cfg, opts, ref, "isam2"), 1)
    lat = run.latency_s[np.isfinite(run.latency_s)] * 1e3
    navs = [d / "hksc1180.19n", d / "hksc1180.19b"]
    return {
        "epochs": batch.n_epochs,
        "rnx2rtkp_s": _rnx2rtkp_s(obs_path, navs, repeat),
        "wls_ef_s": t_wls,
        "fgo_batch_s": t_fgo,
        "fgo_vs_wls_ratio": t_fgo / t_wls,
        "isam2_drive_s": t_isam,
        "isam2_update_median_ms": float(np.median(lat)),
        "isam2_update_p99_ms": float(np.percentile(lat, 99)),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "targets": {
            "fgo_batch_s": "<= 5",
            "isam2_update_median_ms": "<= 5",
            "isam2_update_p99_ms": "<= 30",
        },
    }


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def bench_online_memory(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 7: a synthetic 1-hour 1 Hz drive (a 500 m circle at 10 m/s, 10 satellites,
    3 m noise) through the online engine: RSS after 10, 30 and 60 min for fixed-lag (must
    stay flat) and iSAM2 (grows; target peak <= 1 GB), and the update latency."""
    del data, repeat
    import numpy as np

    from fgnss.config import load_config
    from fgnss.gnss.constants import CLIGHT_MPS
    from fgnss.gnss.corrections import sagnac_m
    from fgnss.gnss.frames import enu_rotation, geodetic_to_ecef
    from fgnss.graph.builder import EpochInput
    from fgnss.graph.factors import EpochMeasurements
    from fgnss.graph.smoothers import OnlineEngine

    rng = np.random.default_rng(1)
    lat, lon = 22.3, 114.17
    x0 = np.asarray(geodetic_to_ecef(np.array([[lat, lon, 10.0]]))[0])
    rot = enu_rotation(np.array([lat]), np.array([lon]))[0]  # ECEF -> ENU rows
    az = np.radians(rng.uniform(0, 360, 10))
    el = np.radians(rng.uniform(15, 85, 10))
    los_enu = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=1)
    sats = x0 + 2.2e7 * (los_enu @ rot)
    cfg = load_config(None)
    out: dict[str, Any] = {"epochs": 3600}
    for mode in ("fixed-lag", "isam2"):
        eng = OnlineEngine(cfg, 1, mode)
        lat_ms, err, rss = [], [], {}
        rss0 = _rss_mb()
        for k in range(3600):
            ang = 10.0 * k / 500.0
            enu = np.array([500 * np.cos(ang), 500 * np.sin(ang), 0.0])
            x = x0 + rot.T @ enu
            clk_m = CLIGHT_MPS * (1e-4 + 1e-8 * k)
            pr = np.linalg.norm(sats - x, axis=1) + sagnac_m(sats, x) + clk_m
            pr += rng.normal(0, 3.0, len(pr))
            meas = EpochMeasurements(
                pr, sats, np.zeros(10, np.intp), np.full(10, 3.0), np.arange(10)
            )
            x_init = x + rng.normal(0, 5.0, 3) if k == 0 else None
            clk0 = np.array([clk_m]) if k == 0 else None
            fix = eng.step(EpochInput(float(k), meas, x_init, clk0))
            assert fix is not None
            lat_ms.append(fix.latency_s * 1e3)
            err.append(float(np.linalg.norm(fix.x_ecef_m - x)))
            if k + 1 in (600, 1800, 3600):
                rss[k + 1] = _rss_mb() - rss0
        key = mode.replace("-", "_")
        out[f"{key}_rss_growth_mb_10_30_60min"] = [round(rss[n], 1) for n in (600, 1800, 3600)]
        out[f"{key}_update_median_ms"] = float(np.median(lat_ms))
        out[f"{key}_update_p99_ms"] = float(np.percentile(lat_ms, 99))
        out[f"{key}_error_median_m"] = float(np.median(err[60:]))
    out["peak_rss_mb"] = _peak_rss_mb()
    out["targets"] = {"fixed_lag": "flat RSS", "isam2 peak RSS": "<= 1024 MB"}
    return out


def bench_live(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 7: the live API end to end (one epoch's signal selection, satellite states,
    WLS fix, graph update) on tst2019, vs the numpy WLS of one epoch alone."""
    del repeat
    import numpy as np

    from fgnss.config import load_config
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs
    from fgnss.live import LivePositioner
    from fgnss.methods import REFERENCE, epoch_options

    d = data / "tst2019"
    obs_path = d / "COM3_190428_124409.obs"
    if not obs_path.exists():
        return {"skipped": f"{obs_path} not found"}
    cfg = load_config(None)
    obs = read_obs(obs_path)
    nav = read_navs([d / "hksc1180.19n", d / "hksc1180.19b"])
    n = min(obs.n_epochs, 1000)
    pos = LivePositioner(cfg, "isam2")
    lat = np.array([pos.step(obs.epoch(e), nav).latency_s for e in range(n)]) * 1e3
    opts = epoch_options(REFERENCE, cfg)
    wls = []
    for e in range(0, n, 5):
        t0 = time.perf_counter()
        solve_epochs(prepare_epochs(obs.epoch(e), nav, cfg.gnss), cfg.gnss, cfg.solver, opts)
        wls.append((time.perf_counter() - t0) * 1e3)
    lat = lat[lat > 0]
    return {
        "epochs": n,
        "live_epoch_median_ms": float(np.median(lat)),
        "live_epoch_p99_ms": float(np.percentile(lat, 99)),
        "wls_one_epoch_median_ms": float(np.median(wls)),
        "live_vs_wls_ratio": float(np.median(lat) / np.median(wls)),
    }


def bench_demo(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 8: `fgnss demo` from an empty dataset cache (both drives simulated, every
    method, reports): wall time, target <= 90 s."""
    del data, repeat
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, FGNSS_CACHE=str(Path(tmp) / "cache"))
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "fgnss.cli", "demo", "--out", str(Path(tmp) / "demo")],
            env=env,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "fgnss.cli", "demo", "--out", str(Path(tmp) / "demo")],
            env=env,
            capture_output=True,
            text=True,
        )
        cached = time.perf_counter() - t1
    return {
        "exit_code": r.returncode,
        "demo_fresh_cache_s": wall,
        "demo_cached_s": cached,
        "targets": {"demo_fresh_cache_s": "<= 90"},
    }


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child_peak_mb(code: str, *args: str) -> tuple[float, float]:
    """Run `code` in a fresh interpreter; (its peak RSS in MB, wall seconds)."""
    import subprocess

    wrapped = (
        "import resource, sys, time\n"
        "t0 = time.perf_counter()\n"
        f"{code}\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,"
        " time.perf_counter() - t0)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", wrapped, *args], capture_output=True, text=True, check=True
    )
    peak, secs = r.stdout.split()[-2:]
    return float(peak), float(secs)


def bench_big_files(data: Path, repeat: int) -> dict[str, Any]:
    """Peak RSS reading a 100 MB UBX log (the F9 log repeated, and 100 MB of random bytes)
    and a 200 MB RINEX 3 observation file (tst2019 repeated with shifted epochs), each in a
    fresh process; the baseline is the file size."""
    import datetime as dt
    import tempfile

    import numpy as np

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        log = (data / "ubx" / "f9p_rawx_sfrbx.ubx").read_bytes()
        (t / "big.ubx").write_bytes(log * (100_000_000 // len(log) + 1))
        rng = np.random.default_rng(1)
        (t / "blob.ubx").write_bytes(rng.integers(0, 256, 100_000_000, dtype=np.uint8).tobytes())
        src = (data / "tst2019" / "COM3_190428_124409.obs").read_text().splitlines()
        end = next(i for i, ln in enumerate(src) if "END OF HEADER" in ln) + 1
        body = src[end:]
        with (t / "big.obs").open("w") as f:
            f.write("\n".join(src[:end]) + "\n")
            k = 0
            while f.tell() < 200_000_000:
                for ln in body:
                    if ln.startswith(">"):
                        y, mo, d, h, mi = (int(v) for v in ln[2:21].split()[:5])
                        ts = dt.datetime(y, mo, d, h, mi, int(float(ln[19:29])))
                        ts += dt.timedelta(seconds=1800 * k)
                        ln = f"> {ts:%Y %m %d %H %M} {ts.second:2d}.0000000" + ln[29:]
                    f.write(ln + "\n")
                k += 1
        for name, code in (
            ("ubx_100mb", "from fgnss.io.ubx import read_ubx; read_ubx(sys.argv[1])"),
            ("ubx_random_100mb", "from fgnss.io.ubx import read_ubx; read_ubx(sys.argv[1])"),
            ("rinex_obs_200mb", "from fgnss.gnss.rinex import read_obs; read_obs(sys.argv[1])"),
        ):
            fname = {"ubx_100mb": "big.ubx", "ubx_random_100mb": "blob.ubx"}.get(name, "big.obs")
            peak, secs = _child_peak_mb(code, str(t / fname))
            out[f"{name}_file_mb"] = (t / fname).stat().st_size / 1e6
            out[f"{name}_peak_rss_mb"] = peak
            out[f"{name}_s"] = secs
    out["targets"] = {k: "<= 1000" for k in out if k.endswith("_peak_rss_mb")}
    return out


def _wall(cmd: list[str], repeat: int, env: dict[str, str] | None = None) -> float:
    """Median wall time (s) of a command run `repeat` times (output discarded)."""
    import subprocess

    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _rnx2rtkp_s(obs: Path, navs: list[Path], repeat: int) -> float | str:
    """RTKLIB's rnx2rtkp (single point, GPS + BeiDou) on the files: the median wall time of
    `repeat` runs, or why it was not run."""
    import shutil
    import tempfile

    rtk = os.environ.get("RNX2RTKP") or shutil.which("rnx2rtkp")
    if not rtk:
        return "not found (set RNX2RTKP=/path/to/rnx2rtkp; Debian: rtklib)"
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [rtk, "-p", "0", "-sys", "G,C", "-o", str(Path(tmp) / "r.pos"), str(obs)]
        return _wall([*cmd, *map(str, navs)], repeat)


def bench_cli(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 14: end to end through the CLI on tst2019 GC (1760 epochs): `fgnss --help`, wls-ef
    without and with the report, batch fgo and fgo-gnc; baselines in the same run: the
    interpreter's start, `import numpy`, and RTKLIB's rnx2rtkp on the same files when
    $RNX2RTKP names it (its figures are the issue's reference: rnx2rtkp 0.42 s)."""
    import tempfile

    d = data / "tst2019"
    obs = d / "COM3_190428_124409.obs"
    navs = [d / "hksc1180.19n", d / "hksc1180.19b"]
    if not obs.exists():
        return {"skipped": f"{obs} not found"}
    exe = [sys.executable, "-m", "fgnss.cli"]
    fgnss_bin = Path(sys.executable).parent / "fgnss"
    if fgnss_bin.exists():  # the installed entry point, as users run it
        exe = [str(fgnss_bin)]
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        args = ["solve", "--obs", str(obs), "--nav", str(navs[0]), "--nav", str(navs[1])]
        args += ["--set", "gnss.systems=[G,C]", "--out", str(Path(tmp) / "o"), "--force"]
        out["python_start_s"] = _wall([sys.executable, "-c", "pass"], repeat)
        out["import_numpy_s"] = _wall([sys.executable, "-c", "import numpy"], repeat)
        out["help_s"] = _wall([*exe, "--help"], repeat)
        no_report = ["--set", "output.report=false"]
        out["wls_ef_s"] = _wall([*exe, *args, "--methods", "wls-ef", *no_report], repeat)
        out["wls_ef_report_s"] = _wall([*exe, *args, "--methods", "wls-ef"], repeat)
        rep = max(1, min(repeat, 2))
        out["fgo_s"] = _wall([*exe, *args, "--methods", "fgo", *no_report], rep)
        out["fgo_gnc_s"] = _wall([*exe, *args, "--methods", "fgo-gnc", *no_report], 1)
        out["rnx2rtkp_s"] = _rnx2rtkp_s(obs, navs, repeat)
    targets = {"help_s": 0.15, "wls_ef_s": 0.6, "wls_ef_report_s": 1.0, "fgo_s": 3.0,
               "fgo_gnc_s": 8.0}  # fmt: skip
    out["targets"] = {k: f"<= {v}" for k, v in targets.items()}
    if isinstance(out["rnx2rtkp_s"], float):
        # the figures are for a machine where rnx2rtkp took 0.42 s: the same ratios
        # judge them on a slower or busier one
        ratio = {k: out[k] / out["rnx2rtkp_s"] for k in targets}
        out["vs_rnx2rtkp"] = {k: round(v, 2) for k, v in ratio.items()}
        out["target_vs_rnx2rtkp"] = {k: round(v / 0.42, 2) for k, v in targets.items()}
        out["met_by_ratio"] = {k: ratio[k] <= targets[k] / 0.42 for k in targets}
    return out


def bench_odometry(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 15: LiDAR odometry per scan (the movable-object filter, KISS-ICP registration
    and the quality test) on the real 64,672-point UrbanNav HDL-32E frame, registered
    against a map of itself after known motions, and on the embedded simulated drive's
    scans; target <= 60 ms per scan."""
    import numpy as np

    from fgnss.config import load_config
    from fgnss.gnss.frames import rot_rpy
    from fgnss.io.pcd import read_pcd
    from fgnss.lidar.odometry import ScanOdometry, pose_matrix, scan_xyz

    cfg = load_config(None, [])
    out: dict[str, Any] = {}
    pcd = data / "lidar" / "urbannav_hk_hdl32e_frame.pcd"
    if pcd.exists():
        pts = read_pcd(pcd)
        sp0 = scan_xyz(pts, cfg.odometry, cfg.lidar)
        times, errs, filt = [], [], []
        rng = np.random.default_rng(0)
        for _ in range(max(repeat, 5)):
            odo = ScanOdometry(cfg.odometry)
            odo.step(sp0.xyz, 0, None, None, sp0.ground)
            step_m = np.array([rng.uniform(0.5, 1.5), rng.uniform(-0.3, 0.3), 0.0])
            motion = pose_matrix(rot_rpy(0, 0, np.radians(rng.uniform(-3, 3))), step_m)
            moved = pts.copy()
            inv = np.linalg.inv(motion)
            p = np.stack([pts["x"], pts["y"], pts["z"]], 1) @ inv[:3, :3].T + inv[:3, 3]
            moved["x"], moved["y"], moved["z"] = p[:, 0], p[:, 1], p[:, 2]
            t0 = time.perf_counter()
            sp = scan_xyz(moved, cfg.odometry, cfg.lidar)
            filt.append(time.perf_counter() - t0)
            r = odo.step(sp.xyz, 100_000_000, None, motion, sp.ground)
            times.append(r.seconds)
            errs.append(float(np.linalg.norm(r.rel[:3, 3] - motion[:3, 3])))
        out["hdl32e_points"] = len(pts)
        out["hdl32e_filter_ms_median"] = 1e3 * statistics.median(filt)
        out["hdl32e_register_ms_median"] = 1e3 * statistics.median(times)
        out["hdl32e_per_scan_ms_median"] = 1e3 * statistics.median(
            [a + b for a, b in zip(filt, times, strict=True)]
        )
        out["hdl32e_motion_error_m_max"] = max(errs)
    else:
        out["hdl32e"] = f"{pcd} not found"
    from fgnss.datasets import ensure_dataset
    from fgnss.sources.drive import sim_drive

    d = ensure_dataset("hk_drive_dynamic")
    odo = ScanOdometry(cfg.odometry)
    per_scan = []
    for k, (t_ns, load) in enumerate(sim_drive(d).scans()):
        if k >= 40:
            break
        t0 = time.perf_counter()
        sp = scan_xyz(load(), cfg.odometry, cfg.lidar)
        odo.step(sp.xyz, t_ns, sp.times, None, sp.ground)
        per_scan.append(time.perf_counter() - t0)
    out["sim_per_scan_ms_median"] = 1e3 * statistics.median(per_scan[1:])
    out["targets"] = {"hdl32e_per_scan_ms_median": "<= 60", "sim_per_scan_ms_median": "<= 60"}
    return out


def _odometry_score(folder: Path, sets: tuple[str, ...]) -> dict[str, Any]:
    """eval.odometry's figures for one simulated drive, seeded as `fgnss solve` seeds it."""
    from fgnss.config import load_config
    from fgnss.eval.odometry import score_simulated_drive
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs
    from fgnss.methods import REFERENCE, epoch_options

    cfg = load_config(None, list(sets))
    batch = prepare_epochs(
        read_obs(folder / "rover.obs"), read_navs([folder / "rover.nav"]), cfg.gnss
    )
    ref = solve_epochs(batch, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    t0 = time.perf_counter()
    out = score_simulated_drive(folder, batch, ref, cfg).as_dict()
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def bench_odometry_truth(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 15: LiDAR odometry against the simulator's truth on the embedded drives as
    they are (1 Hz scans) and re-simulated at 10 Hz for their first 40 s (same scenario and
    seed): per epoch the error in % of the distance, KITTI's sub-sequence error (50-800 m),
    the yaw drift per 100 m; targets 1 % (10 Hz) / 3 % (1 Hz), 0.5 deg / 100 m. Issue 36: the
    flat corridor at 1 and 10 Hz, the error per body axis and the factor sigmas' 3-sigma
    coverage per axis (>= 95 %)."""
    import tempfile

    from fgnss.datasets import DATASETS, ensure_dataset
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import load_scenario

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, spec in DATASETS.items():
            out[f"{name}_1hz"] = _odometry_score(ensure_dataset(name), spec.solve_sets)
            sc = spec.scenario()
            sc = sc.model_copy(update={
                "duration_s": 40.0, "lidar": sc.lidar.model_copy(update={"rate_hz": 10.0}),
            })  # fmt: skip
            d = Path(tmp) / name
            simulate(sc, spec.seed, d, progress=False)
            out[f"{name}_10hz_40s"] = _odometry_score(d, spec.solve_sets)
        # issue 36: the degenerate corridor (flat facades, nothing along the street)
        for rate, dur in ((1.0, 120.0), (10.0, 40.0)):
            sc = load_scenario("flat_corridor", dur)
            sc = sc.model_copy(update={"lidar": sc.lidar.model_copy(update={"rate_hz": rate})})
            d = Path(tmp) / f"corridor_{rate:g}hz"
            simulate(sc, 21, d, progress=False)
            out[f"flat_corridor_{rate:g}hz_{dur:g}s"] = _odometry_score(d, ())
    out["targets"] = {
        "*_10hz_40s.segment_error_pct": "<= 1", "*_1hz.segment_error_pct": "<= 3",
        "*.yaw_drift_deg_per_100m": "|x| <= 0.5",
        "flat_corridor_10hz_40s.axis_error_pct[1:]": "<= 1 (across, up: the constrained axes)",
        "*.within_3sigma": ">= 0.95 per axis",
    }  # fmt: skip
    return out


def bench_causal(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 33: the online modes against the causal bound (tools/causal_bound.py: each
    epoch's fix from the batch graph over the epochs up to it): tst2019 (every 15th truth
    epoch, with and without `graph.tdcp`) and the embedded drives (fgo-ne, default
    detector). Targets: isam2 <= 1.10x the bound, fixed-lag <= 1.05x."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from causal_bound import causal_bound

    from fgnss.datasets import DATASETS, ensure_dataset
    from fgnss.io.truth import read_truth
    from fgnss.sources.drive import open_files, simulated

    out: dict[str, Any] = {}
    d = data / "tst2019"
    if (d / "COM3_190428_124409.obs").exists():
        for name, sets in (("tst2019", []), ("tst2019_tdcp", ["graph.tdcp=true"])):
            navs = [d / "hksc1180.19n", d / "hksc1180.19b"]
            truth = read_truth(d / "groundTruth_TST.csv")
            drive = open_files(d / "COM3_190428_124409.obs", navs, truth=truth)
            out[name] = causal_bound(drive, sets, "fgo", 15)
    for name, spec in DATASETS.items():
        drive = simulated(ensure_dataset(name), name)
        out[name] = causal_bound(drive, list(spec.solve_sets), "fgo-ne", 1)
    out["targets"] = {"isam2 / bound": "<= 1.10", "fixed-lag / bound": "<= 1.05"}
    return out


def bench_online(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 15: online with odometry and the map keeps up with a 10 Hz LiDAR and 1 Hz GNSS:
    a simulated 30 s drive (dynamic_drive preset, 10 Hz scans) replayed through `run_live`
    (isam2, the bus+map gate, every scan registered by the online odometry), processing
    seconds per second of data (target <= 0.7); the same at 1 Hz scans for reference."""
    import tempfile

    from fgnss.config import load_config
    from fgnss.live import LivePositioner, run_live
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import Scenario, load_scenario
    from fgnss.sources.drive import sim_drive
    from fgnss.sources.stream import iter_epochs

    out: dict[str, Any] = {}
    tmp = Path(tempfile.mkdtemp(prefix="fgnss-online-"))
    duration_s = 30.0
    for rate in (10.0, 1.0):
        sc = load_scenario("dynamic_drive", duration_s).model_dump()
        sc["lidar"]["rate_hz"] = rate
        d = tmp / f"sim{rate:g}"
        simulate(Scenario.model_validate(sc), 4, d, progress=False)
        sets = ["graph.lidar_odometry=true", "gating.detector=bus+map", "output.report=false"]
        pos = LivePositioner(load_config(None, sets))
        epochs = iter_epochs(str(d / "rover.obs"), [d / "rover.nav"], pace=0, drive=sim_drive(d))
        t0 = time.perf_counter()
        summary = run_live(pos, epochs, tmp / f"live{rate:g}", name="isam2-ne")
        wall = time.perf_counter() - t0
        out[f"lidar_{rate:g}hz"] = {
            "epochs": summary["n_epochs"],
            "fixes": summary["n_fixes"],
            "odometry": summary.get("odometry"),
            "wall_s": round(wall, 1),
            "s_per_s_of_data": round(wall / duration_s, 3),
            "latency_ms_median": round(summary["latency_ms"]["median"], 1),
        }
    out["target_s_per_s"] = "<= 0.7 (10 Hz LiDAR, 1 Hz GNSS)"
    return out


def bench_sweep(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 17: a 2-drive x 4-setting sweep (the embedded datasets, wls-ef and wls-ef-ne,
    four elevation masks) on a LocalCluster of 2 workers against the same 8 runs one after
    the other in this process; the datasets are generated before either is timed."""
    import tempfile

    import yaml

    from fgnss.datasets import ensure_dataset
    from fgnss.sweep.manifest import expand, load_manifest
    from fgnss.sweep.runner import run_one, run_sweep

    names = ["busstop_static", "hk_drive_dynamic"]
    for n in names:
        ensure_dataset(n)
    doc = {
        "drives": [{"name": n, "dataset": n} for n in names],
        "methods": ["wls-ef", "wls-ef-ne"],
        "grid": {"gnss.elevation_mask_deg": [10, 15, 20, 25]},
    }
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        man = Path(tmp) / "sweep.yaml"
        man.write_text(yaml.safe_dump(doc))
        m, root = load_manifest(man)
        t0 = time.perf_counter()
        for r in expand(m, root, Path(tmp) / "serial"):
            rec = run_one(r.__dict__)
            assert rec["status"] == "ok", rec["error"]
        out["serial_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = run_sweep(man, Path(tmp) / "sweep", workers=2)
        out["sweep_2_workers_s"] = time.perf_counter() - t0
        assert all(r["status"] == "ok" for r in res.records)
        t0 = time.perf_counter()
        run_sweep(man, Path(tmp) / "sweep", workers=2)
        out["resume_all_finished_s"] = time.perf_counter() - t0
    out["runs"] = 8
    out["speedup_vs_serial"] = out["serial_s"] / out["sweep_2_workers_s"]
    return out


def bench_tdcp(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 18: on tst2019 GC, batch fgo with and without the carrier-phase factors (time
    and accuracy in the same run), and the TDCP displacements against the truth's between
    consecutive epochs that both have truth."""
    import numpy as np

    from fgnss.config import load_config
    from fgnss.eval.metrics import compute_metrics, enu_errors
    from fgnss.gnss.epoch_solvers import ref_fixes, solve_epochs
    from fgnss.gnss.frames import geodetic_to_ecef
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs
    from fgnss.gnss.tdcp import drive_tdcp
    from fgnss.io.truth import read_truth
    from fgnss.methods import epoch_options, fixes
    from fgnss.pipeline import solve_batch

    d = data / "tst2019"
    obs = d / "COM3_190428_124409.obs"
    if not obs.exists():
        return {"skipped": f"{obs} not found"}
    truth = read_truth(d / "groundTruth_TST.csv")
    out: dict[str, Any] = {}
    for on in (False, True):
        cfg = load_config(None, ["gnss.systems=[G,C]", f"graph.tdcp={str(on).lower()}"])
        b = prepare_epochs(read_obs(obs), read_navs([d / "hksc1180.19n", d / "hksc1180.19b"]),
                           cfg.gnss)  # fmt: skip
        llh = truth.at(b.t_ns)
        has = np.all(np.isfinite(llh), axis=1)
        t, res = _median_time(lambda: solve_batch(b, cfg, ["fgo", "isam2"]), max(1, min(repeat, 2)))  # noqa: B023
        key = "with_tdcp" if on else "without"
        out[f"fgo_isam2_s_{key}"] = t  # fgo and isam2 together
        for m in ("fgo", "isam2"):
            sol = res[m].sol
            met = compute_metrics(enu_errors(sol.x_ecef_m, llh), has, fixes(sol), res[m].n_excluded)
            out[f"{m}_{key}"] = {k: met[k] for k in ("mae_3d_m", "rmse_h_m", "rmse_v_m")}
        if on:
            ref = solve_epochs(b, cfg.gnss, cfg.solver, epoch_options("wls-ef", cfg))
            ok = ref_fixes(ref)
            last = np.maximum.accumulate(np.where(ok, np.arange(b.n_epochs), -1))
            x = np.where((last >= 0)[:, None], ref.x_ecef_m[np.maximum(last, 0)], np.nan)
            pairs = drive_tdcp(b, x, ok, cfg.gnss, cfg.tdcp).pairs
            xt = geodetic_to_ecef(llh)
            errs = []
            for k in range(1, b.n_epochs):
                disp = pairs[k].disp
                if disp is not None and has[k] and has[k - 1]:
                    errs.append(float(np.linalg.norm(disp.d_ecef_m - (xt[k] - xt[k - 1]))))
            out["tdcp_pairs_ok"] = sum(p.disp is not None for p in pairs)
            out["tdcp_pairs_with_truth"] = len(errs)
            out["tdcp_displacement_error_m"] = {
                "median": float(np.median(errs)), "p90": float(np.percentile(errs, 90)),
            }  # fmt: skip
    out["time_ratio_tdcp"] = out["fgo_isam2_s_with_tdcp"] / out["fgo_isam2_s_without"]
    out["targets"] = {
        "time_ratio_tdcp": "<= 1.5",
        "tdcp_displacement_error_m.median": "<= 0.10",
        "fgo_with_tdcp.rmse_h_m": "<= 5",
        "fgo_with_tdcp.mae_3d_m": "<= 8",
    }
    return out


def bench_map(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 15: the local map on the embedded simulated drives, placed with fgo-ne's fixes
    (batch, smoothed) and seen from the estimated antenna: per epoch the share of true
    façade surface within 30 m and below 25 m that a map point within 0.3 m covers (median,
    p10), the share of map points inside true vehicle boxes (max over epochs), the map
    update time per epoch and its memory."""
    import tempfile

    import numpy as np

    from fgnss.config import load_config
    from fgnss.datasets import DATASETS, ensure_dataset
    from fgnss.eval.mapping import facade_coverage, load_scene_truth, share_in_vehicles
    from fgnss.gnss.frames import ecef_to_enu, geodetic_to_ecef
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated
    from fgnss.stages.lidar_pass import local_map_pass

    out: dict[str, Any] = {}
    for name in ("hk_drive_dynamic", "busstop_static"):
        d = ensure_dataset(name)
        cfg = load_config(None, ["output.report=false", *DATASETS[name].solve_sets])
        drive = simulated(d, name)
        with tempfile.TemporaryDirectory() as tmp:
            res = run_solve(drive, cfg, ["fgo-ne"], Path(tmp) / "run")
        assert drive.truth is not None
        origin = drive.truth.at(res.batch.t_ns[:1])[0]
        truth = load_scene_truth(d / "scene.json", origin)
        cover, inside, times, mem = [], [], [], 0
        x_fix = res.methods["fgo-ne"].sol.x_ecef_m
        true_enu = ecef_to_enu(geodetic_to_ecef(drive.truth.at(res.batch.t_ns)), origin)
        est_enu = np.full_like(true_enu, np.nan)
        ok = np.all(np.isfinite(x_fix), axis=1)
        est_enu[ok] = ecef_to_enu(x_fix[ok], origin)
        tol = drive.pairing_tolerance_s
        steps = local_map_pass(res.batch, drive.lidar, x_fix, cfg, origin, tol, res.obstacles)  # type: ignore[arg-type]
        t_prev = time.perf_counter()
        for e, t_s, _body, lm in steps:
            times.append(time.perf_counter() - t_prev)
            # as the gate sees it: the map about the estimated antenna, the scene about the
            # true one (the fix's own absolute error is not the map's)
            pts = lm.points + (true_enu[e] - est_enu[e])
            cover.append(facade_coverage(pts, truth, true_enu[e]))
            inside.append(share_in_vehicles(pts, truth, t_s))
            mem = max(mem, lm.nbytes())
            t_prev = time.perf_counter()
        c = np.array(cover)
        c = c[np.isfinite(c)]
        out[name] = {
            "epochs": len(cover),
            "facade_coverage_median": float(np.median(c)) if c.size else None,
            "facade_coverage_p10": float(np.percentile(c, 10)) if c.size else None,
            "map_points_in_vehicles_max": float(np.max(inside)) if inside else None,
            "map_points_in_vehicles_median": float(np.median(inside)) if inside else None,
            "map_points_in_vehicles_p95": float(np.percentile(inside, 95)) if inside else None,
            "worst_epochs": [int(i) for i in np.argsort(inside)[-3:]],
            "scan_to_map_ms_median": 1e3 * float(np.median(times)),
            "map_peak_mb": mem / 1e6,
        }
    out["targets"] = {"map_points_in_vehicles_max": "<= 0.01"}
    return out


def bench_mapgate(data: Path, repeat: int) -> dict[str, Any]:
    """Issue 16: the map gate on the three embedded simulated drives: building and bus NLOS
    precision / recall against labels.csv (above the 15 deg mask), false-bus scans, MAE of
    wls-ef-ne and fgo-ne with bus-ray and bus+map, fgo on the LOS-only observations (the
    perfect gate), and the map gate's time per epoch (skyline + labels)."""
    import csv
    import tempfile

    import numpy as np

    from fgnss.config import load_config
    from fgnss.datasets import DATASETS, ensure_dataset
    from fgnss.eval.detection import false_bus_scans
    from fgnss.eval.gating import gating_scores, los_only
    from fgnss.eval.metrics import enu_errors
    from fgnss.gating.skyline import skyline, skyline_criterion
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.inputs import read_inputs
    from fgnss.methods import fixes
    from fgnss.outputs import truth_at_epochs
    from fgnss.pipeline import run_solve, solve_batch
    from fgnss.sources.drive import simulated

    out: dict[str, Any] = {}
    tmp = Path(tempfile.mkdtemp(prefix="fgnss-mapgate-"))
    for name in ("canyon_drive", "hk_drive_dynamic", "busstop_static"):
        d = ensure_dataset(name)
        drive = simulated(d, name)
        sets = list(DATASETS[name].solve_sets)
        row: dict[str, Any] = {}
        fgo_ne_fix: Any = None
        for det in ("bus-ray", "bus+map"):
            cfg = load_config(None, [*sets, f"gating.detector={det}"])
            o = tmp / f"{name}-{det}"
            t0 = time.perf_counter()
            res = run_solve(drive, cfg, ["wls-ef-ne", "fgo", "fgo-ne"], o, force=True)
            fgo_ne = res.methods["fgo-ne"].sol
            fgo_ne_fix = (fgo_ne.x_ecef_m, fixes(fgo_ne))
            s = gating_scores(o / "satellites.csv", d / "labels.csv", 15.0)
            frames = list(csv.DictReader((o / "frames.csv").open()))
            row[det] = {
                "wall_s": round(time.perf_counter() - t0, 1),
                **{
                    k: s[k]
                    for k in (
                        "precision_building",
                        "recall_building",
                        "precision_bus",
                        "recall_bus",
                        "precision_any_nlos",
                        "recall_any_nlos",
                    )
                },
                "facade_rejected": sum(int(f["facade_rejected"] or 0) for f in frames),
                "false_bus_scan_rate": false_bus_scans(o, d / "objects.csv")["rate"],
                "mae_m": {m: round(v["mae_3d_m"], 2) for m, v in res.metrics.items()},
                "availability": {m: round(v["availability"], 2) for m, v in res.metrics.items()},
            }
        cfg = load_config(None, sets)
        obs, nav, _ = read_inputs(drive.obs, drive.navs)
        batch = los_only(prepare_epochs(obs, nav, cfg.gnss), d / "labels.csv")
        sol = solve_batch(batch, cfg, ["fgo"])["fgo"].sol
        llh = truth_at_epochs(drive.truth, batch, cfg)
        assert llh is not None
        # scored as the metrics score: the fixes (a bridged epoch is not one), with truth
        err = np.linalg.norm(enu_errors(sol.x_ecef_m, llh), axis=1)
        los_fix = fixes(sol) & np.isfinite(err)
        row["fgo_los_only_mae_m"] = round(float(np.mean(err[los_fix])), 2)
        row["fgo_los_only_availability"] = round(float(los_fix.mean()), 2)
        ratio = row["bus+map"]["mae_m"]["fgo-ne"] / row["fgo_los_only_mae_m"]
        row["fgo-ne_bus+map_vs_los_only"] = round(ratio, 2)
        x_ne, fix_ne = fgo_ne_fix  # on the epochs both fix
        err_ne = np.linalg.norm(enu_errors(x_ne, llh), axis=1)
        both = los_fix & fix_ne & np.isfinite(err_ne)
        row["common_epochs"] = int(both.sum())
        row["common_fgo-ne_bus+map_vs_los_only"] = round(
            float(np.mean(err_ne[both]) / np.mean(err[both])), 2
        )
        out[name] = row
    # Kumar et al.'s system (`--config kumar`) at the static point, with their Table 3-4
    # measure: the fixes' mean square horizontal distance from their centroid (m^2)
    d = ensure_dataset("busstop_static")
    cfg = load_config("kumar", list(DATASETS["busstop_static"].solve_sets))
    res = run_solve(simulated(d, "busstop_static"), cfg, list(cfg.output.methods),
                    tmp / "kumar", force=True)  # fmt: skip
    out["kumar_busstop_static"] = {
        m: {
            "mae_3d_m": round(v["mae_3d_m"], 2),
            "centroid_msd_h_m2": round(v["centroid_msd_h_m2"], 2),
        }
        for m, v in res.metrics.items()
    }
    # the gate's own cost per epoch on the canyon's real maps: the skyline of the map seen from
    # the antenna and the labels of the epoch's satellites; and the map stage per scan
    # (registration, carving, insertion, the view in the scan's frame)
    from fgnss.gating.skyplot import to_enu
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.methods import REFERENCE, epoch_options
    from fgnss.sources.drive import iter_frames
    from fgnss.stages.obstacles import FrameObstacles
    from fgnss.stages.odometry import epoch_velocities_enu

    d = ensure_dataset("canyon_drive")
    drive = simulated(d, "canyon_drive")
    cfg = load_config(None, ["gating.detector=bus+map"])
    obs, nav, _ = read_inputs(drive.obs, drive.navs)
    batch = prepare_epochs(obs, nav, cfg.gnss)
    ref = solve_epochs(batch, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    v = epoch_velocities_enu(batch, ref)
    stage = FrameObstacles(cfg)
    assert drive.lidar is not None
    g = cfg.gating
    gate_ms, stage_ms, n_vox, n_sat = [], [], [], []
    for fr in iter_frames(batch.t_ns, drive.lidar.scans(), drive.lidar.attitude(), 0.05):
        t0 = time.perf_counter()
        step = stage.step(fr, v[fr.epoch - 1] if fr.epoch else None)
        stage_ms.append(1e3 * (time.perf_counter() - t0))
        if step.map_view is None or not np.isfinite(fr.yaw_rad):
            continue
        r, t = stage.extr.lidar_to_antenna_enu(fr.roll_rad, fr.pitch_rad, fr.yaw_rad)
        p_enu = to_enu(step.map_view.points_lidar, r, t)
        m = batch.valid[fr.epoch] & np.isfinite(ref.el_deg[fr.epoch])
        az, el, cn0 = ref.az_deg[fr.epoch, m], ref.el_deg[fr.epoch, m], batch.cn0_dbhz[fr.epoch, m]
        t1 = time.perf_counter()
        sky = skyline(p_enu, step.map_view.cut, g.map_cell_m, g.facade_extension_m,
                      g.map_az_bin_deg, g.map_range_m)  # fmt: skip
        skyline_criterion(az, el, cn0, sky, g.yaw_sigma_deg, g.map_pos_sigma_m, g.map_margin_deg,
                          g.cn0_slope_db, g.cn0_drop_db)  # fmt: skip
        gate_ms.append(1e3 * (time.perf_counter() - t1))
        n_vox.append(len(p_enu))
        n_sat.append(int(m.sum()))
    out["map_gate_ms_per_epoch"] = {
        "median": round(float(np.median(gate_ms)), 2),
        "p95": round(float(np.percentile(gate_ms, 95)), 2),
        "max": round(float(np.max(gate_ms)), 2),
        "map_voxels_median": int(np.median(n_vox)),
        "satellites_median": int(np.median(n_sat)),
    }
    out["frame_stage_ms_per_scan_with_map"] = {
        "median": round(float(np.median(stage_ms)), 1),
        "p95": round(float(np.percentile(stage_ms, 95)), 1),
    }
    out["targets"] = {"map_gate_ms_per_epoch": "<= 20", "fgo-ne_bus+map_vs_los_only": "<= 1.5"}
    return out


SECTIONS: dict[str, Callable[[Path, int], dict[str, Any]]] = {
    "map": bench_map,
    "mapgate": bench_mapgate,
    "tdcp": bench_tdcp,
    "odometry_truth": bench_odometry_truth,
    "sweep": bench_sweep,
    "cli": bench_cli,
    "odometry": bench_odometry,
    "online": bench_online,
    "big_files": bench_big_files,
    "gating": bench_gating,
    "detection": bench_detection,
    "memory": bench_drive_memory,
    "gnss": bench_gnss,
    "sim": bench_sim,
    "ingest": bench_ingest,
    "graph": bench_graph,
    "causal": bench_causal,
    "online_memory": bench_online_memory,
    "live": bench_live,
    "demo": bench_demo,
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--data",
        type=Path,
        default=Path(os.environ.get("FGNSS_DATA", REPO.parent / "shared" / "data")),
    )
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--only", default=None, help="comma-separated sections")
    args = ap.parse_args()
    only = set(args.only.split(",")) if args.only else set(SECTIONS)
    names = [n for n in SECTIONS if n in only]
    if len(names) == 1:
        results = {names[0]: SECTIONS[names[0]](args.data, args.repeat)}
    else:  # each section in a fresh process: RSS and timings of one do not leak into another
        import subprocess
        import tempfile

        results = {}
        for name in names:
            with tempfile.NamedTemporaryFile(suffix=".json") as tmp:
                cmd = [sys.executable, __file__, "--only", name, "--json", tmp.name]
                cmd += ["--data", str(args.data), "--repeat", str(args.repeat)]
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                results[name] = json.loads(Path(tmp.name).read_text())[name]
    for name, res in results.items():
        print(f"[{name}]")
        for k, v in res.items():
            if isinstance(v, float):
                print(f"  {k:32s} {v:10.4f}")
            else:
                print(f"  {k:32s} {v}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
