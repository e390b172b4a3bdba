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
    read at 1 Hz epochs offset by 37 ms, each epoch's frame bringing the scans up to the one
    just after it (as `iter_frames` pairs them): the body motion between epochs, exactly;
    an epoch 137 ms past the last scan is read on the last motion continued."""
    from fgnss.lidar.odometry import ScanResult
    from fgnss.stages.odometry import CausalOdometry

    t_scan = np.arange(0.0, 10.01, 0.1)
    cfg = load_config(None, ["extrinsics.lidar_xyz_m=[0.5, 0.0, 2.0]"])
    btl = body_T_lidar((0.5, 0.0, 2.0), (0.0, 0.0, 0.0))
    body = _truth_poses(t_scan)
    lidar = body @ btl
    t_ep = ((np.arange(1.0, 9.5, 1.0) + 0.037) * 1e9).astype(np.int64)

    def run(bad: int | None = None, upto_ns: int = 100_000_000) -> list:
        odo, out, j = CausalOdometry(cfg), [], 0
        for t in t_ep:
            while j < len(t_scan) and t_scan[j] * 1e9 <= t + upto_ns:
                status = FAR if j == bad else OK
                rel = np.linalg.inv(lidar[max(j - 1, 0)]) @ lidar[j]
                odo.scans.append(ScanResult(int(t_scan[j] * 1e9), lidar[j], rel, status, 0.9,
                                            1000, 0.0))  # fmt: skip
                j += 1
            out.append(odo.at_epoch(int(t)))
        return out

    ep = run()
    assert ep[0] is None
    t_ns = np.int64(t_scan * 1e9)
    for k in range(1, len(t_ep)):
        e = ep[k]
        assert e is not None and e.status == OK and e.n_scans >= 10
        b0 = interpolate_pose(t_ns, body, int(t_ep[k - 1]))
        b1 = interpolate_pose(t_ns, body, int(t_ep[k]))
        assert b0 is not None and b1 is not None
        np.testing.assert_allclose(e.rel, np.linalg.inv(b0) @ b1, atol=1e-4)  # interpolation
    # a scan that failed between two epochs marks that epoch only
    bad = [k for k, e in enumerate(run(bad=45)) if e is not None and e.status != OK]
    assert bad == [4]
    # the frames end 137 ms before the epochs (within MAX_EXTRAPOLATION_S): extrapolated
    ahead = run(upto_ns=-100_000_000)
    assert all(e is not None and e.status == OK for e in ahead[1:])
    b0, b1 = (interpolate_pose(t_ns, body, int(t_ep[k])) for k in (3, 4))
    assert b0 is not None and b1 is not None and ahead[4] is not None
    # measured 3.1 mm over 7 m where the acceleration stops
    assert np.linalg.norm(ahead[4].rel[:3, 3] - (np.linalg.inv(b0) @ b1)[:3, 3]) < 0.01
    # and 337 ms before: beyond it, no odometry rather than a guess
    assert all(e is None for e in run(upto_ns=-250_000_000))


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
    held point-to-point ICP near zero motion before the ground split: docs/odometry.md)."""
    import csv

    from fgnss.datasets import ensure_dataset
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated

    d = ensure_dataset("hk_drive_dynamic")
    mae = {}
    for on in ("false", "true"):
        cfg = load_config(None, ["output.report=false", f"graph.lidar_odometry={on}"])
        methods = ["fgo-ne", "fixed-lag-ne"] if on == "true" else ["fgo-ne"]
        res = run_solve(simulated(d), cfg, methods, tmp_path / on)
        mae[on] = res.metrics["fgo-ne"]["mae_3d_m"]
    # the fixed-lag window with odometry leaves each stop with the car: its stop links at
    # graph.stop_accel_psd_m2ps3 = 1e-4 (measured RMSE 1.51, MAE 1.20x fgo-ne); at 1e-8 the
    # window's marginal prior sent the fix 13 m off after each stop (RMSE 2.06)
    lag = res.metrics["fixed-lag-ne"]
    assert lag["rmse_3d_m"] <= 1.8 and lag["mae_3d_m"] <= 1.3 * res.metrics["fgo-ne"]["mae_3d_m"]
    rows = list(csv.DictReader((tmp_path / "true" / "odometry.csv").open()))
    assert len(rows) == res.batch.n_epochs
    known = {"ok", "no_odometry", "poor_fit", "far_from_prediction", "few_points",
             "disagrees_with_doppler"}  # fmt: skip
    assert {r["status"] for r in rows} <= known
    assert rows[0]["status"] == "no_odometry"
    assert sum(r["status"] == "ok" for r in rows) >= 0.9 * len(rows)
    # issue 15's target; measured 0.68x. With stops' links at 1e-8 Gauss-Newton stalled
    # after two iterations at 5000x the optimum's cost (the links are linear in a pose chart
    # the odometry's rotations bend), and the stalled fixes gave 0.71x
    assert mae["true"] <= 0.7 * mae["false"], mae


def test_score_odometry_against_known_errors() -> None:
    """A straight 1 m/epoch drive read 1 % long and turning 0.001 rad per epoch too much:
    1 % per epoch, the net error along x, 5.73 deg per 100 m; KITTI's sub-sequence
    error of a chain 1 % long on a straight line is 1 % too (the turn bends it: more)."""
    from fgnss.eval.odometry import score_odometry
    from fgnss.lidar.odometry import OdometryEpoch

    n = 201
    enu = np.c_[np.arange(n, dtype=float), np.zeros(n), np.zeros(n)]
    rpy = np.zeros((n, 3))
    straight = [None] + [OdometryEpoch(pose_matrix(np.eye(3), np.array([1.01, 0, 0])), OK, 1.0, 1)
                         for _ in range(n - 1)]  # fmt: skip
    s = score_odometry(straight, enu, rpy)  # type: ignore[arg-type]
    assert s.epochs_ok == n - 1 and s.distance_m == pytest.approx(200.0)
    assert s.translation_error_pct == pytest.approx(1.0)
    assert s.segment_error_pct == pytest.approx(1.0)
    assert s.net_error_m == pytest.approx([2.0, 0.0, 0.0])
    assert s.yaw_drift_deg_per_100m == pytest.approx(0.0)
    turning = [None] + [OdometryEpoch(pose_matrix(rot_rpy(0, 0, 1e-3), np.array([1.0, 0, 0])),
                                      OK, 1.0, 1) for _ in range(n - 1)]  # fmt: skip
    t = score_odometry(turning, enu, rpy)  # type: ignore[arg-type]
    assert t.translation_error_pct == pytest.approx(0.0)
    assert t.yaw_drift_deg_per_100m == pytest.approx(np.degrees(1e-3) * 100)
    assert t.segment_error_pct > 1.0  # 100 m bent by 0.1 rad: ~5 m off its end
    broken = list(straight)
    broken[100] = OdometryEpoch(np.eye(4), "poor_fit", 0.1, 1)  # two runs of 99 and 100 m
    b = score_odometry(broken, enu, rpy)  # type: ignore[arg-type]
    assert b.epochs_ok == n - 2 and b.segment_error_pct == pytest.approx(1.0)
    assert b.segments < s.segments


def test_a_lost_map_is_restarted() -> None:
    """Scans of a street the map never saw (another street, 8 m to the side and 3 m up,
    with the motion predicted as if nothing changed) fit it poorly; after
    `odometry.restart_after_poor` of them the map starts again from the latest, and the
    registrations that follow are ok again."""
    rng = np.random.default_rng(6)
    world = _world(rng)
    other = world + np.array([0.0, 8.0, 3.0])
    cfg = load_config(None, ["odometry.restart_after_poor=3"])
    odo = ScanOdometry(cfg.odometry)
    t = np.arange(0.0, 2.51, 0.1)
    truth = _truth_poses(t + 6.0)
    n_before = 12
    out = []
    for k, p in enumerate(truth):
        seed = None if k == 0 else np.linalg.inv(truth[k - 1]) @ p
        out.append(odo.step(_scan(world if k < n_before else other, p, rng), int(k * 1e8),
                            None, seed))  # fmt: skip
    statuses = [r.status for r in out]
    assert all(s == OK for s in statuses[1:n_before]), statuses
    assert statuses[n_before : n_before + 3] == ["poor_fit"] * 3, statuses
    assert all(s == OK for s in statuses[n_before + 3 :]), statuses


@pytest.mark.slow
@pytest.mark.parametrize(("preset", "seed"), [("dynamic_drive", 4), ("narrow_canyon", 5)])
def test_ten_hz_simulated_drives_against_truth(tmp_path, preset: str, seed: int) -> None:  # type: ignore[no-untyped-def]
    """The embedded drives' scenarios re-simulated at 10 Hz (25 s, façade relief, a rough
    road, buses in every lane): odometry seeded as `fgnss solve` seeds it, every epoch
    chained from 10 registrations, against the simulator's truth: KITTI's sub-sequence
    error <= 1 %, epoch by epoch <= 2 %, yaw drift <= 0.5 deg per 100 m."""
    from fgnss.eval.odometry import score_simulated_drive
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs
    from fgnss.methods import REFERENCE, epoch_options
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import load_scenario

    sc = load_scenario(preset, 25.0)
    assert sc.lidar.rate_hz == 10.0
    simulate(sc, seed, tmp_path, progress=False)
    cfg = load_config(None, [])
    batch = prepare_epochs(read_obs(tmp_path / "rover.obs"), read_navs([tmp_path / "rover.nav"]),
                           cfg.gnss)  # fmt: skip
    ref = solve_epochs(batch, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    s = score_simulated_drive(tmp_path, batch, ref, cfg)
    assert s.epochs_ok >= 0.85 * s.epochs, s
    assert s.distance_m > 100.0
    assert s.segment_error_pct <= 1.0, s
    assert s.translation_error_pct <= 2.0, s
    assert abs(s.yaw_drift_deg_per_100m) <= 0.5, s


def test_the_odometry_factor_is_looser_along_the_motion() -> None:
    """The relative-pose factor's translation sigma is `sigma_along_m` along the measured
    displacement and `sigma_m` across it (scan registration errs in scale along a street)."""
    import gtsam

    from fgnss.graph.factors import RelativePose, key_pose, odometry_factor

    rel = np.eye(4)
    rel[:3, 3] = [3.0, 4.0, 0.0]  # 5 m, along (0.6, 0.8, 0)
    f = odometry_factor(1, RelativePose(rel, np.radians(0.1), 0.05, 0.10))

    def cost(offset_m: list[float]) -> float:
        v = gtsam.Values()
        v.insert(key_pose(0), gtsam.Pose3())
        v.insert(key_pose(1), gtsam.Pose3(gtsam.Rot3(), rel[:3, 3] + np.asarray(offset_m)))
        return float(f.error(v))

    assert cost([0.06, 0.08, 0.0]) == pytest.approx(0.5 * (0.1 / 0.10) ** 2, rel=1e-6)
    assert cost([-0.08, 0.06, 0.0]) == pytest.approx(0.5 * (0.1 / 0.05) ** 2, rel=1e-6)
    assert cost([0.0, 0.0, 0.1]) == pytest.approx(0.5 * (0.1 / 0.05) ** 2, rel=1e-6)


_HDL32_ELEV_RAD = np.radians(np.linspace(-30.67, 10.67, 32))  # the HDL-32E's 32 rings


def _corridor_scan(pose: np.ndarray, rng: np.random.Generator, half_width_m: float = 15.0):  # type: ignore[no-untyped-def]
    """A scan of an infinite flat corridor (road z = 0, walls y = +-half_width_m) by a beam
    pattern fixed to the sensor (32 rings, 0.4 deg steps; ranges 2-60 m, 2 cm noise): the
    points in the sensor frame and which are road."""
    el, az = np.meshgrid(_HDL32_ELEV_RAD, np.radians(np.arange(0, 360, 0.4)), indexing="ij")
    d_loc = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    d_loc = d_loc.reshape(-1, 3)
    d, o = d_loc @ pose[:3, :3].T, pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_road = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
        t_wall = np.where(d[:, 1] != 0, (np.sign(d[:, 1]) * half_width_m - o[1]) / d[:, 1], np.inf)
    t = np.minimum(t_road, t_wall)
    keep = np.isfinite(t) & (t > 2.0) & (t < 60.0)
    r = t[keep] + rng.normal(0, 0.02, int(keep.sum()))
    return d_loc[keep] * r[:, None], o[2] + d[keep, 2] * r < 0.15


@pytest.mark.parametrize("min_information", [0.0, 0.002])
def test_a_flat_corridor_leaves_the_motion_along_it_to_the_seed(min_information: float) -> None:
    """10 Hz scans of a flat corridor at 8 m/s, seeded 0.1 m off (per axis) as a Doppler
    velocity would: the scans' surfaces face across and up only (the smallest eigenvalue of
    the point-to-plane information, ~3e-4, along the street), and ICP's reading along it is
    the beam pattern's, not the motion (0.20 m mean error per scan against the seed's 0.07:
    the old factor took it at 5 cm + 1 % of the distance). With `odometry.min_plane_information`
    the motion along the street is the seed's and the factor's sigma along it
    `unconstrained_sigma_m`; across and up the registration holds within 0.5 % of the
    distance (measured 1.6 and 1.1 mm per 0.8 m) either way."""
    from fgnss.lidar.odometry import motion_between
    from fgnss.stages.odometry import relative_pose

    rng = np.random.default_rng(3)
    cfg = load_config(None, [f"odometry.min_plane_information={min_information}"])
    t = np.arange(0.0, 3.01, 0.1)
    truth = [pose_matrix(np.eye(3), np.array([8.0 * tk, -1.75 + 0.3 * np.sin(tk / 3), 1.9]))
             for tk in t]  # fmt: skip
    odo = ScanOdometry(cfg.odometry)
    err, seed_err, results = [], [], []
    for k, p in enumerate(truth):
        seed = None
        if k:
            rel = np.linalg.inv(truth[k - 1]) @ p
            seed = rel @ pose_matrix(rot_rpy(0, 0, np.radians(rng.normal(0, 0.1))),
                                     rng.normal(0, 0.1, 3))  # fmt: skip
        pts, road = _corridor_scan(p, rng)
        results.append(odo.step(pts, int(t[k] * 1e9), None, seed, road))
        if k and seed is not None:
            err.append(results[-1].rel[:3, 3] - rel[:3, 3])
            seed_err.append(seed[:3, 3] - rel[:3, 3])
    e, s = np.abs(np.array(err)), np.abs(np.array(seed_err))
    assert all(r.status == OK for r in results[1:])
    info = results[-1].info
    assert info is not None
    evals, evecs = np.linalg.eigh(info)
    assert evals[0] < 1e-3 and abs(evecs[0, 0]) > 0.99  # the unconstrained axis: along x
    assert np.all(e[:, 1:].mean(axis=0) < 0.005 * 0.8)
    ep = motion_between(truth[0] @ np.eye(4), results[-1].pose, results[1:])
    rp = relative_pose(ep, cfg)
    assert rp is not None
    sig = np.sqrt(np.diag(rp.translation_cov_m2()))
    if min_information > 0:
        np.testing.assert_allclose(e[:, 0], s[:, 0], atol=2e-3)  # along: the seed's (~1 mm)
        assert sig[0] > cfg.odometry.unconstrained_sigma_m and sig[1] < 0.1 and sig[2] < 0.1
    else:  # the failure this guards against: worse than the seed, with a tight sigma
        assert e[:, 0].mean() > 2 * s[:, 0].mean()
        assert sig[0] < 0.5


@pytest.mark.slow
def test_odometry_in_a_flat_corridor_does_not_make_fgo_worse(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The degenerate case of issue 36: 25 s of 10 Hz scans in the simulator's flat corridor
    (continuous facades without relief, no poles or parked cars). Before the registration's
    information entered the factor, ICP read the beam pattern along the street (3.2 % short
    of the distance over 90 s) and the factor took it at 5 cm + 1 %: here fgo-ne's RMS
    horizontal 0.33 -> 0.59 m, MAE 3D 0.61 -> 0.78 m (`odometry.min_plane_information=0`,
    `odometry.kernel=none`). Now the motion along the street is the seed's with
    `odometry.unconstrained_sigma_m`: RMS H 0.334 -> 0.336 m, MAE 0.61 -> 0.55 m (over 40 s:
    0.71 -> 0.69 and 2.18 -> 2.12 m), and odometry.csv says which axis was free."""
    import csv

    from fgnss.pipeline import run_solve
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import load_scenario
    from fgnss.sources.drive import simulated

    sc = load_scenario("flat_corridor", 25.0)
    sc = sc.model_copy(update={"lidar": sc.lidar.model_copy(update={"rate_hz": 10.0})})
    simulate(sc, 12, tmp_path / "sim", progress=False)
    got = {}
    for on in ("false", "true"):
        cfg = load_config(None, ["output.report=false", f"graph.lidar_odometry={on}"])
        res = run_solve(simulated(tmp_path / "sim"), cfg, ["fgo-ne"], tmp_path / on)
        got[on] = res.metrics["fgo-ne"]
    for k in ("mae_3d_m", "rmse_h_m"):
        assert got["true"][k] <= 1.02 * got["false"][k], (k, got)
    rows = list(csv.DictReader((tmp_path / "true" / "odometry.csv").open()))
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) >= 0.9 * len(rows)
    assert all(r["free_axes"] == "1" and float(r["sigma_x_m"]) >= 10.0 for r in ok)
    assert all(float(r["sigma_y_m"]) < 0.1 and float(r["sigma_z_m"]) < 0.1 for r in ok)


def test_the_seed_velocity_uses_the_last_two_epochs_only() -> None:
    """Linear between the last epoch and the current one, held past the current one (a scan
    just after the epoch: no later epoch is known online), the one known where the other has
    no velocity, none farther than 1.5 s from both."""
    from fgnss.stages.odometry import seed_velocity

    v0, v1 = np.array([1.0, 0.0, 0.0]), np.array([3.0, 2.0, 0.0])
    prev, cur = (0, v0), (1_000_000_000, v1)
    np.testing.assert_allclose(seed_velocity(250_000_000, prev, cur), [1.5, 0.5, 0.0])  # type: ignore[arg-type]
    np.testing.assert_allclose(seed_velocity(1_040_000_000, prev, cur), v1)  # type: ignore[arg-type]
    np.testing.assert_allclose(seed_velocity(500_000_000, (0, None), cur), v1)  # type: ignore[arg-type]
    assert seed_velocity(3_000_000_000, prev, cur) is None
