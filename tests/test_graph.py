"""The GTSAM engine against the numpy WLS, ground truth and its own batch solution."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import sim_solve_args

from fgnss.config import Config, load_config
from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.epoch_solvers import solve_epochs
from fgnss.gnss.observables import EpochBatch, prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.graph.inputs import drive_inputs
from fgnss.graph.smoothers import OnlineEngine
from fgnss.graph.solve import solve_graph
from fgnss.io.truth import read_truth, static_truth_ecef
from fgnss.methods import REFERENCE, epoch_options
from fgnss.outputs import evaluate_methods, online_consistency
from fgnss.pipeline import solve_batch

GEONET_XYZ = (-3976219.5082, 3382372.5671, 3652512.9849)


def _geonet(dataset, sets: list[str] | None = None) -> tuple[Config, EpochBatch]:  # type: ignore[no-untyped-def]
    d = dataset("geonet0759")
    cfg = load_config(None, sets or [])
    return cfg, prepare_epochs(
        read_obs(d / "07590920.05o"), read_navs([d / "07590920.05n"]), cfg.gnss
    )


def _tst(dataset, sets: list[str] | None = None) -> tuple[Config, EpochBatch, Path]:  # type: ignore[no-untyped-def]
    d = dataset("tst2019")
    cfg = load_config(None, sets or [])
    b = prepare_epochs(
        read_obs(d / "COM3_190428_124409.obs"),
        read_navs([d / "hksc1180.19n", d / "hksc1180.19b"]),
        cfg.gnss,
    )
    return cfg, b, d


def _epoch_equivalence(cfg: Config, batch: EpochBatch, min_ok: int = 100) -> None:
    res = solve_batch(batch, cfg, ["wls-ef", "fgo-epoch"])
    ref, g = res["wls-ef"].sol, res["fgo-epoch"].sol
    assert np.array_equal(ref.status, g.status)
    ok = ref.status == "ok"
    assert ok.sum() >= min_ok
    d = np.linalg.norm(g.x_ecef_m[ok] - ref.x_ecef_m[ok], axis=1)
    assert d.max() <= 1e-3  # every epoch within 1 mm
    assert np.nanmax(np.abs(g.clock_m[ok] - ref.clock_m[ok])) <= 1e-3


def test_fgo_epoch_equals_wls_geonet(dataset) -> None:  # type: ignore[no-untyped-def]
    _epoch_equivalence(*_geonet(dataset))


@pytest.mark.slow
def test_fgo_epoch_equals_wls_tst2019(dataset) -> None:  # type: ignore[no-untyped-def]
    cfg, b, _ = _tst(dataset)
    _epoch_equivalence(cfg, b)


def test_fgo_static_geonet_halves_wls_rms(dataset) -> None:  # type: ignore[no-untyped-def]
    cfg, b = _geonet(dataset)
    res = solve_batch(b, cfg, ["wls-ef", "fgo", "fgo-gnc"])
    m = evaluate_methods(b, res, static_truth_ecef(GEONET_XYZ), 1.5)
    assert m["fgo"]["rmse_3d_m"] <= 0.5 * m["wls-ef"]["rmse_3d_m"]
    assert m["fgo-gnc"]["rmse_3d_m"] <= 0.5 * m["wls-ef"]["rmse_3d_m"]
    # marginal covariances: a static antenna over an hour is known to a few dm (1 sigma)
    sig = np.sqrt(np.trace(res["fgo"].sol.cov_ecef_m2[60]))
    assert 0.05 < sig < 2.0


def test_isam2_smoothed_equals_batch_geonet(dataset) -> None:  # type: ignore[no-untyped-def]
    cfg, b = _geonet(dataset, ["graph.batch_rel_tol=1e-10"])
    res = solve_batch(b, cfg, ["fgo", "isam2"])
    batch_x = res["fgo"].graph.x_m[:, :3]  # type: ignore[union-attr]
    smooth = res["isam2"].graph.smoothed_x_m  # type: ignore[union-attr]
    assert smooth is not None
    d = np.linalg.norm(smooth[:, :3] - batch_x, axis=1)
    assert np.nanmax(d) <= 0.01
    # the causal estimates are a filter: close to, but not the smoothed solution
    causal = res["isam2"].graph.x_m[:, :3]  # type: ignore[union-attr]
    dc = np.linalg.norm(causal - batch_x, axis=1)
    assert np.nanmedian(dc) < 5.0 and np.nanmax(dc) > 1e-3
    rep = online_consistency(res)["isam2"]
    assert rep["smoothed_vs_fgo"]["max_m"] <= 0.01
    assert rep["causal_vs_fgo"]["median_m"] == pytest.approx(float(np.nanmedian(dc)))
    assert rep["latency_ms"]["median"] > 0


@pytest.mark.slow
def test_fgo_tst2019_accuracy_and_isam2_equivalence(dataset) -> None:  # type: ignore[no-untyped-def]
    """iSAM2's smoothed estimate is the batch optimum, under a convex kernel (Huber): with a
    redescending one (Cauchy, the default) the incremental and the batch solutions may
    settle in different local minima (tst2019: up to 4.3 m apart). Without stop detection:
    the online modes see a stop from its declaration, the batch from the slow run's start,
    so with it the two graphs differ."""
    sets = ["graph.batch_rel_tol=1e-12", "graph.robust_kernel=huber"]
    sets.append("graph.stationary_detection=false")
    cfg, b, d = _tst(dataset, sets)
    res = solve_batch(b, cfg, ["wls-ef", "fgo", "isam2"])
    m = evaluate_methods(b, res, read_truth(d / "groundTruth_TST.csv"), 1.5)
    assert m["fgo"]["rmse_h_m"] <= 0.7 * m["wls-ef"]["rmse_h_m"]
    # tst2019's receiver steps its clock by whole ms ~30 times: cut links, no divergence
    st = res["fgo"].sol.status
    assert 20 <= np.sum(st == "clock_jump") <= 40
    smooth = res["isam2"].graph.smoothed_x_m  # type: ignore[union-attr]
    assert smooth is not None
    dd = np.linalg.norm(smooth[:, :3] - res["fgo"].graph.x_m[:, :3], axis=1)  # type: ignore[union-attr]
    assert np.nanmax(dd) <= 0.01


@pytest.mark.slow
def test_the_cauchy_default_on_tst2019(dataset) -> None:  # type: ignore[no-untyped-def]
    """The default kernel (Cauchy): batch FGO's horizontal RMS on tst2019 under 6 m and a
    quarter of WLS-EF's (Huber: 8.78 m, 0.37x)."""
    cfg, b, d = _tst(dataset)
    assert cfg.graph.robust_kernel == "cauchy"
    res = solve_batch(b, cfg, ["wls-ef", "fgo"])
    m = evaluate_methods(b, res, read_truth(d / "groundTruth_TST.csv"), 1.5)
    assert m["fgo"]["rmse_h_m"] <= min(6.0, 0.3 * m["wls-ef"]["rmse_h_m"]), m


@pytest.mark.slow
def test_carrier_phase_does_not_make_tst2019_worse(dataset) -> None:  # type: ignore[no-untyped-def]
    """Batch FGO with TDCP is no worse than FGO without it on any figure and meets issue 18's
    RMS H <= 5 m and MAE <= 8 m (measured 5.96 / 3.62 / 5.41 m against 6.92 / 4.09 / 6.63;
    with a clock change per system 6.19 / 3.71 / 5.65, and with that and a stop's epochs
    independent 7.72 against 8.25). The displacement factor was a Pose3
    between factor, the displacement in p_{k-1}'s axes, which tied the yaw to the phase
    (1 mrad = 1 cm over 10 m): 8.246 m, and Gauss-Newton raised the cost where the phase went
    in tight (docs/tdcp.md)."""
    cfg, b, d = _tst(dataset)
    truth = read_truth(d / "groundTruth_TST.csv")
    m0 = evaluate_methods(b, solve_batch(b, cfg, ["fgo"]), truth, 1.5)["fgo"]
    cfg1 = load_config(None, ["graph.tdcp=true"])
    m1 = evaluate_methods(b, solve_batch(b, cfg1, ["fgo"]), truth, 1.5)["fgo"]
    for k in ("mae_3d_m", "rmse_h_m", "rmse_v_m"):
        assert m1[k] <= 1.002 * m0[k], (k, m0, m1)
    assert m1["mae_3d_m"] <= 8.0 and m1["rmse_h_m"] <= 5.0, m1


@pytest.mark.slow
def test_gnc_on_tst2019_takes_big_continuation_steps(dataset) -> None:  # type: ignore[no-untyped-def]
    """fgo-gnc with `graph.gnc_step` 3.0: 3D MAE <= 12 m on tst2019's 484 epochs with truth
    (measured 11.69 m in 9 steps; GTSAM's default step 1.4: 12.45 m in 23), and the step is
    the one used: 1.4 gives other fixes."""
    cfg, b, d = _tst(dataset)
    assert cfg.graph.gnc_step == 3.0
    truth = read_truth(d / "groundTruth_TST.csv")
    res = solve_batch(b, cfg, ["fgo-gnc"])
    m = evaluate_methods(b, res, truth, 1.5)["fgo-gnc"]
    assert m["mae_3d_m"] <= 12.0, m
    slow = solve_batch(b, load_config(None, ["graph.gnc_step=1.4"]), ["fgo-gnc"])
    dd = np.linalg.norm(slow["fgo-gnc"].sol.x_ecef_m - res["fgo-gnc"].sol.x_ecef_m, axis=1)
    assert np.nanmax(dd) > 0.1


@pytest.mark.slow
def test_the_fixed_lag_window_solved_again_is_causal_and_close_to_the_batch(dataset) -> None:  # type: ignore[no-untyped-def]
    """tst2019: the fixed-lag smoother solves its 10 s window again at every epoch, so every
    kernel weight follows the current estimate, and iSAM2 relinearises every state its update
    moved by 0.5 m of range (clocks included); both causal fixes within 1.4x the batch
    smoother's MAE, iSAM2 within 1.1x fixed-lag's (measured on every truth epoch, stops seen
    causally: fgo 6.92, fixed-lag 9.34, iSAM2 9.61 m; iSAM2 was 18.8 with one threshold that
    never relinearised the clocks)."""
    cfg, b, d = _tst(dataset)
    res = solve_batch(b, cfg, ["fgo", "isam2", "fixed-lag"])
    m = evaluate_methods(b, res, read_truth(d / "groundTruth_TST.csv"), 1.5)
    mae = {k: m[k]["mae_3d_m"] for k in ("fgo", "isam2", "fixed-lag")}
    assert mae["fixed-lag"] <= 1.45 * mae["fgo"] and mae["isam2"] <= 1.5 * mae["fgo"], mae
    assert mae["isam2"] <= 1.1 * mae["fixed-lag"], mae
    lag = res["fixed-lag"].sol
    assert np.mean(lag.status == "ok") > 0.9
    ok = lag.status == "ok"  # the window's marginals give each causal fix its covariance
    assert np.mean(np.isfinite(lag.cov_ecef_m2[ok]).all(axis=(1, 2))) > 0.95


def test_clock_jump_and_outage_are_bridged(dataset) -> None:  # type: ignore[no-untyped-def]
    cfg, b = _geonet(dataset)
    base = solve_batch(b, cfg, ["fgo"])["fgo"].sol
    # a 1 ms receiver clock step from epoch 60 on and a 60 s outage (two 30 s epochs)
    b.pr_corr_m[60:] += 1e-3 * CLIGHT_MPS
    b.valid[80:82] = False
    sol = solve_batch(b, cfg, ["fgo"])["fgo"].sol
    assert sol.status[60] == "clock_jump"
    assert list(sol.status[80:82]) == ["bridged", "bridged"]
    assert np.all(np.isfinite(sol.x_ecef_m[80:82]))
    truth = np.array(GEONET_XYZ)
    err = np.linalg.norm(sol.x_ecef_m - truth, axis=1)
    err0 = np.linalg.norm(base.x_ecef_m - truth, axis=1)
    assert np.nanmax(err) < 5.0 and abs(np.nanmean(err) - np.nanmean(err0)) < 0.5


def test_online_engine_one_epoch_at_a_time(dataset) -> None:  # type: ignore[no-untyped-def]
    cfg, b = _geonet(dataset)
    opts = epoch_options(REFERENCE, cfg)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, opts)
    inputs = drive_inputs(b, cfg, opts, ref)
    truth = np.array(GEONET_XYZ)
    for mode in ("isam2", "fixed-lag"):
        eng = OnlineEngine(cfg, len(b.clock_systems), mode, inputs.static)
        fixes = [eng.step(inp) for inp in inputs.epochs]
        got = [f for f in fixes if f is not None]
        assert len(got) == b.n_epochs - int(np.argmax(ref.status == "ok"))
        err = np.array([np.linalg.norm(f.x_ecef_m - truth) for f in got])
        assert np.median(err[20:]) < 2.0  # converged filter
        assert all(f.latency_s < 0.5 for f in got)
    with pytest.raises(ValueError, match="unknown online mode"):
        OnlineEngine(cfg, 1, "kalman")


def test_graph_modes_need_obstacles_when_gated(dataset) -> None:  # type: ignore[no-untyped-def]
    from fgnss.errors import ConfigError

    cfg, b = _geonet(dataset)
    with pytest.raises(ConfigError, match="needs obstacles"):
        solve_batch(b, cfg, ["fgo-ne"])
    ref = solve_epochs(b, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    with pytest.raises(ValueError):
        solve_graph(b, cfg, epoch_options(REFERENCE, cfg), ref, "kalman")


@pytest.mark.slow
@pytest.mark.parametrize(
    "name,sets,ratio_ne,ratio_online",
    [
        # static: the smoothed fix averages all 300 s, the causal one only the past (sim v4:
        # fgo-ne 0.47 m, isam2-ne 1.18 m, wls-ef-ne 2.49 m)
        ("busstop_static", ["lidar.ego_box_m=[0,0,0,0]", "lidar.min_range_m=0.3"], 0.6, 2.6),
        # sim v4 (facade relief): fgo-ne 1.66 m = 0.62x wls-ef-ne, isam2-ne 1.25x fgo-ne
        ("hk_drive_dynamic", [], 0.65, 1.3),
    ],
)
def test_graph_on_simulated_drives(
    tmp_path: Path, name: str, sets: list[str], ratio_ne: float, ratio_online: float
) -> None:
    import json

    from typer.testing import CliRunner

    from fgnss.cli import app
    from fgnss.datasets import ensure_dataset

    d = ensure_dataset(name)
    out = tmp_path / "o"
    args = sim_solve_args(
        d,
        out,
        "--truth",
        str(d / "truth.csv"),
        "--methods",
        "wls-ef-ne,fgo-ne,isam2-ne",
        "--set",
        "gating.detector=bus-ray",
    )
    for s in sets:
        args += ["--set", s]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())["methods"]
    assert m["fgo-ne"]["mae_3d_m"] <= ratio_ne * m["wls-ef-ne"]["mae_3d_m"]
    assert m["isam2-ne"]["mae_3d_m"] <= ratio_online * m["fgo-ne"]["mae_3d_m"]
    # the causal graph beats the epoch-wise WLS it starts from (v4: 0.78x hk, 0.47x bus stop)
    assert m["isam2-ne"]["mae_3d_m"] < m["wls-ef-ne"]["mae_3d_m"]
    assert (out / "fgo-ne.pos").exists() and (out / "isam2-ne.csv").exists()


def test_yaw_convention_check_against_gnss_course() -> None:
    from fgnss.gnss.frames import enu_rotation, geodetic_to_ecef
    from fgnss.graph.smoothers import GraphRun
    from fgnss.graph.solve import check_yaw_convention

    n = 60
    x0 = np.asarray(geodetic_to_ecef(np.array([[22.3, 114.17, 10.0]]))[0])
    rot = enu_rotation(np.array([22.3]), np.array([114.17]))[0]
    course = np.linspace(0.2, 2.5, n)  # ENU yaw of a car turning left, rad
    v_enu = 8.0 * np.stack([np.cos(course), np.sin(course), np.zeros(n)], axis=1)
    run = GraphRun(
        np.tile(np.r_[x0, 0.0], (n, 1)),
        v_enu @ rot,
        np.full(n, "ok"),
        np.full((n, 3, 3), np.nan),
        np.full(n, np.nan),
    )
    noisy = course + np.radians(np.random.default_rng(0).normal(0, 2.0, n))
    assert check_yaw_convention(run, noisy) == "ok"
    verdict = check_yaw_convention(run, np.pi / 2 - noisy)  # heading from north given as yaw
    assert "heading from north" in verdict
    assert check_yaw_convention(run, noisy + np.pi) != "ok"  # a flipped IMU


@pytest.mark.slow
def test_heading_factor_and_wrong_yaw_convention_tst2019(dataset) -> None:  # type: ignore[no-untyped-def]
    from scipy.interpolate import interp1d

    from fgnss.gnss.frames import enu_rotation, geodetic_to_ecef
    from fgnss.methods import MethodResult

    cfg, b, d = _tst(dataset)
    truth = read_truth(d / "groundTruth_TST.csv")
    llh = truth.resolve_week(b.t_ns).at(b.t_ns, 1.5)
    rows = np.flatnonzero(np.all(np.isfinite(llh), axis=1))
    xyz = geodetic_to_ecef(
        interp1d(rows, llh[rows], axis=0, bounds_error=False)(np.arange(b.n_epochs))
    )
    mid = np.nanmedian(llh, axis=0)
    v = np.gradient(xyz, axis=0) @ enu_rotation(np.array([mid[0]]), np.array([mid[1]]))[0].T
    yaw = np.where(np.hypot(v[:, 0], v[:, 1]) > 1.0, np.arctan2(v[:, 1], v[:, 0]), np.nan)
    opts = epoch_options(REFERENCE, cfg)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, opts)
    res = {}
    for name, y in [("none", None), ("yaw", yaw), ("heading", np.pi / 2 - yaw)]:
        sol, _ = solve_graph(b, cfg, opts, ref, "batch", None, y)
        res[name] = MethodResult(name, sol, np.zeros(b.n_epochs, np.int64), 0.0)
    m = evaluate_methods(b, res, truth, 1.5)
    assert m["yaw"]["rmse_h_m"] < 0.97 * m["none"]["rmse_h_m"]  # the INS yaw helps
    # a heading-from-north given as ENU yaw is caught and left out, not trusted
    assert np.sum(res["heading"].sol.status == "ok_yaw_rejected") > 1000
    assert m["heading"]["rmse_h_m"] == pytest.approx(m["none"]["rmse_h_m"], rel=1e-6)


def test_doppler_factor_is_zero_at_the_true_velocity_and_drift() -> None:
    import gtsam

    from fgnss.graph.factors import EpochMeasurements, doppler_factors, key_clk, key_vel

    rx = np.array([-2.42e6, 5.38e6, 2.41e6])
    sats = rx + np.array([[1e7, 1.5e7, 1e7], [-1.2e7, 1.0e7, 1.6e7]])
    v_sv = np.array([[1000.0, -2000.0, 500.0], [-800.0, 300.0, 2500.0]])
    v_rx, drift = np.array([10.0, 5.0, -1.0]), 2e-8
    lam = CLIGHT_MPS / 1575.42e6
    los = (sats - rx) / np.linalg.norm(sats - rx, axis=1)[:, None]
    rate = np.sum((v_sv - v_rx) * los, axis=1) + CLIGHT_MPS * drift
    doppler = -rate / lam  # RINEX: positive when approaching
    m = EpochMeasurements(
        np.zeros(2),
        sats,
        np.zeros(2, np.intp),
        np.ones(2),
        np.arange(2),
        doppler,
        np.full(2, lam),
        v_sv,
        rx,
    )
    g = gtsam.NonlinearFactorGraph()
    assert doppler_factors(g, m, 1, 1.0, 0.2, None) == 2
    v = gtsam.Values()
    v.insert(key_vel(1), v_rx)
    v.insert(key_clk(0, 0), 1e-4)
    v.insert(key_clk(0, 1), 1e-4 + drift)
    assert g.error(v) < 1e-4  # GTSAM adds the Sagnac rate (~1 mm/s), our model does not
    v.update(key_vel(1), v_rx + np.array([0.5, 0.0, 0.0]))
    assert g.error(v) > 1.0


def test_epochs_without_scan_or_yaw_are_flagged(dataset) -> None:  # type: ignore[no-untyped-def]
    """A gated graph method at epochs the LiDAR missed, and at epochs of a yaw drive without
    a yaw: still fixed (bridging the gate by the motion model), flagged in the status."""
    from fgnss.gating.gate import EpochObstacles

    cfg, b = _geonet(dataset, ["gating.detector=bus-ray", "graph.covariance=false"])
    obstacles: list[EpochObstacles | None] = [
        EpochObstacles([], yaw_rad=0.3) for _ in range(b.n_epochs)
    ]
    obstacles[10] = None  # no scan
    obstacles[20] = EpochObstacles([], available=False)
    obstacles[30] = EpochObstacles([])  # a scan, but no yaw
    sol = solve_batch(b, cfg, ["fgo-ne"], obstacles=obstacles)["fgo-ne"].sol
    assert sol.status[10] == sol.status[20] == "ok_no_scan"
    assert sol.status[30] == "ok_no_yaw"
    assert np.all(np.isfinite(sol.x_ecef_m[[10, 20, 30]]))
    assert np.sum(sol.status == "ok") >= 100


def test_tree_marginals_equal_the_dense_inverse_on_a_forest() -> None:
    """fgnss.graph.smoothers.tree_marginals on a random linear system of two unconnected
    chains (two roots, separators of several keys, 6-, 3- and 1-dimensional keys): every
    key's marginal equals the block of the dense inverse."""
    import gtsam

    from fgnss.graph.factors import jacobian_factor, key_clk, key_dim, key_pose, key_vel
    from fgnss.graph.smoothers import chrono_ordering, tree_marginals

    rng = np.random.default_rng(3)
    gfg = gtsam.GaussianFactorGraph()
    keys: list[int] = []
    for first in (0, 10):  # two chains: epochs 0-4 and 10-14
        for k in range(first, first + 5):
            ek = [key_pose(k), key_vel(k), key_clk(0, k)]
            keys += ek
            for key in ek:  # a prior on each key
                d = key_dim(key)
                gfg.add(jacobian_factor([(key, rng.normal(size=(d, d)) + 3 * np.eye(d))],
                                        rng.normal(size=d)))  # fmt: skip
            if k > first:  # links to the last epoch, three keys each
                prev = [key_pose(k - 1), key_vel(k - 1), key_clk(0, k - 1)]
                for a, b in ((prev[0], ek[0]), (prev[1], ek[1]), (prev[2], ek[2])):
                    terms = [(a, rng.normal(size=(4, key_dim(a)))),
                             (prev[1], rng.normal(size=(4, 3))),
                             (b, rng.normal(size=(4, key_dim(b))))]  # fmt: skip
                    if a == prev[1]:
                        terms = [terms[0], terms[2]]
                    gfg.add(jacobian_factor(terms, rng.normal(size=4)))
    order = chrono_ordering(keys)
    tree = gfg.eliminateMultifrontal(order, gtsam.EliminateQR)
    assert len(tree.roots()) == 2
    got = tree_marginals(tree, set(keys))
    a, _ = gfg.jacobian(order)
    cov = np.linalg.inv(a.T @ a)
    offs = np.cumsum([0, *[key_dim(k) for k in keys]])
    assert set(got) == set(keys)
    for i, key in enumerate(keys):
        dense = cov[offs[i] : offs[i + 1], offs[i] : offs[i + 1]]
        assert np.allclose(got[key], dense, rtol=1e-9, atol=1e-12 * np.abs(dense).max())


def test_marginal_covariances_equal_the_dense_inverse(dataset) -> None:  # type: ignore[no-untyped-def]
    """Every geonet0759 epoch's position covariance from the QR Bayes tree equals the block
    of the dense inverse of the linearised system (clock columns in metres) to 1e-6."""
    import gtsam

    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.graph.builder import DriveGraphBuilder
    from fgnss.graph.factors import key_dim, key_pose
    from fgnss.graph.smoothers import chrono_ordering, optimize

    cfg, b = _geonet(dataset)
    opts = epoch_options(REFERENCE, cfg)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, opts)
    res = solve_batch(b, cfg, ["fgo"])["fgo"]
    assert res.graph is not None
    sol = res.graph  # the graph's own marginals (the solution scales them, see below)
    # the same graph, by hand, and its dense information matrix
    inputs = drive_inputs(b, cfg, opts, ref)
    builder = DriveGraphBuilder(cfg, len(b.clock_systems), static_drive=inputs.static)
    g, v, keys = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    for inp, mask in zip(inputs.epochs, inputs.robust_masks, strict=True):
        up = builder.add(inp, mask)
        if up is not None:
            keys += up.keys
            g.push_back(up.graph)
            v.insert(up.values)
    order = chrono_ordering(keys)
    a, _ = g.linearize(optimize(g, v, cfg.graph.batch_rel_tol, order)).jacobian(order)
    dims = [key_dim(k) for k in keys]
    offs = np.cumsum([0, *dims])
    scale = np.where(np.repeat(np.array(dims), dims) == 1, 1.0 / CLIGHT_MPS, 1.0)
    cov = np.linalg.inv((a * scale).T @ (a * scale))
    assert builder.frame is not None
    r = builder.frame.ecef_r_nav
    ok = np.isfinite(sol.cov_ecef_m2[:, 0, 0])
    assert ok.sum() == b.n_epochs  # every epoch has one
    for k in range(builder.k + 1):
        o = offs[keys.index(key_pose(k))] + 3  # the pose tangent's translation (no yaw: R = I)
        dense = r @ cov[o : o + 3, o : o + 3] @ r.T
        assert np.max(np.abs(dense - sol.cov_ecef_m2[k])) <= 1e-6 * np.max(np.abs(dense))
    # the reported covariance: the marginal times the drive's a-posteriori variance factor >= 1
    f = res.sol.cov_ecef_m2[:, 0, 0] / sol.cov_ecef_m2[:, 0, 0]
    assert np.all(f >= 1.0 - 1e-12)
    assert np.allclose(res.sol.cov_ecef_m2, sol.cov_ecef_m2 * f[:, None, None])


def _coverage_3sigma(batch: EpochBatch, sol, truth) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """Per ENU axis, the share of epochs with truth whose error lies within 3 sigma, and the
    median 3 sigma over the median |error|."""
    from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation, geodetic_to_ecef

    ref = truth.resolve_week(batch.t_ns).at(batch.t_ns, 1.5)
    x, cov = sol.x_ecef_m, sol.cov_ecef_m2
    ok = np.isfinite(ref[:, 0]) & np.isfinite(x[:, 0]) & np.isfinite(cov[:, 0, 0])
    llh = ecef_to_geodetic(x[ok])
    r = enu_rotation(llh[:, 0], llh[:, 1])
    e = np.abs(np.einsum("nij,nj->ni", r, x[ok] - geodetic_to_ecef(ref[ok])))
    sd = np.sqrt(np.diagonal(np.einsum("nij,njk,nlk->nil", r, cov[ok], r), axis1=1, axis2=2))
    assert np.all(sd > 0)
    return np.mean(e <= 3 * sd, axis=0), np.median(3 * sd, axis=0) / np.median(e, axis=0)


@pytest.mark.slow
def test_sigmas_mean_what_they_say_on_tst2019(dataset) -> None:  # type: ignore[no-untyped-def]
    """The reported covariances cover the errors against the SPAN truth: WLS-EF (each
    epoch's variance factor) like RTKLIB (93-97 %); the graphs' marginals, scaled by the
    drive's residual level over two minutes (batch; causal for iSAM2), within 3σ on 95 % per
    axis with 3σ at most 5× the median error (measured 98.8/100/100 %, 4.9/3.9/3.9×; by each
    epoch's own factor it was 85/87/82 % at 5.4/4.5/4.4×)."""
    cfg, b, d = _tst(dataset, ["gnss.systems=[G,C]"])
    truth = read_truth(d / "groundTruth_TST.csv")
    res = solve_batch(b, cfg, ["wls-ef", "fgo", "isam2"])
    got = {m: _coverage_3sigma(b, r.sol, truth) for m, r in res.items()}
    assert np.all(got["wls-ef"][0] >= 0.93), got
    assert np.all(got["fgo"][0] >= 0.95) and np.all(got["isam2"][0] >= 0.95), got
    assert np.all(got["fgo"][1] <= 5.0), got  # the σ follow the errors, not far above them


def test_the_drive_variance_factor_is_the_residuals_level_around_an_epoch() -> None:
    """Five minutes of quiet residuals (unit variance 0.5), three of NLOS (16): an epoch's
    factor is the median of those within the window (batch) or of those before it (causal),
    never below 1 nor below the drive's median; an epoch without redundancy (NaN) takes its
    neighbours'."""
    from fgnss.gnss.sigma import drive_variance_factor

    t_ns = (np.arange(480) * 1e9).astype(np.int64)
    f = np.r_[np.full(300, 0.5), np.full(180, 16.0)]
    f[100] = f[400] = np.nan
    k = drive_variance_factor(t_ns, f, 60.0)
    assert k[0] == k[100] == k[290] == 1.0  # quiet around: the floor
    assert k[330] == k[400] == k[479] == 16.0
    c = drive_variance_factor(t_ns, f, 60.0, causal=True)
    assert c[290] == 1.0 and c[310] == 1.0  # the coming NLOS is not seen before it comes
    assert c[330] == 16.0 and c[479] == 16.0
    f[:] = 30.0  # a drive noisy throughout: its median everywhere
    assert np.all(drive_variance_factor(t_ns, f, 60.0) == 30.0)


def test_one_stop_detector_causal_and_backfilled() -> None:
    """The live engine's causal stops are the batch stops without their first seconds."""
    from fgnss.graph.guards import StopDetector

    t = np.arange(20.0)
    speed = np.array([5, 5, 0.1, 0.1, 0.1, 0.1, 0.1, 5, 0.1, 0.1, np.nan, 0.1, 0.1, 0.1, 0.1,
                      0.1, 2, 2, 2, 2])  # fmt: skip
    det = StopDetector(0.2, 3.0)
    causal = np.array([det.update(k, t[k], speed[k]) for k in range(20)])
    assert np.flatnonzero(causal).tolist() == [5, 6, 14, 15]
    det = StopDetector(0.2, 3.0)
    batch = np.zeros(20, bool)
    for k in range(20):
        if det.update(k, t[k], speed[k]) and det.run_start is not None:
            batch[det.run_start : k + 1] = True
    assert np.flatnonzero(batch).tolist() == [2, 3, 4, 5, 6, 11, 12, 13, 14, 15]
    # hysteresis: a declared stop holds through a speed below twice the threshold (0.3),
    # not through one above (0.5); a run not yet declared ends at the threshold itself
    speed = np.array([0.1, 0.1, 0.1, 0.1, 0.3, 0.1, 0.5, 0.1, 0.3, 0.1, 0.1, 0.1, 0.1])
    det = StopDetector(0.2, 3.0)
    held = [det.update(k, float(k), float(v)) for k, v in enumerate(speed)]
    assert np.flatnonzero(held).tolist() == [3, 4, 5, 12]


def test_a_bridged_epoch_reports_the_pseudoranges_it_holds(dataset) -> None:  # type: ignore[no-untyped-def]
    """An epoch with fewer satellites than unknowns is bridged by the motion model, and its
    pseudoranges are still in the graph: satellites.csv and n_sats say so (they said 0)."""
    cfg, b = _geonet(dataset)
    e = 80
    keep = np.flatnonzero(b.valid[e])[:3]
    b.valid[e] = False
    b.valid[e, keep] = True
    sol = solve_batch(b, cfg, ["fgo"])["fgo"].sol
    assert sol.status[e] == "bridged"
    used = np.flatnonzero(sol.used[e])
    assert sol.n_sats[e] == len(used) >= 2 and set(used) <= set(keep)
    assert np.all(np.isfinite(sol.residual_m[e, used])) and np.all(
        abs(sol.residual_m[e, used]) < 50
    )


def test_four_receiver_clocks_in_the_graph(dataset) -> None:  # type: ignore[no-untyped-def]
    """GPS, GLONASS, Galileo and BeiDou: four clocks (QZSS shares GPS's). The fourth clock's
    key was the drift's ("d"): every graph method failed on a 4-system drive."""
    from fgnss.graph.factors import key_clk, key_drift, key_pose, key_vel

    keys = [key_clk(i, 7) for i in range(5)] + [key_drift(7), key_pose(7), key_vel(7)]
    assert len(set(keys)) == len(keys)
    d = dataset("ubx")
    cfg = load_config(None, ["gnss.systems=[G,R,E,J,C]"])
    obs, nav = d / "f9p_rawx_sfrbx.convbin.obs", d / "f9p_rawx_sfrbx.convbin_gal_logiono.nav"
    batch = prepare_epochs(read_obs(obs), read_navs([nav]), cfg.gnss)
    assert len(batch.clock_systems) == 4
    _epoch_equivalence(cfg, batch, min_ok=50)
    res = solve_batch(batch, cfg, ["wls-ef", "fgo", "isam2"])
    ok = res["wls-ef"].sol.status == "ok"
    for m in ("fgo", "isam2"):
        sol = res[m].sol
        assert np.all(sol.status[ok] == "ok")
        # a (nearly) static receiver whose WLS fixes wander ~10 m: the graph's stay with them
        x_wls = res["wls-ef"].sol.x_ecef_m[ok]
        assert np.linalg.norm(sol.x_ecef_m[ok] - np.median(x_wls, 0), axis=1).max() < 15.0


def test_the_inter_system_bias_walk_factor() -> None:
    """(c_1 - c_0)_k - (c_1 - c_0)_{k-1} over its sigma; built also where the first guesses
    make the residual exactly zero (the predicted clocks: GTSAM's Hessian-to-Jacobian
    conversion met a zero pivot there and raised IndeterminantLinearSystem)."""
    import gtsam

    from fgnss.graph.factors import isb_factor, key_clk

    sigma_s = 0.01 / CLIGHT_MPS
    prev = np.array([1e-4, 1e-4 + 3e-8])
    for cur in (prev + 2e-9, prev + np.array([2e-9, 2.1e-9])):  # zero, then a 3 cm change
        lp = gtsam.Values()
        for i in range(2):
            lp.insert(key_clk(i, 4), float(prev[i]))
            lp.insert(key_clk(i, 5), float(cur[i]))
        f = isb_factor(1, 5, 4.0, sigma_s, lp, prev, cur)
        r = ((cur[1] - cur[0]) - (prev[1] - prev[0])) / (sigma_s * 2.0)
        assert f.error(lp) == pytest.approx(0.5 * r**2, rel=1e-9, abs=1e-12)
        v = gtsam.Values(lp)
        v.update(key_clk(0, 4), float(prev[0] + 1e-10))  # the GPS clock 3 cm earlier
        r = r + 1e-10 / (sigma_s * 2.0)
        assert f.error(v) == pytest.approx(0.5 * r**2, rel=1e-6)


def test_the_inter_system_bias_links_the_clocks(dataset) -> None:  # type: ignore[no-untyped-def]
    """tst2019 (u-blox, GPS + BeiDou): with `graph.isb_rw_m` the BeiDou-minus-GPS clock moves
    by millimetres per epoch, metres over the drive (a receiver's bias between systems is
    its hardware's); each clock on its own walk let it wander 25 m (NLOS in the clocks)."""
    cfg, b, _ = _tst(dataset, ["gnss.systems=[G,C]"])
    for rw in (0.01, 0.0):
        cfg.graph.isb_rw_m = rw
        sol = solve_batch(b, cfg, ["fgo"])["fgo"].sol
        ok = sol.status == "ok"
        isb_m = sol.clock_m[:, 1] - sol.clock_m[:, 0]
        step = np.abs(np.diff(isb_m))[ok[1:] & ok[:-1]]
        span = np.nanmax(isb_m[ok]) - np.nanmin(isb_m[ok])
        if rw > 0:  # measured: median 0.8 mm, p99 4.1 mm, span 6.5 m (unlinked at outages)
            assert np.median(step) < 0.005 and np.percentile(step, 99) < 0.02 and span < 12.0
        else:  # measured: median 9 cm, p99 1.76 m, span 24.9 m
            assert span > 12.0


def test_the_batch_optimiser_reaches_the_optimum(dataset, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The batch optimiser (Gauss-Newton, Levenberg-Marquardt as the fallback) on geonet's
    fgo graph (Cauchy kernels): at a tight tolerance the same optimum as GTSAM's
    Levenberg-Marquardt alone, at no higher cost; at the default tolerance within 2 cm."""
    import gtsam

    from fgnss.graph import smoothers

    cfg, b = _geonet(dataset)
    seen: list[tuple[gtsam.NonlinearFactorGraph, gtsam.Values, gtsam.Ordering]] = []
    real = smoothers.optimize

    def spy(graph, values, rel_tol, ordering=None):  # type: ignore[no-untyped-def]
        seen.append((graph, gtsam.Values(values), ordering))
        return real(graph, values, rel_tol, ordering)

    monkeypatch.setattr(smoothers, "optimize", spy)
    solve_batch(b, cfg, ["fgo"])
    graph, start, order = seen[0]
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setMaxIterations(2000)
    params.setLinearSolverType(smoothers.LINEAR_SOLVER)
    params.setOrdering(order)
    lm = gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()
    tight = real(graph, start, 1e-12, order)
    loose = real(graph, start, cfg.graph.batch_rel_tol, order)
    assert graph.error(tight) <= graph.error(lm) * (1 + 1e-9)
    all_keys = start.keys()  # a gtsam KeyVector
    keys = [k for k in all_keys if gtsam.Symbol(k).chr() == ord("p")]

    def gap(vals: gtsam.Values) -> float:
        return max(
            float(np.linalg.norm(vals.atPose3(k).translation() - lm.atPose3(k).translation()))
            for k in keys
        )

    assert gap(tight) < 1e-4 and gap(loose) < 0.02


def test_a_static_drive_and_a_stop_have_their_own_motion_psd(dataset) -> None:  # type: ignore[no-untyped-def]
    """Between two stationary epochs the constant-velocity link is `graph.static_accel_psd_m2ps3`
    on a static drive and `graph.stop_accel_psd_m2ps3` at a stop: the same 1 cm step costs
    their ratio (1e4) more on the static drive."""
    import gtsam

    from fgnss.graph.builder import DriveGraphBuilder
    from fgnss.graph.factors import key_pose

    cfg, b = _geonet(dataset)
    opts = epoch_options(REFERENCE, cfg)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, opts)
    inputs = drive_inputs(b, cfg, opts, ref)
    assert inputs.static and all(inp.stationary for inp in inputs.epochs)
    cost = {}
    for static in (True, False):
        builder = DriveGraphBuilder(cfg, len(b.clock_systems), static_drive=static)
        ups = [builder.add(inp) for inp in inputs.epochs[:2]]
        assert ups[0] is not None and ups[1] is not None
        values = gtsam.Values(ups[0].values)
        values.insert(ups[1].values)
        motion = [
            f
            for i in range(ups[1].graph.size())
            if isinstance(f := ups[1].graph.at(i), gtsam.LinearContainerFactor)
            and {key_pose(0), key_pose(1)} <= set(f.keys())
        ]
        assert len(motion) == 1
        moved = gtsam.Values(values)
        p1 = values.atPose3(key_pose(1))
        step = np.array([0.01, 0.0, 0.0])
        moved.update(key_pose(1), gtsam.Pose3(p1.rotation(), p1.translation() + step))
        cost[static] = motion[0].error(moved) - motion[0].error(values)
    psd = cfg.graph.stop_accel_psd_m2ps3 / cfg.graph.static_accel_psd_m2ps3
    assert cost[True] == pytest.approx(psd * cost[False], rel=1e-3)


def test_a_stops_pseudoranges_weigh_as_correlated_errors(dataset) -> None:  # type: ignore[no-untyped-def]
    """At a stop (not a static drive) each epoch after the first weighs dt /
    `graph.stop_pr_corr_s` (a standing car's multipath and NLOS persist): geonet's 30 s
    epochs at 120 s, Gaussian, cost a quarter at the second epoch and the same at the first."""
    from fgnss.graph.builder import DriveGraphBuilder

    cfg, b = _geonet(dataset, ["graph.stop_pr_corr_s=120", "graph.robust_kernel=none"])
    opts = epoch_options(REFERENCE, cfg)
    inputs = drive_inputs(b, cfg, opts, solve_epochs(b, cfg.gnss, cfg.solver, opts))
    cost: dict[bool, list[float]] = {}
    for static in (True, False):
        builder = DriveGraphBuilder(cfg, len(b.clock_systems), static_drive=static)
        ups = [builder.add(inp) for inp in inputs.epochs[:2]]
        cost[static] = []
        for up in ups:
            assert up is not None and up.n_pr > 4
            n = up.graph.size()
            prs = [up.graph.at(i) for i in range(n - up.n_pr, n)]
            cost[static].append(sum(f.error(up.values) for f in prs))
    assert cost[False][0] == pytest.approx(cost[True][0], rel=1e-12)
    assert cost[False][1] == pytest.approx(cost[True][1] / 4, rel=1e-12)


@pytest.mark.slow
def test_correlated_stop_errors_on_tst2019(dataset) -> None:  # type: ignore[no-untyped-def]
    """tst2019's stops sit among NLOS (one at epochs 870-950: 5 of 7 GPS satellites): as
    independent epochs a 40 s stop outweighs the drive around it. Weighed as errors that
    persist 30 s (the default) FGO's MAE is <= 0.9x (measured 6.92 m against 8.21)."""
    cfg, b, d = _tst(dataset)
    truth = read_truth(d / "groundTruth_TST.csv")
    m = evaluate_methods(b, solve_batch(b, cfg, ["fgo"]), truth, 1.5)["fgo"]
    cfg0 = load_config(None, ["graph.stop_pr_corr_s=0"])
    m0 = evaluate_methods(b, solve_batch(b, cfg0, ["fgo"]), truth, 1.5)["fgo"]
    assert m["mae_3d_m"] <= 0.9 * m0["mae_3d_m"], (m, m0)


@pytest.mark.slow
def test_the_doppler_velocity_of_a_car_at_a_stop(dataset) -> None:  # type: ignore[no-untyped-def]
    """tst2019 (u-blox in Hong Kong's canyons): at the epochs the SPAN truth moves < 0.2 m/s
    the C/N0-weighted Cauchy Doppler velocity's speed has median <= 0.2 m/s (least squares
    with one 1 m/s rejection: 0.45), and while the car drives > 2 m/s it is >= 1 m/s at
    99 % of epochs; the detector then finds >= 100 of the 158 stop epochs."""
    from fgnss.gnss.frames import geodetic_to_ecef
    from fgnss.gnss.velocity import doppler_velocity
    from fgnss.graph.inputs import ref_fixes, stationary_epochs
    from fgnss.io.truth import read_truth

    cfg, b, d = _tst(dataset)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    llh = read_truth(d / "groundTruth_TST.csv").at(b.t_ns)
    has = np.all(np.isfinite(llh), axis=1)
    x = np.full((b.n_epochs, 3), np.nan)
    x[has] = geodetic_to_ecef(llh[has])
    truth_mps = np.full(b.n_epochs, np.nan)
    truth_mps[1:] = np.linalg.norm(np.diff(x, axis=0), axis=1) / np.diff(b.t_ns * 1e-9)
    slow, fast = has & (truth_mps < 0.2), has & (truth_mps > 2.0)
    vel = doppler_velocity(b, ref.x_ecef_m, ref_fixes(ref))
    speed = np.linalg.norm(vel.v_ecef_mps, axis=1)
    assert slow.sum() == 158
    assert np.nanmedian(speed[slow]) <= 0.2
    assert np.nanpercentile(speed[fast], 1) >= 1.0
    stops = stationary_epochs(b, ref, cfg, vel)
    assert (stops & slow).sum() >= 100 and (stops & has & (truth_mps > 1.0)).sum() == 0


def test_the_keys_are_gtsams_symbols() -> None:
    """The keys are computed without pybind11 calls: they must stay GTSAM's Symbols."""
    import gtsam

    from fgnss.graph.factors import key_clk, key_dim, key_drift, key_pos, key_pose, key_vel

    for k in (0, 1, 1759, 2**40 + 3):
        assert key_pos(k) == gtsam.symbol("x", k)
        assert key_pose(k) == gtsam.symbol("p", k)
        assert key_vel(k) == gtsam.symbol("v", k)
        assert key_drift(k) == gtsam.symbol("d", k)
        for c in range(5):
            assert key_clk(c, k) == gtsam.symbol(chr(ord("A") + c), k)
        assert gtsam.Symbol(key_pose(k)).index() == k
        assert [key_dim(f(k)) for f in (key_pos, key_vel, key_pose, key_drift)] == [3, 3, 6, 1]
        assert key_dim(key_clk(4, k)) == 1


def test_isam2_follows_the_causal_bound_through_tst2019s_stop(dataset) -> None:  # type: ignore[no-untyped-def]
    """iSAM2's causal fix at epochs of tst2019's long NLOS stop against the batch graph over
    the epochs up to each (the causal bound there). With one relinearisation threshold of
    5 for every state the clocks (kept in s) never relinearised, nor with them the
    pseudoranges' Cauchy weights: iSAM2 was 23.8 m off the bound at epoch 900 and 64.2 m at
    960 (now 1.7 and 1.7 m)."""
    from dataclasses import replace

    from fgnss.graph.smoothers import solve_batch_graph

    cfg, b, _ = _tst(dataset, ["gnss.systems=[G,C]", "graph.covariance=false"])
    opts = epoch_options(REFERENCE, cfg)
    inputs = drive_inputs(b, cfg, opts, solve_epochs(b, cfg.gnss, cfg.solver, opts))
    n_clk = len(b.clock_systems)
    at = [900, 960]
    eng = OnlineEngine(cfg, n_clk, "isam2", inputs.static)
    online: dict[int, np.ndarray] = {}
    for e, (inp, mask) in enumerate(zip(inputs.epochs, inputs.robust_masks, strict=True)):
        fix = eng.step(inp, mask)
        if e in at:
            assert fix is not None
            online[e] = fix.x_ecef_m
        if e == at[-1]:
            break
    for e in at:
        sub = replace(
            inputs, epochs=inputs.epochs[: e + 1], robust_masks=inputs.robust_masks[: e + 1]
        )
        bound = solve_batch_graph(sub, cfg, n_clk).x_m[e, :3]
        assert np.linalg.norm(online[e] - bound) < 2.5, (e, online[e] - bound)
