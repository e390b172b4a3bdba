"""Solution validation, FDE, and damaged inputs made here from the embedded GEONET 0759 hour:
each damage is read without a traceback, warned about with its file:line, and the epochs it
does not touch equal the clean run's."""

from __future__ import annotations

import logging
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgnss.cli import app
from fgnss.config import Config, load_config
from fgnss.gnss.epoch_solvers import EpochSolutions, solve_epochs
from fgnss.gnss.model import EpochSolverOptions
from fgnss.gnss.observables import EpochBatch, prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_nav, read_navs
from fgnss.pipeline import solve_batch

REPO = Path(__file__).resolve().parent.parent
G = REPO / "datasets" / "geonet0759"
OBS, NAV = G / "07590920.05o", G / "07590920.05n"
EPOCH2 = re.compile(r"^ \d\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d\.\d{7}  \d")


def obs_blocks(path: Path) -> tuple[list[str], list[list[str]]]:
    """RINEX 2 observation file as header lines and one list of lines per epoch."""
    lines = path.read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    blocks: list[list[str]] = []
    for ln in lines[end:]:
        if EPOCH2.match(ln):
            blocks.append([])
        blocks[-1].append(ln)
    return lines[:end], blocks


def nav_records(path: Path) -> tuple[list[str], list[list[str]]]:
    """RINEX 2 GPS navigation file as header lines and 8-line records."""
    lines = path.read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    body = lines[end:]
    return lines[:end], [body[i : i + 8] for i in range(0, len(body), 8)]


def write(path: Path, header: list[str], blocks: list[list[str]]) -> Path:
    path.write_text("\n".join(header + [ln for b in blocks for ln in b]) + "\n")
    return path


def field(rec: list[str], line: int, k: int, text: str) -> list[str]:
    """The record with field k (0-3) of its line `line` (1-7) replaced by `text` (19 cols)."""
    out = list(rec)
    s = out[line].ljust(79)
    a = 3 + 19 * k
    out[line] = s[:a] + text.rjust(19) + s[a + 19 :]
    return out


def run(obs: Path, nav: Path, sets: tuple[str, ...] = ()) -> tuple[EpochBatch, EpochSolutions]:
    cfg = load_config(None, ["gnss.systems=[G]", "gnss.elevation_mask_deg=10", *sets])
    b = prepare_epochs(read_obs(obs), read_navs([nav]), cfg.gnss)
    opts = EpochSolverOptions(cfg.gnss.elevation_mask_deg, cfg.gnss.weighting)
    sol = solve_epochs(b, cfg.gnss, cfg.solver, opts)
    return b, sol


def same_fixes(a: EpochSolutions, b: EpochSolutions, tol_m: float = 1e-6) -> bool:
    ok = np.isfinite(a.x_ecef_m[:, 0]) | np.isfinite(b.x_ecef_m[:, 0])
    return bool(np.all(np.abs(np.nan_to_num(a.x_ecef_m[ok] - b.x_ecef_m[ok], nan=1e9)) < tol_m))


def offset_satellite(tmp: Path, prn: int, offset_m: float) -> Path:
    """The observation file with every pseudorange of G<prn> `offset_m` longer."""
    header, blocks = obs_blocks(OBS)
    out = []
    for b in blocks:
        n = int(b[0][29:32])
        sats = [b[0][32 + 3 * k : 35 + 3 * k] for k in range(n)]
        b = list(b)
        for k, s in enumerate(sats):
            if s.strip() == f"G{prn:02d}":
                ln = b[1 + k].ljust(64)
                for c in (1, 3):  # C1 and P2
                    v = float(ln[16 * c : 16 * c + 14]) + offset_m
                    ln = ln[: 16 * c] + f"{v:14.3f}" + ln[16 * c + 14 :]
                b[1 + k] = ln
        out.append(b)
    return write(tmp / "offset.05o", header, out)


# ------------------------------------------------------------------------- chi-square and FDE
def test_chi_square_flags_a_biased_range_and_fde_excludes_it(tmp_path: Path) -> None:
    bad = offset_satellite(tmp_path, 11, 100.0)
    sets = ("gnss.elevation_mask_deg=5",)
    _, clean = run(OBS, NAV, sets)
    assert Counter(clean.status.tolist())["chi2_fail"] == 0
    # without FDE the biased epochs are flagged (fix kept for the paper's baselines)
    _, flagged = run(bad, NAV, sets)
    assert np.sum(flagged.status == "chi2_fail") >= 110
    assert np.all(np.isfinite(flagged.x_ecef_m[flagged.status == "chi2_fail"]))
    # with FDE: G11 excluded in every epoch and the fix equal to the clean run without it
    b2, fde = run(bad, NAV, (*sets, "gnss.fde=raim"))
    g11 = (b2.sys == "G") & (b2.prn == 11)
    in_use = np.any(clean.used & g11, axis=1)
    assert in_use.sum() >= 110
    assert np.all(np.any(fde.fde_excluded & g11, axis=1)[in_use])
    assert not np.any(fde.fde_excluded & ~g11)
    _, without = run(OBS, NAV, (*sets, "gnss.exclude=[G11]"))
    d = np.linalg.norm(fde.x_ecef_m - without.x_ecef_m, axis=1)
    assert np.all(fde.status[in_use] == "ok") and np.nanmax(d[in_use]) < 0.01


def test_fde_never_turns_an_ambiguous_epoch_into_a_wrong_ok(tmp_path: Path) -> None:
    """At a 10 deg mask some epochs have one redundant range left after the exclusion: two
    exclusions then pass, and the epoch keeps chi2_fail instead of a fix 100+ m off."""
    bad = offset_satellite(tmp_path, 11, 100.0)
    _, fde = run(bad, NAV, ("gnss.fde=raim",))
    _, without = run(OBS, NAV, ("gnss.exclude=[G11]",))
    ok = fde.status == "ok"
    assert ok.sum() >= 60 and np.sum(fde.status == "chi2_fail") >= 1
    d = np.linalg.norm(fde.x_ecef_m[ok] - without.x_ecef_m[ok], axis=1)
    assert d.max() < 0.01


def test_rtklib_compat_drops_what_fails_and_fde_is_reported(tmp_path: Path) -> None:
    bad = offset_satellite(tmp_path, 11, 100.0)
    cfg = load_config("rtklib", ["gnss.systems=[G]", "gnss.elevation_mask_deg=5", "gnss.fde=raim"])
    b = prepare_epochs(read_obs(bad), read_navs([NAV]), cfg.gnss)
    res = solve_batch(b, cfg, ["wls-ef"])["wls-ef"]
    assert np.all(np.isnan(res.sol.x_ecef_m[res.sol.status == "chi2_fail"]))
    g11 = (b.sys == "G") & (b.prn == 11)
    assert np.array_equal(res.n_excluded, np.sum(res.sol.fde_excluded, axis=1))
    assert np.sum(np.any(res.sol.fde_excluded & g11, axis=1)) >= 110


def test_satellites_csv_names_fde_exclusions(tmp_path: Path) -> None:
    bad = offset_satellite(tmp_path, 11, 100.0)
    out = tmp_path / "o"
    res = CliRunner().invoke(
        app,
        [
            "solve",
            "--obs",
            str(bad),
            "--nav",
            str(NAV),
            "--methods",
            "wls-ef",
            "--set",
            "gnss.systems=[G]",
            "--set",
            "gnss.elevation_mask_deg=5",
            "--set",
            "gnss.fde=raim",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    rows = [ln.split(",") for ln in (out / "satellites.csv").read_text().splitlines()[1:]]
    fde = [r for r in rows if r[11] == "fde"]
    assert len(fde) >= 110 and {(r[2], r[3]) for r in fde} == {("G", "11")}


# ------------------------------------------------------------------------- ephemeris sanity
@pytest.mark.parametrize(
    "damage,message",
    [
        (lambda r: field(r, 2, 3, "inf"), "non-finite sqrta"),  # sqrtA = inf
        (lambda r: field(r, 1, 1, "nan"), "missing field(s) crs"),
        (lambda r: field(r, 5, 2, "2085.000000000D+00"), "week 2085"),  # week + 1024
        (lambda r: field(r, 5, 2, "1161.000000000D+00"), "week 1161"),  # week + 100
        (lambda r: [r[0][:9] + " 3" + r[0][11:], *r[1:]], "-1.00 days from the record date"),
    ],
)
def test_damaged_ephemeris_is_rejected_like_a_missing_one(
    tmp_path: Path, damage, message: str, caplog: pytest.LogCaptureFixture
) -> None:  # type: ignore[no-untyped-def]
    header, recs = nav_records(NAV)
    _, obs_sol = run(OBS, NAV)
    # damage the G11 record the drive uses (toe nearest the hour), compare with it deleted
    idx = next(i for i, r in enumerate(recs) if r[0][:2] == "11" and r[0][12:14] == " 0")
    line = len(header) + 8 * idx + 1
    damaged = write(
        tmp_path / "bad.05n", header, [damage(r) if i == idx else r for i, r in enumerate(recs)]
    )
    deleted = write(tmp_path / "del.05n", header, [r for i, r in enumerate(recs) if i != idx])
    with caplog.at_level(logging.WARNING):
        nav = read_nav(damaged)
    hit = [w for w in nav.warnings if f"bad.05n:{line}: G11" in w]
    assert len(hit) == 1 and message in hit[0], nav.warnings
    _, sol_bad = run(OBS, damaged)
    _, sol_del = run(OBS, deleted)
    assert same_fixes(sol_bad, sol_del)
    # the record mattered: without it the drive is different
    assert not same_fixes(sol_del, obs_sol)


def test_a_nav_file_with_every_date_a_day_off_fails_the_run_with_the_reason(tmp_path: Path) -> None:
    header, recs = nav_records(NAV)
    shifted = [[r[0][:9] + " 3" + r[0][11:], *r[1:]] for r in recs]
    bad = write(tmp_path / "late.05n", header, shifted)
    res = CliRunner().invoke(
        app, ["solve", "--obs", str(OBS), "--nav", str(bad), "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 2
    assert "no epoch could be solved" in res.output and "no_ephemeris" in res.output
    nav = read_nav(bad)  # the records dated on the drive's day are rejected, by file:line
    assert sum("late.05n:" in w and "days from the record date" in w for w in nav.warnings) > 100


def test_a_system_losing_every_ephemeris_is_named(dataset) -> None:  # type: ignore[no-untyped-def]
    d = dataset("ubx")
    text = (d / "f9p_rawx_sfrbx.convbin.nav").read_text().splitlines()
    out = []
    for i, ln in enumerate(text):  # every GLONASS X position (first field of line 2) -> inf
        if i > 0 and text[i - 1].startswith("R") and ln.startswith("    "):
            ln = ln[:4] + "inf".rjust(19) + ln[23:]
        out.append(ln)
    p = Path(str(d / "f9p_rawx_sfrbx.convbin.nav")).name
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        bad = Path(tmp) / p
        bad.write_text("\n".join(out) + "\n")
        nav = read_nav(bad)
    assert len(nav.glonass) == 0 and len(nav.kepler) == 7
    assert any("system R: every ephemeris record was rejected" in w for w in nav.warnings)
    assert sum("R" in w and "ephemeris rejected: non-finite" in w for w in nav.warnings) == 8


# ------------------------------------------------------------------------- epoch order
def _graph(obs: Path) -> tuple[EpochBatch, dict[str, np.ndarray]]:
    cfg: Config = load_config(None, ["gnss.systems=[G]", "gnss.elevation_mask_deg=10"])
    b = prepare_epochs(read_obs(obs), read_navs([NAV]), cfg.gnss)
    res = solve_batch(b, cfg, ["wls-ef", "fgo"])
    return b, {m: r.sol.x_ecef_m for m, r in res.items()} | {
        f"{m}_status": r.sol.status for m, r in res.items()
    }


def test_duplicated_swapped_reversed_and_far_future_epochs(tmp_path: Path) -> None:
    header, blocks = obs_blocks(OBS)
    clean_b, clean = _graph(OBS)
    far = list(blocks[50])
    far[0] = " 79" + far[0][3:]  # 2079 (RINEX 2 years 80-99 are 19xx)
    damaged = [
        *blocks[:10],
        blocks[5],  # duplicates
        blocks[7],
        blocks[11],  # swapped
        blocks[10],
        *blocks[12:40][::-1],  # reversed
        *blocks[40:50],
        far,
        *blocks[51:],
    ]
    p = write(tmp_path / "order.05o", header, damaged)
    obs = read_obs(p)
    b, got = _graph(p)
    w = " ".join(b.warnings)
    assert "2 epoch(s) repeat an earlier time" in w
    assert "out of time order" in w and "dated far from the rest" in w
    assert b.n_epochs == clean_b.n_epochs  # 120 - epoch 50 + the 2099 one
    assert obs.n_epochs == len(damaged)
    # every epoch but the misdated one (moved to the end) as in the clean run
    keep = np.flatnonzero(clean_b.t_ns != clean_b.t_ns[50])
    assert np.array_equal(b.t_ns[:-1], clean_b.t_ns[keep])
    for m in ("wls-ef", "fgo"):
        assert got[f"{m}_status"][-1] == "bad_time"
        assert "clock_jump" not in set(got[f"{m}_status"].tolist())
        d = np.linalg.norm(got[m][:-1] - clean[m][keep], axis=1)
        near = np.abs(np.arange(keep.size) - 50) > 5  # the graph misses epoch 50's fix
        assert np.nanmax(d[near]) < (1e-6 if m == "wls-ef" else 0.05), m


def test_a_long_gap_restarts_the_graph(tmp_path: Path) -> None:
    header, blocks = obs_blocks(OBS)
    p = write(tmp_path / "gap.05o", header, blocks[:40] + blocks[60:])  # a 10-minute hole
    cfg = load_config(None, ["gnss.systems=[G]", "graph.max_gap_s=300"])
    b = prepare_epochs(read_obs(p), read_navs([NAV]), cfg.gnss)
    res = solve_batch(b, cfg, ["fgo"])["fgo"]
    assert res.sol.status[40] == "gap_restart"
    truth = np.array([-3976219.5082, 3382372.5671, 3652512.9849])
    err = np.linalg.norm(res.sol.x_ecef_m - truth, axis=1)
    assert np.all(np.isfinite(err)) and np.max(err) < 10.0


# ------------------------------------------------------------------------- impossible dates
@pytest.mark.parametrize("date", [" 05 13  2", " 05  0  2", " 05  4 31"])
def test_rinex2_epoch_with_an_impossible_date_is_skipped(tmp_path: Path, date: str) -> None:
    header, blocks = obs_blocks(OBS)
    bad = [list(b) for b in blocks]
    bad[30][0] = date + bad[30][0][9:]
    p = write(tmp_path / "date.05o", header, bad)
    obs = read_obs(p)
    line = len(header) + sum(len(b) for b in blocks[:30]) + 1
    assert any(f"date.05o:{line}: impossible date" in w for w in obs.warnings)
    assert obs.n_epochs == 119
    _, sol = run(p, NAV)
    _, clean = run(OBS, NAV)
    keep = np.r_[0:30, 31:120]
    assert np.allclose(sol.x_ecef_m, clean.x_ecef_m[keep], atol=1e-6, equal_nan=True)


def test_event_record_running_past_the_epochs_swallows_nothing(tmp_path: Path) -> None:
    header, blocks = obs_blocks(OBS)
    event = [" 05  4  2  0 14 30.0000000  4 60", "new comment".ljust(60) + "COMMENT"]
    p = write(tmp_path / "event.05o", header, [*blocks[:30], event, *blocks[30:]])
    obs = read_obs(p)
    assert obs.n_epochs == 120
    assert any("event record announces 60 special records" in w for w in obs.warnings)
    _, sol = run(p, NAV)
    _, clean = run(OBS, NAV)
    assert same_fixes(sol, clean)


def test_nav_record_with_an_impossible_date_is_skipped(tmp_path: Path) -> None:
    header, recs = nav_records(NAV)
    recs = [list(r) for r in recs]
    recs[3][0] = recs[3][0][:6] + "13" + recs[3][0][8:]
    nav = read_nav(write(tmp_path / "d.05n", header, recs))
    assert len(nav.kepler) == len(recs) - 1
    assert any(
        f"d.05n:{len(header) + 25}:" in w and "impossible record date" in w for w in nav.warnings
    )


def test_a_nav_file_of_another_day_is_named(dataset) -> None:  # type: ignore[no-untyped-def]
    nav = dataset("tst2019") / "hksc1180.19n"
    cfg = load_config(None, ["gnss.systems=[G]"])
    b = prepare_epochs(read_obs(OBS), read_navs([OBS.with_suffix(".05n"), nav]), cfg.gnss)
    w = [x for x in b.warnings if "hksc1180.19n: 203 of 203 ephemeris records" in x]
    assert len(w) == 1 and "another day" in w[0]
    assert not any("07590920.05n:" in x for x in b.warnings)  # the right day's file is fine
