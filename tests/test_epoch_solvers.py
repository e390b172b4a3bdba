"""Epoch solvers against RTKLIB 2.4.3 (same model, rtklib weighting) and against truth."""

from pathlib import Path

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.gnss.epoch_solvers import solve_epochs
from fgnss.gnss.model import EpochSolverOptions
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.inputs import rtklib_epochs
from fgnss.io.rtklib import read_rtklib_pos, read_rtklib_stat
from fgnss.io.truth import read_truth, static_truth_ecef
from fgnss.outputs import evaluate_methods
from fgnss.pipeline import solve_batch

REPO = Path(__file__).resolve().parent.parent
GEONET_XYZ = (-3976219.5082, 3382372.5671, 3652512.9849)


def _match(t_ns: np.ndarray, t_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    j = np.clip(np.searchsorted(t_ns, t_ref), 1, len(t_ns) - 1)
    j = np.where(np.abs(t_ns[j - 1] - t_ref) < np.abs(t_ns[j] - t_ref), j - 1, j)
    return j, np.abs(t_ns[j] - t_ref) < 500_000_000


def _rtklib_run(obs_path: Path, navs: list[Path], systems: str):  # type: ignore[no-untyped-def]
    cfg = load_config("rtklib", [f"gnss.systems={systems}"])
    batch = prepare_epochs(read_obs(obs_path), read_navs(navs), cfg.gnss)
    sol = solve_epochs(batch, cfg.gnss, cfg.solver, EpochSolverOptions(15.0, "rtklib"))
    return cfg, batch, sol


def _parity(batch, sol, pos_path: Path) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Distance to RTKLIB's fix per epoch RTKLIB outputs; asserts that we output exactly the
    same epochs (its chi-square and GDOP validation reproduced)."""
    ref = read_rtklib_pos(pos_path)
    j, ok = _match(batch.t_ns, ref.t_ns)
    assert ok.all()
    assert set(np.flatnonzero(sol.status == "ok").tolist()) == set(j.tolist())
    assert np.all(np.isnan(sol.x_ecef_m[sol.status == "chi2_fail"]))  # dropped, as RTKLIB
    return np.linalg.norm(sol.x_ecef_m[j] - ref.x_ecef_m, axis=1)


def _azel_diff(batch, sol, stat_path: Path) -> np.ndarray:  # type: ignore[no-untyped-def]
    st = read_rtklib_stat(stat_path)
    j, ok = _match(batch.t_ns, st.t_ns)
    names = np.char.add(batch.sys, np.char.zfill(batch.prn.astype("<U2"), 2))
    out = []
    for e, sat, az, el in zip(j[ok], st.sat[ok], st.az_deg[ok], st.el_deg[ok], strict=True):
        s = np.flatnonzero(names[e] == sat)
        assert s.size == 1, (e, sat)
        daz = (sol.az_deg[e, s[0]] - az + 180.0) % 360.0 - 180.0
        out.append((daz, sol.el_deg[e, s[0]] - el))
    return np.abs(np.array(out))


def test_geonet_parity_with_rtklib(dataset) -> None:  # type: ignore[no-untyped-def]
    d = dataset("geonet0759")
    _, batch, sol = _rtklib_run(d / "07590920.05o", [d / "07590920.05n"], "[G]")
    diff = _parity(batch, sol, d / "rtklib_spp_G.pos")
    assert len(diff) == 115 and np.all(np.isfinite(diff))
    assert np.median(diff) <= 0.001 and diff.max() <= 0.01
    # RTKLIB prints az/el with 0.1 deg: the rounding bound is 0.05 deg
    assert _azel_diff(batch, sol, d / "rtklib_spp_G.pos.stat").max() <= 0.05 + 1e-6
    # RTKLIB outputs exactly the epochs our GDOP check keeps
    assert int((sol.status == "ok").sum()) == 115


@pytest.mark.parametrize(
    "systems,pos", [("[G]", "rtklib_spp_G.pos"), ("[G,C]", "rtklib_spp_GC.pos")]
)
def test_tst2019_parity_with_rtklib(dataset, systems: str, pos: str) -> None:  # type: ignore[no-untyped-def]
    d = dataset("tst2019")
    _, batch, sol = _rtklib_run(
        d / "COM3_190428_124409.obs", [d / "hksc1180.19n", d / "hksc1180.19b"], systems
    )
    diff = _parity(batch, sol, d / pos)
    assert np.all(np.isfinite(diff)) and len(diff) == (811 if systems == "[G]" else 623)
    assert np.median(diff) <= 0.001 and diff.max() <= 0.01
    if systems == "[G,C]":
        assert _azel_diff(batch, sol, d / (pos + ".stat")).max() <= 0.05 + 1e-6


def test_geonet_wls_ef_accuracy(dataset) -> None:  # type: ignore[no-untyped-def]
    d = dataset("geonet0759")
    cfg, batch, _ = _rtklib_run(d / "07590920.05o", [d / "07590920.05n"], "[G]")
    res = solve_batch(batch, cfg, ["wls-ef"])
    m = evaluate_methods(batch, res, static_truth_ecef(GEONET_XYZ), 1.5)["wls-ef"]
    assert m["rmse_h_m"] <= 0.75 and m["rmse_v_m"] <= 1.6
    assert m["n_solved"] == 115 and m["n_epochs"] == 120


def _tst2019_gc(d: Path):  # type: ignore[no-untyped-def]
    """tst2019's GPS + BeiDou epochs and their config."""
    cfg = load_config(None, ["gnss.systems=[G,C]"])
    obs, navs = read_obs(d / "COM3_190428_124409.obs"), [d / "hksc1180.19n", d / "hksc1180.19b"]
    return cfg, prepare_epochs(obs, read_navs(navs), cfg.gnss)


def test_tst2019_availability_and_rtklib_subset(dataset) -> None:  # type: ignore[no-untyped-def]
    d = dataset("tst2019")
    cfg, batch = _tst2019_gc(d)
    res = solve_batch(batch, cfg, ["ls", "ls-ef", "wls-ef"])
    truth = read_truth(d / "groundTruth_TST.csv")
    m = evaluate_methods(batch, res, truth, 1.5)
    for name in ("ls", "ls-ef", "wls-ef"):
        assert m[name]["n_epochs"] >= 484
        assert m[name]["availability"] >= 0.95
    sub = rtklib_epochs(d / "rtklib_spp_GC.pos", batch.t_ns)
    ms = evaluate_methods(batch, res, truth, 1.5, sub)
    assert ms["wls-ef"]["n_epochs"] == 140
    # on the epochs RTKLIB accepts, errors are urban-canyon sized but bounded
    assert ms["wls-ef"]["mae_3d_m"] < 25.0


def test_seeded_starts_give_the_centre_starts_fixes_for_less_work(
    dataset, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    """Without a first guess every 30th epoch starts from the Earth's centre and the others
    from the nearest of them: the same fixes, clocks and statuses as all from the centre (an
    x0 of zeros), at under 0.7x the epoch evaluations (tst2019: 0.64x; the coarse phase's 5-6
    iterations from the centre become 1-2)."""
    import fgnss.gnss.epoch_solvers as es

    d = dataset("tst2019")
    cfg, batch = _tst2019_gc(d)
    rows = [0]
    evaluate = es.evaluate

    def counted(b, epochs, *args, **kw):  # type: ignore[no-untyped-def]
        rows[0] += len(epochs)
        return evaluate(b, epochs, *args, **kw)

    monkeypatch.setattr(es, "evaluate", counted)
    opts = EpochSolverOptions(cfg.gnss.elevation_mask_deg, "paper")
    n_x = 3 + len(batch.clock_systems)
    sols, work = [], []
    for x0 in (None, np.zeros((batch.n_epochs, n_x))):
        rows[0] = 0
        sols.append(solve_epochs(batch, cfg.gnss, cfg.solver, opts, x0=x0))
        work.append(rows[0])
    seeded, centre = sols
    assert np.array_equal(seeded.status, centre.status)
    assert np.nanmax(np.linalg.norm(seeded.x_ecef_m - centre.x_ecef_m, axis=1)) < 1e-4
    # the clocks too, those of systems an epoch does not observe (zero) included
    assert np.nanmax(np.abs(seeded.clock_m - centre.clock_m)) < 1e-4
    assert work[0] < 0.7 * work[1], work


def test_lm_fallback_reaches_the_gauss_newton_solution() -> None:
    d = REPO / "datasets" / "geonet0759"
    cfg = load_config(None, ["gnss.systems=[G]", "gnss.elevation_mask_deg=15"])
    batch = prepare_epochs(read_obs(d / "07590920.05o"), read_navs([d / "07590920.05n"]), cfg.gnss)
    opts = EpochSolverOptions(15.0, "paper")
    gn = solve_epochs(batch, cfg.gnss, cfg.solver, opts)
    lm_cfg = cfg.solver.model_copy(update={"max_iter": 1})  # GN gives up: LM from a rough start
    lm = solve_epochs(batch, cfg.gnss, lm_cfg, opts)
    ok = gn.status == "ok"
    assert np.array_equal(ok, lm.status == "ok")
    assert np.nanmax(np.linalg.norm(gn.x_ecef_m[ok] - lm.x_ecef_m[ok], axis=1)) < 1e-3


def test_too_few_satellites_is_a_status_not_an_exception() -> None:
    d = REPO / "datasets" / "geonet0759"
    cfg = load_config(None, ["gnss.systems=[G]", "gnss.exclude=[G07,G08,G11,G19,G20]"])
    batch = prepare_epochs(read_obs(d / "07590920.05o"), read_navs([d / "07590920.05n"]), cfg.gnss)
    sol = solve_epochs(batch, cfg.gnss, cfg.solver, EpochSolverOptions(20.0, "unit"))
    assert "too_few_sats" in set(sol.status)
    assert np.all(np.isnan(sol.x_ecef_m[sol.status != "ok"]))


def test_multi_gnss_with_glonass_parity_with_rtklib(dataset) -> None:  # type: ignore[no-untyped-def]
    """u-blox F9 log via RTKLIB convbin: GPS + GLONASS (RK4 orbits, FDMA frequencies) + BeiDou.

    The convbin nav holds no Galileo ephemeris, so Galileo is unused by both.
    """
    d = dataset("ubx")
    _, batch, sol = _rtklib_run(
        d / "f9p_rawx_sfrbx.convbin.obs", [d / "f9p_rawx_sfrbx.convbin.nav"], "[G,R,E,J,C]"
    )
    assert {"G", "R", "C"} <= set(batch.sys[batch.valid].tolist())
    diff = _parity(batch, sol, d / "f9p_rawx_sfrbx.rtklib_spp_GREJC.pos")
    assert np.median(diff) <= 0.001 and diff.max() <= 0.01


def test_galileo_parity_with_rtklib(dataset) -> None:  # type: ignore[no-untyped-def]
    """All five systems, Galileo from RTKLIB's I/NAV decode: BGD(E1,E5b), SISA variance with
    RTKLIB's index truncation, I/NAV records with toe before the epoch."""
    d = dataset("ubx")
    _, batch, sol = _rtklib_run(
        d / "f9p_rawx_sfrbx.convbin.obs",
        [d / "f9p_rawx_sfrbx.convbin_gal_logiono.nav"],
        "[G,R,E,J,C]",
    )
    assert {"G", "R", "E", "C"} <= set(batch.sys[sol.used].tolist())
    diff = _parity(batch, sol, d / "f9p_rawx_sfrbx.rtklib_spp_GREJC_gal_logiono.pos")
    assert np.median(diff) <= 0.001 and diff.max() <= 0.01


def test_one_epochs_minimum_satellites_is_the_drives_rule() -> None:
    """min_satellites' one-epoch path (the graph builder calls it per epoch) gives what the
    vectorised rule gives for that row: random use, clock columns (QZSS on GPS's), none used."""
    from fgnss.gnss.model import min_satellites

    rng = np.random.default_rng(5)
    for n_clk in (1, 2, 4):
        used = rng.random((200, 12)) < 0.5
        used[0] = False  # nothing used: still 3 + 1
        col = rng.integers(0, n_clk, size=(200, 12))
        full = min_satellites(used, col, n_clk)
        one = [int(min_satellites(used[i : i + 1], col[i : i + 1], n_clk)[0]) for i in range(200)]
        assert one == full.tolist() and full[0] == 4
        row = [int(min_satellites(used[i : i + 1], col[i], n_clk)[0]) for i in range(200)]
        assert row == one  # a clock column per satellite, broadcast
