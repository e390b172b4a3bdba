"""Carrier phase: LLI and lock time read from RINEX and UBX, the slip tests, the TDCP
displacements against the simulator's truth (slips injected), and TDCP in the graph, batch
and live alike."""

from __future__ import annotations

import csv
from pathlib import Path

import gtsam
import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.gnss.epoch_solvers import ref_fixes, solve_epochs
from fgnss.gnss.frames import geodetic_to_ecef
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.gnss.tdcp import PhaseEpoch, _slip_reason, drive_tdcp
from fgnss.gnss.weighting import ObsWeights
from fgnss.io.truth import read_truth
from fgnss.methods import epoch_options


@pytest.fixture(scope="module")
def slipped_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 90 s simulated drive with cycle slips (0.4 % of phases, half of them flagged) and
    sparse scans (the LiDAR plays no part here)."""
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import load_scenario

    sc = load_scenario("dynamic_drive", duration_s=90.0)
    sc = sc.model_copy(
        update={
            "gnss": sc.gnss.model_copy(update={"slip_prob": 0.004}),
            "lidar": sc.lidar.model_copy(update={"rate_hz": 0.2}),
        }
    )
    out = tmp_path_factory.mktemp("slips")
    simulate(sc, 5, out, progress=False)
    return out


def _tdcp(d: Path, weights: ObsWeights | None = None):  # type: ignore[no-untyped-def]
    cfg = load_config(None, [])
    b = prepare_epochs(read_obs(d / "rover.obs"), read_navs([d / "rover.nav"]), cfg.gnss)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, epoch_options("wls-ef", cfg))
    ok = ref_fixes(ref)
    x = np.where(ok[:, None], ref.x_ecef_m, np.nan)
    return b, drive_tdcp(b, x, ok, cfg.gnss, cfg.tdcp, weights=weights)


def test_lli_digits_survive_the_rinex_round_trip(slipped_drive: Path) -> None:
    """The simulator writes LLI 1 on the flagged slips; the reader puts them on the L column."""
    obs = read_obs(slipped_drive / "rover.obs")
    assert obs.lli is not None
    rows = csv.DictReader((slipped_drive / "slips.csv").open())
    flagged = {(r["sys"], int(r["prn"]), r["tow_s"]) for r in rows if r["lli_flagged"] == "1"}
    assert flagged
    from fgnss.gnss.time import week_tow

    tow = week_tow(obs.epoch_time_ns)[1][obs.sat_epoch]
    got = set()
    for c, t in enumerate(obs.types):
        if t.startswith("L"):
            for i in np.flatnonzero(obs.lli[:, c] & 1):
                got.add((str(obs.sat_sys[i]), int(obs.sat_prn[i]), f"{tow[i]:.3f}"))
        else:
            assert not obs.lli[:, c].any()  # only phase columns carry one
    assert got == flagged


def test_every_injected_slip_is_found_and_the_chain_stays_within_half_a_percent(
    slipped_drive: Path,
) -> None:
    b, t = _tdcp(slipped_drive)
    slips = list(csv.DictReader((slipped_drive / "slips.csv").open()))
    assert len(slips) >= 5
    tow = np.round(b.tow_s, 3)
    for r in slips:
        k = int(np.flatnonzero(np.isclose(tow, float(r["tow_s"])))[0])
        slot = np.flatnonzero((b.sys[k] == r["sys"]) & (b.prn[k] == int(r["prn"])))
        assert slot.size
        # never inside a displacement: flagged by a test, or its satellite was not differenced
        assert int(slot[0]) not in t.pairs[k].used, r
        if r["lli_flagged"] == "1" and int(slot[0]) in t.pairs[k].dropped:
            assert t.pairs[k].dropped[int(slot[0])] == "lli"
    truth = geodetic_to_ecef(read_truth(slipped_drive / "truth.csv").at(b.t_ns))
    step = np.diff(truth, axis=0)
    ok = [k for k, p in enumerate(t.pairs) if p.disp is not None]
    assert len(ok) >= 0.9 * (b.n_epochs - 1)
    err = np.array([t.pairs[k].disp.d_ecef_m - step[k - 1] for k in ok])
    assert np.median(np.linalg.norm(err, axis=1)) < 0.03
    dist = float(np.sum(np.linalg.norm(step[np.array(ok) - 1], axis=1)))
    drift = np.linalg.norm(err.sum(axis=0))  # TDCP alone over every pair it gave
    assert drift < 0.005 * dist, (drift, dist)


def test_the_gate_holds_for_the_phase_too(slipped_drive: Path) -> None:
    """A satellite the gate drops is in no pair; one it inflates a millionfold barely counts:
    the displacements are those without it (within 1 mm), the ungated ones differ."""
    b, free = _tdcp(slipped_drive)
    sat = b.sys.astype(object) + b.prn.astype(str).astype(object)
    seen = sat[b.valid]
    one = max(set(seen.tolist()), key=seen.tolist().count)  # the most tracked satellite
    on = (sat == one) & b.valid
    none = np.zeros(b.valid.shape, bool)
    _, dropped = _tdcp(slipped_drive, ObsWeights(on, np.ones(on.shape)))
    _, inflated = _tdcp(slipped_drive, ObsWeights(none, np.where(on, 1e6, 1.0)))
    n_cmp = moved = 0
    for e in range(b.n_epochs):
        slot = set(np.flatnonzero(on[e]).tolist())
        assert not slot & set(dropped.pairs[e].used)
        a, c, f = dropped.pairs[e].disp, inflated.pairs[e].disp, free.pairs[e].disp
        if a is None or c is None or f is None or not slot & set(free.pairs[e].used):
            continue
        n_cmp += 1
        assert np.linalg.norm(a.d_ecef_m - c.d_ecef_m) < 1e-3
        moved += np.linalg.norm(a.d_ecef_m - f.d_ecef_m) > 1e-4
    assert n_cmp >= 0.8 * (b.n_epochs - 1) and moved >= 0.5 * n_cmp, (n_cmp, moved)


def _phase(lli: int = 0, lock: float = np.nan) -> PhaseEpoch:
    z = np.zeros(1)
    return PhaseEpoch(0, np.zeros(1, np.int64), np.array(["C1C"]), np.ones(1, bool), z,
                      np.array([lli], np.int8), np.array([lock]), np.zeros((1, 3)), z, z, z, z,
                      z, np.zeros(1, np.intp), np.zeros(3), True, np.ones(1))  # fmt: skip


@pytest.mark.parametrize(
    ("prev", "cur", "why"),
    [
        (_phase(), _phase(lli=1), "lli"),
        (_phase(lli=1), _phase(), ""),  # LLI at the earlier epoch: its own pair's business
        (_phase(lli=2), _phase(lli=2), ""),  # an unresolved half cycle that stays
        (_phase(lli=2), _phase(), "half_cycle"),  # resolved in between: maybe half a cycle
        (_phase(), _phase(lli=8), "half_cycle"),  # u-blox took half a cycle off
        (_phase(lock=30.0), _phase(lock=0.4), "lock"),  # the lock restarted
        (_phase(lock=0.3), _phase(lock=0.8), "lock"),  # locked for less than the interval
        (_phase(lock=30.0), _phase(lock=31.0), ""),
        (_phase(lock=64.5), _phase(lock=64.5), ""),  # u-blox's lock time saturates
    ],
)
def test_receiver_slip_flags(prev: PhaseEpoch, cur: PhaseEpoch, why: str) -> None:
    assert _slip_reason(prev, cur, 0, 0, 1.0) == why


def test_ubx_phases_carry_lock_time_and_give_displacements(data_dir: Path) -> None:
    """The F9P log: lock times on every phase, and TDCP pairs from RAWX alone (its own
    ephemerides) that pass their tests with millimetre residuals."""
    from fgnss.inputs import read_inputs

    p = data_dir / "ubx" / "f9p_rawx_sfrbx.ubx"
    if not p.exists():
        pytest.skip(f"{p} not found")
    obs, nav, _ = read_inputs(p, [])
    assert obs.lock_s is not None
    cols = [c for c, t in enumerate(obs.types) if t.startswith("L")]
    have = np.isfinite(obs.values[:, cols])
    assert np.all(np.isfinite(obs.lock_s[:, cols][have]))
    cfg = load_config(None, ["gnss.systems=[G,E,C]"])
    b = prepare_epochs(obs, nav, cfg.gnss)
    ref = solve_epochs(b, cfg.gnss, cfg.solver, epoch_options("wls-ef", cfg))
    ok = ref_fixes(ref)
    t = drive_tdcp(b, np.where(ok[:, None], ref.x_ecef_m, np.nan), ok, cfg.gnss, cfg.tdcp)
    good = [p.disp for p in t.pairs if p.disp is not None]
    assert len(good) >= 0.5 * b.n_epochs
    assert np.median([d.rms_m for d in good]) < 0.02


def test_one_clock_change_for_all_systems_gives_a_few_satellites_pairs(data_dir: Path) -> None:
    """The F9P log (a static antenna) with GPS and BeiDou: 6 satellites keep their phase from
    epoch to epoch. One clock change per system needs 3 + 2 + 2 spare = 7 (no tested pair);
    one for both (the systems' offsets do not move within a second) passes every pair, and
    the displacements are the truth's zero within centimetres."""
    from fgnss.inputs import read_inputs

    p = data_dir / "ubx" / "f9p_rawx_sfrbx.ubx"
    if not p.exists():
        pytest.skip(f"{p} not found")
    obs, nav, _ = read_inputs(p, [])
    disp = {}
    for how in ("common", "per_system"):
        cfg = load_config(None, ["gnss.systems=[G,C]", f"tdcp.clock_change={how}"])
        b = prepare_epochs(obs, nav, cfg.gnss)
        ref = solve_epochs(b, cfg.gnss, cfg.solver, epoch_options("wls-ef", cfg))
        ok = ref_fixes(ref)
        t = drive_tdcp(b, np.where(ok[:, None], ref.x_ecef_m, np.nan), ok, cfg.gnss, cfg.tdcp)
        disp[how] = np.array([q.disp.d_ecef_m for q in t.pairs if q.disp is not None])
        if how == "per_system":
            assert {q.status for q in t.pairs[1:]} == {"partial"}
            no_partial = cfg.tdcp.model_copy(update={"partial": False})
            t = drive_tdcp(b, np.where(ok[:, None], ref.x_ecef_m, np.nan), ok, cfg.gnss,
                           no_partial)  # fmt: skip
            assert {q.status for q in t.pairs[1:]} == {"few_satellites"}
    # without the redundancy for its outlier test, each pair is a partial one (6 satellites,
    # 5 unknowns: the displacement whole, untested): the same zero within centimetres
    assert np.median(np.linalg.norm(disp["per_system"], axis=1)) < 0.05
    d = disp["common"]
    assert len(d) == b.n_epochs - 1
    size = np.linalg.norm(d, axis=1)
    assert np.median(size) < 0.05 and size.max() < 0.15, (np.median(size), size.max())
    assert np.linalg.norm(d.sum(axis=0)) < 1.0  # the chain over 74 s


@pytest.mark.slow
def test_tdcp_in_the_graph_batch_and_live_alike(slipped_drive: Path, tmp_path: Path) -> None:
    """fgo with TDCP on the slipped drive: its epoch-to-epoch motion at least 2x closer to the
    truth's than without (the absolute error is not asserted: ungated, the NLOS bias of this
    street grows with a rigid trajectory, docs/tdcp.md); tdcp.csv has a row per epoch; the
    live engine (phases chained epoch to epoch) gives batch isam2's fixes (stops off: the
    batch detector backfills a stop's start, the live one cannot)."""
    from fgnss.live import LivePositioner, run_live
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import open_files
    from fgnss.sources.stream import iter_epochs

    d = slipped_drive
    drive = open_files(d / "rover.obs", [d / "rover.nav"], truth=read_truth(d / "truth.csv"))
    step_err = {}
    for on in ("false", "true"):
        sets = ["output.report=false", f"graph.tdcp={on}", "graph.stationary_detection=false"]
        res = run_solve(drive, load_config(None, sets), ["fgo", "isam2"], tmp_path / on)
        truth = geodetic_to_ecef(drive.truth.at(res.batch.t_ns))
        steps = np.diff(res.methods["fgo"].sol.x_ecef_m, axis=0) - np.diff(truth, axis=0)
        step_err[on] = float(np.nanmedian(np.linalg.norm(steps, axis=1)))
    assert step_err["true"] < step_err["false"] / 2, step_err
    rows = list(csv.DictReader((tmp_path / "true" / "tdcp.csv").open()))
    assert len(rows) == res.batch.n_epochs
    assert sum(r["status"] == "ok" for r in rows) >= 0.9 * len(rows)
    assert rows[0]["status"] == "first_epoch"
    cfg = load_config(None, ["graph.tdcp=true", "graph.stationary_detection=false"])
    run_live(LivePositioner(cfg), iter_epochs(str(d / "rover.obs"), [d / "rover.nav"], pace=0),
             tmp_path / "live", name="isam2")  # fmt: skip
    a = np.genfromtxt(tmp_path / "live" / "live-isam2.csv", delimiter=",", names=True,
                      dtype=None, encoding=None)  # fmt: skip
    x = np.stack([a["x_ecef_m"], a["y_ecef_m"], a["z_ecef_m"]], axis=1)
    dd = np.linalg.norm(x - res.methods["isam2"].sol.x_ecef_m, axis=1)
    assert np.nanmax(dd) < 1e-3


@pytest.mark.slow
def test_gated_methods_gain_from_the_phase_of_the_satellites_they_keep(tmp_path: Path) -> None:
    """hk_drive_dynamic, default config: fgo-ne and isam2-ne with TDCP at most 0.75x their
    error without (measured 0.959 vs 1.662, 0.843 vs 1.957 m); no gated pair uses a phase the
    gate dropped, and the gated pairs (tdcp-ne.csv) use fewer phases than the ungated
    (tdcp.csv)."""
    from fgnss.datasets import ensure_dataset
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated

    drive = simulated(ensure_dataset("hk_drive_dynamic"))
    mae = {}
    for on in ("false", "true"):
        cfg = load_config(None, ["output.report=false", f"graph.tdcp={on}"])
        methods = ["fgo-ne", "isam2-ne"] + (["fgo"] if on == "true" else [])
        res = run_solve(drive, cfg, methods, tmp_path / on)
        mae[on] = {m: res.metrics[m]["mae_3d_m"] for m in ("fgo-ne", "isam2-ne")}
    for m in ("fgo-ne", "isam2-ne"):
        assert mae["true"][m] <= 0.75 * mae["false"][m], mae
    r = res.methods["fgo-ne"]
    assert r.gate is not None and r.graph is not None and r.graph.tdcp is not None
    exclude = r.gate.weights.exclude
    assert exclude.any()
    for e, p in enumerate(r.graph.tdcp):
        assert not exclude[e, p.used].any(), e

    def n_used(name: str) -> int:
        rows = csv.DictReader((tmp_path / "true" / name).open())
        return sum(int(row["n_used"]) for row in rows)

    assert n_used("tdcp-ne.csv") < n_used("tdcp.csv")


def test_tdcp_that_finds_no_pair_says_so(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """geonet0759 logs every 30 s (beyond tdcp.max_dt_s): the graph is solved without TDCP
    and a warning says why, instead of a feature that quietly does nothing."""
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import open_files

    d = Path(__file__).resolve().parent.parent / "datasets" / "geonet0759"
    cfg = load_config(None, ["gnss.systems=[G]", "graph.tdcp=true", "output.report=false"])
    run_solve(open_files(d / "07590920.05o", [d / "07590920.05n"]), cfg, ["fgo"], tmp_path / "o")
    assert "no carrier-phase pair passed (gap 119" in caplog.text
    rows = list(csv.DictReader((tmp_path / "o" / "tdcp.csv").open()))
    assert {r["status"] for r in rows} == {"first_epoch", "gap"}


def _pose(yaw_rad: float, t_m: list[float]) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Yaw(yaw_rad), gtsam.Point3(*t_m))


def test_the_displacement_factor_is_free_of_the_attitude() -> None:
    """t_k - t_{k-1} - d, whitened, whatever the poses' rotations: the same residual from
    factors linearised at two yaws 0.3 rad apart (a Pose3 between factor, the displacement
    in p_{k-1}'s axes, would differ by 0.3 rad x 10 m = 3 m), and zero where the poses
    move by d."""
    from fgnss.graph.factors import displacement_factor, key_pose

    d = np.array([10.0, 0.0, 0.0])
    cov = np.diag([0.01, 0.01, 0.04]) ** 2
    t0, t1 = [0.0, 0.0, 0.0], [10.05, 0.02, 0.0]  # 5 cm, 2 cm off the measured displacement
    want = 0.5 * ((0.05 / 0.01) ** 2 + (0.02 / 0.01) ** 2)
    for yaw in (0.0, 0.3):
        poses = (_pose(yaw, t0), _pose(yaw, t1))
        f = displacement_factor(1, d, cov, poses)
        v = gtsam.Values()
        v.insert(key_pose(0), poses[0])
        v.insert(key_pose(1), poses[1])
        assert f.error(v) == pytest.approx(want, rel=1e-9)
        v.update(key_pose(1), _pose(yaw, [10.0, 0.0, 0.0]))
        assert f.error(v) == pytest.approx(0.0, abs=1e-9)


def test_a_turned_pose_relinearises_the_displacement() -> None:
    """The factor is linear in GTSAM's Pose3 chart at its poses; a solution that turned the
    rotations (LiDAR odometry) and lies metres away (here: linearised at a standstill) bends
    it (0.05 rad x 10 m / 2), and `relinearise_tdcp` builds
    it again there: the true residual back, to the nm; a factor within TDCP_BEND_M stays."""
    from fgnss.config import load_config
    from fgnss.gnss.tdcp import Displacement
    from fgnss.graph.builder import DriveGraphBuilder, NavFrame, TdcpLink
    from fgnss.graph.factors import key_pose
    from fgnss.graph.smoothers import relinearise_tdcp

    builder = DriveGraphBuilder(load_config(None, []), 1)
    builder.frame = NavFrame.at(np.array([-2418000.0, 5385000.0, 2405000.0]))
    r = builder.frame.ecef_r_nav
    disp = Displacement(r @ np.array([10.0, 0.0, 0.0]), np.eye(3) * 1e-4, n_used=8, rms_m=0.01)
    arms = (np.zeros(3), np.zeros(3))
    link = TdcpLink(0, 1, disp, (_pose(0.0, [0, 0, 0]), _pose(0.0, [0, 0, 0])), arms)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(builder.displacement(link))
    v = gtsam.Values()  # 0.05 rad turned, 5 m away, moved by the measured displacement
    v.insert(key_pose(0), _pose(0.05, [5.0, 5.0, 0.0]))
    v.insert(key_pose(1), _pose(0.05, [15.0, 5.0, 0.0]))
    assert graph.error(v) > 1.0  # bent: the chart's translation turned with the rotation
    assert relinearise_tdcp(graph, v, builder, [link])
    assert graph.error(v) == pytest.approx(0.0, abs=1e-9)
    near = TdcpLink(0, 1, disp, (v.atPose3(key_pose(0)), v.atPose3(key_pose(1))), arms)
    assert not relinearise_tdcp(graph, v, builder, [near])


def _pair_epochs(d_true: np.ndarray, slip_m: float = 0.0) -> tuple[PhaseEpoch, PhaseEpoch]:
    """Three satellites of one clock seen from x_p and 1 s later from x_p + d_true: phases
    equal to the geometric ranges (clock and atmosphere zero), range rates that agree with
    them; `slip_m` added to the first satellite's later phase only (an unflagged slip)."""
    from fgnss.gnss.tdcp import sagnac_m

    x_p = geodetic_to_ecef(np.array([[22.3, 114.17, 10.0]]))[0]
    sv = x_p + np.array([[1.2e7, 5e6, 2e7], [-1.5e7, 8e6, 1.6e7], [3e6, -1.7e7, 1.5e7]])
    x_c = x_p + d_true
    rho_p = np.linalg.norm(sv - x_p, axis=1) + sagnac_m(sv, x_p[None])
    rho_c = np.linalg.norm(sv - x_c, axis=1) + sagnac_m(sv, x_c[None])
    n, z = len(sv), np.zeros(len(sv))

    def epoch(t_ns: int, phase: np.ndarray, x_ref: np.ndarray) -> PhaseEpoch:
        return PhaseEpoch(t_ns, np.arange(n, dtype=np.int64), np.array(["C1C"] * n),
                          np.ones(n, bool), phase, np.zeros(n, np.int8), np.full(n, 30.0), sv,
                          z, rho_c - rho_p, z, np.full(n, 45.0), np.full(n, 45.0),
                          np.zeros(n, np.intp), x_ref, True, np.ones(n))  # fmt: skip

    slip = np.r_[slip_m, 0.0, 0.0]
    return epoch(0, rho_p, x_p), epoch(1_000_000_000, rho_c + slip, x_p + d_true + 3.0)


def test_a_pair_of_three_satellites_holds_the_two_directions_they_see() -> None:
    """Three satellites, one clock change: two directions of the displacement, exactly (the
    clock change eliminated), the third FREE_SIGMA_M loose; a 2.5 m slip the receiver did
    not flag passes the per-satellite Doppler test (3 m) and is caught by the pair's."""
    from fgnss.gnss.tdcp import FREE_SIGMA_M, tdcp_pair

    cfg = load_config(None, []).tdcp
    d_true = np.array([3.0, -4.0, 0.5])
    res = tdcp_pair(*_pair_epochs(d_true), cfg)
    assert res.status == "partial" and res.disp is not None
    evals, evecs = np.linalg.eigh(res.disp.cov_ecef_m2)
    held = evecs[:, evals < 1.0]
    assert held.shape[1] == 2 and np.isclose(evals[-1], FREE_SIGMA_M**2)
    np.testing.assert_allclose(held.T @ res.disp.d_ecef_m, held.T @ d_true, atol=1e-5)
    assert np.all(np.sqrt(evals[:2]) < 0.1)  # centimetres where the satellites see
    off = tdcp_pair(*_pair_epochs(d_true, slip_m=2.5), cfg)
    assert off.status == "disagrees_with_doppler" and off.disp is None
    none = tdcp_pair(*_pair_epochs(d_true), cfg.model_copy(update={"partial": False}))
    assert none.status == "few_satellites"


def test_tdcp_keeps_the_drives_displacements_on_tst2019(dataset) -> None:  # type: ignore[no-untyped-def]
    """tst2019 with `graph.tdcp`: the output's epoch-to-epoch displacement against the truth's
    over every consecutive pair of truth epochs. Where a tested pair is (260 of 483) the
    smoothed trajectory keeps its precision (0.054 m median, the pairs' own 0.047); the rest
    had none (751 of 1760 epochs with too few satellites for the outlier test: 0.48 m there).
    Partial pairs (2-5 satellites, the directions they see) take the median 0.221 -> 0.186 m
    and fgo's MAE 3D 5.96 -> 5.63 m; 52 of the 483 have at most one phase left (p90 0.74)."""
    from fgnss.methods import solve_batch
    from fgnss.outputs import truth_at_epochs
    from fgnss.sources.drive import open_files

    d = dataset("tst2019")
    drive = open_files(d / "COM3_190428_124409.obs", [d / "hksc1180.19n", d / "hksc1180.19b"],
                       truth=read_truth(d / "groundTruth_TST.csv"))  # fmt: skip
    cfg = load_config(None, ["graph.tdcp=true"])
    b = prepare_epochs(read_obs(drive.obs), read_navs(drive.navs), cfg.gnss)
    res = solve_batch(b, cfg, ["fgo"])["fgo"]
    assert res.graph is not None and res.graph.tdcp is not None
    xt = geodetic_to_ecef(truth_at_epochs(drive.truth, b, cfg))
    x = res.sol.x_ecef_m
    ok = np.all(np.isfinite(xt), axis=1) & np.all(np.isfinite(x), axis=1)
    pair = ok[1:] & ok[:-1] & (np.diff(b.t_ns) <= 1_500_000_000)
    err = np.linalg.norm((x[1:] - x[:-1]) - (xt[1:] - xt[:-1]), axis=1)
    status = np.array([p.status for p in res.graph.tdcp[1:]])
    assert pair.sum() >= 480
    assert np.median(err[pair]) <= 0.20
    assert np.median(err[pair & (status == "ok")]) <= 0.07
    assert np.sum(pair & (status == "partial")) >= 100
