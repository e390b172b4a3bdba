"""LiDAR odometry (KISS-ICP components) against the known motion of a synthetic street: a
textured static world sampled afresh from each sensor pose, 10 Hz scans read at 1 Hz epochs."""

from __future__ import annotations

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.gnss.frames import rot_rpy
from fgnss.lidar.odometry import (
    FAR,
    OK,
    ScanOdometry,
    body_T_lidar,
    epoch_odometry,
    interpolate_pose,
    pose_matrix,
    rpy_of,
)


def _world(rng: np.random.Generator) -> np.ndarray:
    """A street 300 m long: a rough ground, façades at y = +-12 m with balconies and
    pillars, poles every ~9 m (N, 3)."""
    n = 150_000
    g = np.c_[rng.uniform(-20, 320, n), rng.uniform(-12, 12, n), rng.normal(0, 0.03, n)]
    walls = []
    for side in (-12.0, 12.0):
        m = 120_000
        x, z = rng.uniform(-20, 320, m), rng.uniform(0, 15, m)
        relief = 0.6 * (np.mod(x, 7.0) < 1.5) + 0.4 * (np.mod(z, 3.0) < 0.3)
        walls.append(np.c_[x, side - np.sign(side) * relief, z])
    poles = []
    for x0 in np.arange(0, 300, 9.0) + rng.uniform(-1, 1, 34):
        for side in (-9.5, 9.5):
            h = rng.uniform(0, 6, 300)
            a = rng.uniform(0, 2 * np.pi, 300)
            poles.append(np.c_[x0 + 0.15 * np.cos(a), side + 0.15 * np.sin(a), h])
    return np.vstack([g, *walls, *poles])


def _scan(world: np.ndarray, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The world points within 60 m of the sensor, in its frame, a fresh random subset."""
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    r = np.linalg.norm(local[:, :2], axis=1)
    keep = (r > 2.0) & (r < 60.0) & (rng.random(len(local)) < 0.35)
    return np.asarray(local[keep] + rng.normal(0, 0.02, (int(keep.sum()), 3)))


def _truth_poses(t_s: np.ndarray) -> np.ndarray:
    """A car accelerating to 8 m/s along the street with a gentle lane change (4x4 each)."""
    x = np.where(t_s < 5, 0.8 * t_s**2, 20 + 8 * (t_s - 5))
    y = 1.5 * np.sin(t_s / 6.0)
    yaw = np.arctan2(np.gradient(y, t_s), np.gradient(x, t_s) + 1e-9)
    return np.array([pose_matrix(rot_rpy(0, 0, a), np.array([px, py, 1.9]))
                     for px, py, a in zip(x, y, yaw, strict=True)])  # fmt: skip


@pytest.mark.parametrize("rate_hz", [10.0, 1.0])
def test_odometry_recovers_the_motion(rate_hz: float) -> None:
    """Seeded with a noisy prediction (0.3 m and 0.5 deg off, as a Doppler velocity and an INS
    would give), the registrations recover the motion within 1 % (10 Hz) / 3 % (1 Hz) of
    the distance, the yaw within 0.5 deg per 100 m."""
    rng = np.random.default_rng(4)
    world = _world(rng)
    cfg = load_config(None, [])
    t = np.arange(0.0, (12.0 if rate_hz >= 10 else 25.0) + 1e-9, 1.0 / rate_hz)
    truth = _truth_poses(t)
    odo = ScanOdometry(cfg.odometry)
    results = []
    for k, (tk, p) in enumerate(zip(t, truth, strict=True)):
        seed = None
        if k:
            rel = np.linalg.inv(truth[k - 1]) @ p
            noise = pose_matrix(rot_rpy(0, 0, np.radians(0.5)), rng.normal(0, 0.3 / np.sqrt(3), 3))
            seed = rel @ noise
        results.append(odo.step(_scan(world, p, rng), int(tk * 1e9), None, seed))
    assert [r.status for r in results[1:]].count(OK) >= 0.95 * (len(t) - 1)
    err = dist = yaw_err = 0.0
    for k in range(1, len(t)):
        rel_true = np.linalg.inv(truth[k - 1]) @ truth[k]
        err += float(np.linalg.norm(results[k].rel[:3, 3] - rel_true[:3, 3]))
        dist += float(np.linalg.norm(rel_true[:3, 3]))
        yaw_err += float(rpy_of(results[k].rel)[2] - rpy_of(rel_true)[2])
    limit = 0.01 if rate_hz >= 10 else 0.03
    assert err / dist < limit, (err, dist)
    assert abs(np.degrees(yaw_err)) / dist * 100 < 0.5
    assert np.median([r.fitness for r in results[1:]]) > 0.8


def test_a_registration_far_from_the_prediction_is_rejected() -> None:
    """A seed 1.5 m off the true motion: ICP lands on the truth, which the deviation test
    flags (no odometry for that epoch); the chain follows the map, so the next scans agree
    with their seeds again."""
    rng = np.random.default_rng(5)
    world = _world(rng)
    cfg = load_config(None, ["odometry.max_deviation_m=0.5", "odometry.max_deviation_frac=0"])
    odo = ScanOdometry(cfg.odometry)
    t = np.arange(0.0, 3.01, 0.1)
    truth = _truth_poses(t + 6.0)
    out = []
    for k, p in enumerate(truth):
        seed = None if k == 0 else np.linalg.inv(truth[k - 1]) @ p
        if k == 15:
            assert seed is not None
            seed = seed @ pose_matrix(np.eye(3), np.array([1.5, 0.0, 0.0]))
        out.append(odo.step(_scan(world, p, rng), int(t[k] * 1e9), None, seed))
    assert out[15].status == FAR
    rel_true = np.linalg.inv(truth[14]) @ truth[15]
    assert np.linalg.norm(out[15].rel[:3, 3] - rel_true[:3, 3]) < 0.05
    assert all(r.status == OK for r in out[16:])


def test_epoch_chaining_reads_the_scan_chain_at_epoch_times() -> None:
    """10 Hz scan poses (in the LiDAR frame, 2 m above and 0.5 m ahead of the body origin)
    read at 1 Hz epochs offset by 37 ms: the body motion between epochs, exactly."""
    t_scan = np.arange(0.0, 10.01, 0.1)
    btl = body_T_lidar((0.5, 0.0, 2.0), (0.0, 0.0, 0.0))
    body = _truth_poses(t_scan)
    lidar = body @ btl
    from fgnss.lidar.odometry import ScanResult

    scans = [ScanResult(int(t * 1e9), p, np.eye(4), OK, 0.9, 1000, 0.0)
             for t, p in zip(t_scan, lidar, strict=True)]  # fmt: skip
    t_ep = (np.arange(1.0, 9.5, 1.0) + 0.037) * 1e9
    ep = epoch_odometry(t_ep.astype(np.int64), scans, btl, 2.0)
    assert ep[0] is None
    for k in range(1, len(t_ep)):
        e = ep[k]
        assert e is not None and e.status == OK and e.n_scans >= 10
        b0 = interpolate_pose(np.int64(t_scan * 1e9), body, int(t_ep[k - 1]))
        b1 = interpolate_pose(np.int64(t_scan * 1e9), body, int(t_ep[k]))
        assert b0 is not None and b1 is not None
        np.testing.assert_allclose(e.rel, np.linalg.inv(b0) @ b1, atol=1e-4)  # interpolation
    # a scan that failed between two epochs marks that epoch only
    scans[45].status = FAR
    ep = epoch_odometry(t_ep.astype(np.int64), scans, btl, 2.0)
    bad = [k for k, e in enumerate(ep) if e is not None and e.status != OK]
    assert bad == [4]


def test_odometry_on_a_drive_without_lidar_changes_nothing(tmp_path, caplog) -> None:  # type: ignore[no-untyped-def]
    """`graph.lidar_odometry` on a GNSS-only drive: a warning, and the same fixes."""
    from pathlib import Path

    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import open_files

    d = Path(__file__).resolve().parent.parent / "datasets" / "geonet0759"
    runs = []
    for on in ("false", "true"):
        cfg = load_config(None, ["gnss.systems=[G]", "output.report=false",
                                 f"graph.lidar_odometry={on}"])  # fmt: skip
        res = run_solve(
            open_files(d / "07590920.05o", [d / "07590920.05n"]), cfg, ["fgo"], tmp_path / on
        )
        runs.append(res.methods["fgo"].sol.x_ecef_m)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert "no LiDAR" in caplog.text


@pytest.mark.slow
def test_odometry_in_the_graph_on_the_simulated_drive(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The embedded simulated drive with odometry: odometry.csv has a row per epoch with a
    known status, the factors go in, and an odometry the Doppler motion contradicts is kept
    out, so fgo-ne is not made worse by it (the simulator's bus-filled street of perfect planes
    biases point-to-point ICP towards zero motion: see docs/odometry.md)."""
    import csv

    from fgnss.datasets import ensure_dataset
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated

    d = ensure_dataset("hk_drive_dynamic")
    mae = {}
    for on in ("false", "true"):
        cfg = load_config(None, ["output.report=false", f"graph.lidar_odometry={on}"])
        res = run_solve(simulated(d), cfg, ["fgo-ne"], tmp_path / on)
        mae[on] = res.metrics["fgo-ne"]["mae_3d_m"]
    rows = list(csv.DictReader((tmp_path / "true" / "odometry.csv").open()))
    assert len(rows) == res.batch.n_epochs
    known = {"ok", "no_odometry", "poor_fit", "far_from_prediction", "few_points",
             "disagrees_with_doppler"}  # fmt: skip
    assert {r["status"] for r in rows} <= known
    assert rows[0]["status"] == "no_odometry"
    assert mae["true"] <= 1.3 * mae["false"], mae
