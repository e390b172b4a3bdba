"""Online positioning one epoch at a time: the Python API, the TCP and file sources, the
incremental UBX decoder, stop detection and the lever arm."""

from __future__ import annotations

import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.gating.gate import EpochObstacles
from fgnss.gnss.epoch_solvers import solve_epochs
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.io.ubx import UbxStream, read_ubx
from fgnss.live import LivePositioner, run_live
from fgnss.methods import REFERENCE, epoch_options, solve_batch
from fgnss.sources.stream import iter_epochs


@pytest.mark.parametrize(
    "sets", [[], pytest.param(["graph.tdcp=true"], marks=pytest.mark.slow)], ids=["pr", "tdcp"]
)
def test_live_positioner_equals_the_batch_isam2_tst2019(dataset, sets: list[str]) -> None:  # type: ignore[no-untyped-def]
    """Epoch by epoch through the live API (each epoch prepared alone) = the batch-run isam2
    at every epoch of the drive, its stops and the outage at epochs 386-400 (bridged)
    included: the batch's online modes see a stop from the epoch the detector declares it,
    as live does (with the batch's backfill of a stop's first seconds they were up to 7.0 m
    apart at 1635 epochs; now 4e-8 m, with TDCP 4e-7 m)."""
    d = dataset("tst2019")
    cfg = load_config(None, sets)
    obs = read_obs(d / "COM3_190428_124409.obs")
    nav = read_navs([d / "hksc1180.19n", d / "hksc1180.19b"])
    pos = LivePositioner(cfg, "isam2")
    fixes = [pos.step(obs.epoch(e), nav) for e in range(obs.n_epochs)]
    b = prepare_epochs(obs, nav, cfg.gnss)
    run = solve_batch(b, cfg, ["isam2"])["isam2"].sol
    x = np.array([f.x_ecef_m for f in fixes])
    assert np.sum([f.status == "bridged" for f in fixes]) >= 10
    assert np.sum(run.status == "ok") > 1500
    assert np.nanmax(np.linalg.norm(x - run.x_ecef_m, axis=1)) < 1e-5
    assert np.array_equal(np.isnan(x[:, 0]), np.isnan(run.x_ecef_m[:, 0]))
    assert [f.status for f in fixes] == list(run.status)
    assert all(f.latency_s > 0 for f in fixes if np.isfinite(f.x_ecef_m[0]))


def _by_sat(obs, obs_type: str) -> dict[tuple[str, int], float]:  # type: ignore[no-untyped-def]
    col = obs.column(obs_type)
    return {(s, int(n)): v for s, n, v in zip(obs.sat_sys, obs.sat_prn, col, strict=True)}


def test_ubx_stream_in_small_chunks_equals_the_file_reader(data_dir: Path) -> None:
    p = data_dir / "ubx" / "f9p_rawx_sfrbx.ubx"
    if not p.exists():
        pytest.skip(f"{p} not found")
    log = read_ubx(p)
    assert log.obs is not None
    data = p.read_bytes()
    st = UbxStream()
    got = []
    for i in range(0, len(data), 97):  # frames cut anywhere
        got += [obs for obs, _ in st.feed(data[i : i + 97])]
    assert len(got) == log.obs.n_epochs == 75
    for e in (0, 40, 74):
        one = log.obs.epoch(e)
        g = got[e]
        assert g.epoch_time_ns[0] == one.epoch_time_ns[0]
        for t in ("C1C", "D1C", "S1C"):
            a = _by_sat(g, t)
            b = _by_sat(one, t)
            assert a.keys() == b.keys()
            assert all(a[k] == b[k] or (np.isnan(a[k]) and np.isnan(b[k])) for k in a)
    assert len(st.nav().kepler) == len(log.nav.kepler) > 0
    # each epoch comes with the ephemerides decoded before it, whatever the chunking
    counts = []
    for size in (97, 1500, len(data)):
        s2 = UbxStream()
        n = [
            len(nav.kepler)
            for i in range(0, len(data), size)
            for _, nav in s2.feed(data[i : i + size])
        ]
        counts.append(n)
    assert counts[0] == counts[1] == counts[2]
    assert counts[0][0] == 0 < counts[0][-1]


def _serve(data: bytes, chunk: int) -> tuple[int, threading.Thread]:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def run() -> None:
        conn, _ = srv.accept()
        with conn:
            for i in range(0, len(data), chunk):
                conn.sendall(data[i : i + chunk])
        srv.close()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return srv.getsockname()[1], th


def test_live_tcp_stream_gives_the_file_replay_fixes(data_dir: Path, tmp_path: Path) -> None:
    """A u-blox log sent over TCP in odd-sized pieces: the same fixes as replaying the file,
    written line by line; no fix before the SFRBX ephemerides are decoded."""
    p = data_dir / "ubx" / "f9p_rawx_sfrbx.ubx"
    if not p.exists():
        pytest.skip(f"{p} not found")
    cfg = load_config(None, [])
    port, th = _serve(p.read_bytes(), 1500)
    s_tcp = run_live(
        LivePositioner(cfg), iter_epochs(f"tcp://127.0.0.1:{port}", []), tmp_path / "tcp"
    )
    th.join(5)
    s_file = run_live(LivePositioner(cfg), iter_epochs(str(p), [], pace=0), tmp_path / "file")
    assert s_tcp["n_epochs"] == s_file["n_epochs"] == 75
    assert s_tcp["n_fixes"] == s_file["n_fixes"] > 30
    a = np.genfromtxt(tmp_path / "tcp" / "live-isam2.csv", delimiter=",", names=True, dtype=None)
    b = np.genfromtxt(tmp_path / "file" / "live-isam2.csv", delimiter=",", names=True, dtype=None)
    ok = np.isfinite(b["x_ecef_m"])
    assert np.array_equal(np.isfinite(a["x_ecef_m"]), ok)
    assert np.max(np.abs(a["x_ecef_m"][ok] - b["x_ecef_m"][ok])) < 1e-6
    # the first epochs wait for ephemerides, then for enough of them
    assert str(b["status"][0]) == "no_ephemeris"
    assert set(b["status"][~ok].astype(str)) <= {"no_ephemeris", "too_few_sats"}


def test_live_cli_errors(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgnss.cli import app

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = CliRunner().invoke(app, ["live", "--obs", f"tcp://127.0.0.1:{port}"])
    assert r.exit_code == 2 and "cannot connect" in r.output
    r = CliRunner().invoke(app, ["live", "--obs", "tcp://nohost"])
    assert r.exit_code == 2 and "tcp://HOST:PORT" in r.output
    out = tmp_path / "o"
    r = CliRunner().invoke(app, ["live", "--obs", str(tmp_path / "none.obs"), "--out", str(out)])
    assert r.exit_code == 2 and "not found" in r.output
    assert not out.exists()  # nothing written for a run that never started
    r = CliRunner().invoke(app, ["live", "--obs", str(tmp_path / "x"), "--mode", "kalman"])
    assert r.exit_code == 2 and "kalman" in r.output
    r = CliRunner().invoke(app, ["live", "--obs", f"tcp://127.0.0.1:{port}", "--bag", "d.bag"])
    assert r.exit_code == 2 and "RINEX observation file only" in r.output


def test_lever_arm_moves_the_estimate_by_the_rotated_arm(dataset) -> None:  # type: ignore[no-untyped-def]
    """geonet0759 (static) with an INS yaw of 30 deg: a lever arm l in the body frame puts the
    estimated body origin at the antenna minus R(yaw) l, to the mm, in every epoch."""
    from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation
    from fgnss.graph.solve import solve_graph

    d = dataset("geonet0759")
    lever = (1.2, -0.4, 1.9)
    base = ["graph.covariance=false", "graph.batch_rel_tol=1e-10"]
    b = prepare_epochs(
        read_obs(d / "07590920.05o"), read_navs([d / "07590920.05n"]), load_config(None, []).gnss
    )
    yaw = np.full(b.n_epochs, np.radians(30.0))
    sols = []
    for sets in (base, [*base, f"extrinsics.antenna_xyz_m=[{lever[0]},{lever[1]},{lever[2]}]"]):
        cfg = load_config(None, sets)
        opts = epoch_options(REFERENCE, cfg)
        ref = solve_epochs(b, cfg.gnss, cfg.solver, opts)
        sols.append(solve_graph(b, cfg, opts, ref, "batch", None, yaw)[0])
    ok = sols[0].status == "ok"
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    arm_enu = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array(lever)
    llh = ecef_to_geodetic(sols[0].x_ecef_m[ok][0])
    rot = enu_rotation(np.array([llh[0]]), np.array([llh[1]]))[0]
    d_enu = (sols[0].x_ecef_m[ok] - sols[1].x_ecef_m[ok]) @ rot.T
    assert np.max(np.linalg.norm(d_enu - arm_enu, axis=1)) < 5e-3


@pytest.mark.slow
def test_stop_detection_on_the_simulated_drive() -> None:
    """Doppler stop detection against the simulator's truth speed on hk_drive_dynamic."""
    from fgnss.datasets import ensure_dataset
    from fgnss.gnss.frames import geodetic_to_ecef
    from fgnss.graph.inputs import stationary_epochs
    from fgnss.io.truth import read_truth

    d = ensure_dataset("hk_drive_dynamic")
    cfg = load_config(None, [])
    b = prepare_epochs(read_obs(d / "rover.obs"), read_navs([d / "rover.nav"]), cfg.gnss)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    st = stationary_epochs(b, ref, cfg)
    xt = geodetic_to_ecef(read_truth(d / "truth.csv").at(b.t_ns))
    speed = np.linalg.norm(np.gradient(xt, b.t_ns * 1e-9, axis=0), axis=1)
    still = speed < 0.05
    assert still.sum() >= 20  # the drive has stops
    assert (st & still).sum() >= 0.9 * still.sum()
    assert not np.any(st & (speed > 0.3))


@pytest.mark.slow
def test_live_replay_with_the_bag_equals_the_batch_pipeline(tmp_path: Path) -> None:
    """The simulated drive replayed epoch by epoch with its bag (detection, tracking, gate
    and iSAM2 per epoch) gives the batch pipeline's isam2-ne fixes: one set of stages."""
    from fgnss.datasets import ensure_dataset
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import sim_drive, simulated

    d = ensure_dataset("hk_drive_dynamic")
    sets = ["gating.detector=bus-ray", "graph.stationary_detection=false", "output.report=false"]
    cfg = load_config(None, sets)
    res = run_solve(simulated(d), cfg, ["isam2-ne"], tmp_path / "b")
    epochs = iter_epochs(str(d / "rover.obs"), [d / "rover.nav"], pace=0, drive=sim_drive(d))
    s = run_live(LivePositioner(cfg), epochs, tmp_path / "l", name="isam2-ne")
    assert s["n_fixes"] == res.batch.n_epochs
    a = np.genfromtxt(
        tmp_path / "l" / "live-isam2-ne.csv", delimiter=",", names=True, dtype=None, encoding=None
    )
    x = np.stack([a["x_ecef_m"], a["y_ecef_m"], a["z_ecef_m"]], axis=1)
    dd = np.linalg.norm(x - res.methods["isam2-ne"].sol.x_ecef_m, axis=1)
    assert np.nanmax(dd) < 1e-3
    assert s["latency_ms"]["median"] > 1.0  # the LiDAR stage is inside the latency


def test_a_failing_graph_update_restarts_and_the_run_goes_on(dataset, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from fgnss.graph import smoothers as engine

    d = dataset("tst2019")
    obs = read_obs(d / "COM3_190428_124409.obs")
    nav = read_navs([d / "hksc1180.19n", d / "hksc1180.19b"])
    real = engine.OnlineEngine.step
    calls = {"n": 0}

    def flaky(self, inp, mask=None):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 20:
            raise RuntimeError("Indeterminant linear system")
        return real(self, inp, mask)

    monkeypatch.setattr(engine.OnlineEngine, "step", flaky)
    pos = LivePositioner(load_config(None, []))
    fixes = [pos.step(obs.epoch(e), nav) for e in range(40)]
    assert fixes[19].status == "graph_restarted"
    assert all(np.all(np.isfinite(f.x_ecef_m)) for f in fixes[20:])


def test_live_yaw_guard_rejects_a_heading_from_north() -> None:
    """Fed fixes moving north-east at 10 m/s with their ENU yaw the guard says ok; with the
    same yaws given as headings from north it rejects them, after 30 fast epochs."""
    from fgnss.gnss.frames import enu_rotation, geodetic_to_ecef
    from fgnss.graph.guards import YawGuard

    x0 = geodetic_to_ecef(np.array([[22.3, 114.18, 5.0]]))[0]
    r = enu_rotation(np.array([22.3]), np.array([114.18]))[0]
    course = np.radians(30.0)
    v = r.T @ np.array([10 * np.cos(course), 10 * np.sin(course), 0.0])
    good, bad = YawGuard(), YawGuard()
    for k in range(40):
        x = x0 + v * k
        g, b = good.update(x, v, course), bad.update(x, v, np.pi / 2 - course)
        if k < 29:
            assert g is None and b is None
    assert good.verdict == "ok" and bad.verdict is not None and "heading from north" in bad.verdict
    slow = YawGuard()
    for _ in range(100):  # standing still: nothing to judge, nothing kept
        slow.update(x0, np.zeros(3), 0.0)
    assert slow.verdict is None and len(slow.x) == 0


@pytest.mark.slow
@pytest.mark.parametrize("detector", ["bus-ray", "bus+map"])
def test_batch_replay_and_live_give_identical_statuses(tmp_path: Path, detector: str) -> None:
    """One drive with dropped scans and dropped epochs through the three paths: the batch
    pipeline's isam2-ne, `run_live` replaying the files, and the live API stepped by hand
    with each epoch's frame. Every epoch's status is the same in all three, and the scan
    drop-outs are flagged (`ok_no_scan`), not silently solved ungated. With the map gate
    (causal in batch too: the same registrations, map and labels) the fixes agree to 1 mm."""
    from fgnss.pipeline import run_solve
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import load_scenario
    from fgnss.sources.drive import sim_drive, simulated
    from fgnss.stages.obstacles import FrameObstacles

    sc = load_scenario("dynamic_drive", duration_s=60.0)
    sc = sc.model_copy(update={"faults": sc.faults.model_copy(update={"drop_scan_prob": 0.15})})
    d = tmp_path / "sim"
    simulate(sc, 7, d, progress=False)
    sets = [f"gating.detector={detector}", "output.report=false"]
    cfg = load_config(None, sets)
    res = run_solve(simulated(d), cfg, ["isam2-ne"], tmp_path / "b")
    batch_status = [str(s) for s in res.methods["isam2-ne"].sol.status]
    epochs = iter_epochs(str(d / "rover.obs"), [d / "rover.nav"], pace=0, drive=sim_drive(d))
    run_live(LivePositioner(cfg), epochs, tmp_path / "l", name="isam2-ne")
    a = np.genfromtxt(
        tmp_path / "l" / "live-isam2-ne.csv", delimiter=",", names=True, dtype=None, encoding=None
    )
    replay_status = [str(s) for s in a["status"]]
    pos, stage, live_status = LivePositioner(cfg), FrameObstacles(cfg), []
    for obs, nav, frame in iter_epochs(str(d / "rover.obs"), [d / "rover.nav"], pace=0,
                                       drive=sim_drive(d)):  # fmt: skip
        ob = None if frame is None else stage.step(frame, pos.last_v_enu_mps).obstacles
        ob = ob if ob is not None else EpochObstacles([], available=False)
        live_status.append(pos.step(obs, nav, ob).status)
    assert batch_status == replay_status == live_status
    x_live = np.column_stack([a["x_ecef_m"], a["y_ecef_m"], a["z_ecef_m"]])
    x_batch = res.methods["isam2-ne"].sol.x_ecef_m
    both = np.all(np.isfinite(x_live), axis=1) & np.all(np.isfinite(x_batch), axis=1)
    assert both.sum() >= 30 and np.abs(x_live[both] - x_batch[both]).max() < 1e-3
    assert batch_status.count("ok_no_scan") >= 3
    assert batch_status.count("ok") >= 30


@pytest.mark.slow
@pytest.mark.parametrize("tdcp", ["false", "true"])
def test_live_odometry_equals_the_batch_isam2(tmp_path: Path, tdcp: str) -> None:
    """`graph.lidar_odometry` in `fgnss live`: every scan registered as it comes, seeded by the
    Doppler velocities of the last two epochs, read at each epoch and checked against the
    Doppler motion by the one procedure the batch replays (`CausalOdometry`): the live replay
    of the bag equals the batch-run isam2-ne at every epoch (with and without TDCP), the same
    odometry statuses, and odometry below the no-odometry error. Before the batch and live
    odometry were one procedure they differed by 2 cm (median) per epoch's motion."""
    import csv
    from collections import Counter

    from fgnss.datasets import ensure_dataset
    from fgnss.eval.metrics import enu_errors
    from fgnss.outputs import truth_at_epochs
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import sim_drive, simulated

    d = ensure_dataset("hk_drive_dynamic")
    cfg = load_config(None, ["output.report=false", "graph.lidar_odometry=true",
                             f"graph.tdcp={tdcp}"])  # fmt: skip
    epochs = iter_epochs(str(d / "rover.obs"), [d / "rover.nav"], pace=0, drive=sim_drive(d))
    summary = run_live(LivePositioner(cfg), epochs, tmp_path / "live", name="isam2-ne")
    a = np.genfromtxt(tmp_path / "live" / "live-isam2-ne.csv", delimiter=",", names=True,
                      dtype=None, encoding=None)  # fmt: skip
    x_live = np.stack([a["x_ecef_m"], a["y_ecef_m"], a["z_ecef_m"]], axis=1)
    res = run_solve(simulated(d), cfg, ["isam2-ne"], tmp_path / "batch")
    x_batch = res.methods["isam2-ne"].sol.x_ecef_m
    assert np.array_equal(np.isnan(x_live[:, 0]), np.isnan(x_batch[:, 0]))
    assert np.sum(np.isfinite(x_live[:, 0])) >= 250
    # live-*.csv writes ECEF to 0.1 mm: that rounding is all there is between them
    assert np.nanmax(np.linalg.norm(x_live - x_batch, axis=1)) < 1e-4
    rows = list(csv.DictReader((tmp_path / "batch" / "odometry.csv").open()))
    batch_counts = Counter(r["status"] for r in rows if r["status"] != "no_odometry")
    assert summary["odometry"] == dict(batch_counts) and batch_counts["ok"] >= 250
    # the factors do something: the same batch without them (measured 1.33 against 1.93 m;
    # with TDCP, which carries most of the relative motion already, 0.83 against 0.85 m)
    without = solve_batch(res.batch, cfg, ["isam2-ne"], obstacles=res.obstacles)["isam2-ne"]
    llh = truth_at_epochs(simulated(d).truth, res.batch, cfg)
    mae = [np.nanmean(np.linalg.norm(enu_errors(x, llh), axis=1))
           for x in (x_batch, without.sol.x_ecef_m)]  # fmt: skip
    assert mae[0] <= (0.8 if tdcp == "false" else 1.0) * mae[1], mae
