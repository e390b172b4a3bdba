"""RINEX 4 navigation and observation files: every record type read or counted, orbits of the
modernised messages against the legacy ones, a drive simulated on a real RINEX 4 file solved
with it to the simulator's truth."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from fgnss.errors import RinexError
from fgnss.gnss.ephemeris import select_kepler
from fgnss.gnss.orbits import kepler_at
from fgnss.gnss.rinex_nav import read_nav

ONE_OF_EACH = Path(__file__).parent / "data" / "rinex4_one_of_each.rnx"
MERGED = "rinex4/BRD400DLR_S_20230710000_01D_MN.rnx.gz"


def test_one_record_of_each_type() -> None:
    nav = read_nav(ONE_OF_EACH)
    assert nav.counts == {
        "EPH G LNAV": 1, "EPH G CNAV": 1, "EPH E INAV": 1, "EPH E FNAV": 1, "EPH C D1": 1,
        "EPH C CNV1": 1, "EPH R FDMA": 1, "ION G LNAV": 1, "ION E IFNV": 1, "ION C CNVX": 1,
        "ION C D1D2": 1,
    }  # fmt: skip
    assert nav.skipped == {"EPH S SBAS": 1, "STO G LNAV": 1, "EOP G CNVX": 1}
    assert not nav.warnings
    kep = nav.kepler
    assert sorted(f"{s}{p:02d}" for s, p in zip(kep.sys, kep.prn, strict=True)) == [
        "C06", "E01", "E01", "G01"]  # fmt: skip
    g = int(np.flatnonzero(kep.sys == "G")[0])
    assert kep["sqrta"][g] == pytest.approx(5.153656053543e03, abs=1e-9)
    assert kep["toes"][g] == 0.0 and kep["week"][g] == 2253
    # Galileo: the data source says I/NAV (bit 0, 9) or F/NAV (bit 1, 8), as the header does
    src = sorted(int(c) for c in kep["codes"][kep.sys == "E"])
    assert src == [258, 516]
    assert nav.glonass.pos_m[0, 0] == pytest.approx(1.422012255859e07)
    cnav = nav.modern["G CNAV"]
    assert cnav["adot"][0] == pytest.approx(1.004886627197e-02)
    assert cnav["dndot"][0] == pytest.approx(-1.056170179553e-13)
    assert cnav.toc_ns[0] == cnav.toe_ns[0]  # CNAV: toe = toc
    cnv1 = nav.modern["C CNV1"]
    assert cnv1["toes"][0] == 0.0 and cnv1["tgd1_s"][0] == pytest.approx(9.487848728895e-09)
    models = {m: c for m, _t, c, _w in nav.iono_records}
    assert models["GPS"][0] == pytest.approx(3.259629011154e-08)
    assert models["GPS"][7] == pytest.approx(1.310720000000e05)
    assert models["GAL"].tolist() == pytest.approx([1.6075e2, 3.7109375e-01, 9.063720703125e-03])
    assert models["BDGIM"].shape == (9,) and models["BDS"].shape == (8,)


def test_the_ionosphere_in_effect_at_a_time(data_dir: Path) -> None:
    nav = read_nav(data_dir / MERGED)
    assert nav.iono == {}  # RINEX 4 has no header coefficients: they are time-tagged
    gps = sorted(t for m, t, _c, _w in nav.iono_records if m == "GPS")
    t = gps[1] + 60 * 10**9
    now = nav.at(t)
    chosen = [r for r in nav.iono_records if r[0] == "GPS" and r[1] <= t]
    latest = [r for r in chosen if r[1] == max(c[1] for c in chosen)][-1]  # ties: the file's last
    assert now.iono["GPS"].tolist() == latest[2].tolist()
    assert now.iono_source["GPS"] == latest[3] and MERGED.split("/")[1] in latest[3]
    before = nav.at(gps[0] - 10**9)  # before any broadcast: the earliest one
    first = min((r for r in nav.iono_records if r[0] == "GPS"), key=lambda r: r[1])
    assert before.iono["GPS"].tolist() == first[2].tolist()


def test_a_damaged_record_is_skipped_by_its_line(tmp_path: Path) -> None:
    lines = ONE_OF_EACH.read_text().splitlines()
    k = lines.index("> EPH G01 LNAV") + 3
    lines[k] = lines[k][:23] + "   x.xx" + lines[k][30:]
    bad = tmp_path / "bad.rnx"
    bad.write_text("\n".join([*lines, "> XYZ G01 LNAV", "    2023"]) + "\n")
    nav = read_nav(bad)
    assert "EPH G LNAV" not in nav.counts and len(nav.kepler) == 3
    assert any(f"{bad}:{k + 1}:" in w and "field 8" in w for w in nav.warnings)  # its own line
    assert any("unknown record type '> XYZ G01 LNAV'" in w for w in nav.warnings)
    with pytest.raises(RinexError, match=rf"{bad.name}:{k + 1}: G01"):
        read_nav(bad, strict=True)


def test_every_record_of_the_merged_file_is_read_or_counted(data_dir: Path) -> None:
    path = data_dir / MERGED
    with gzip.open(path, "rt", encoding="latin-1") as f:
        markers = [ln for ln in f if ln.startswith(">")]
    nav = read_nav(path)
    assert not nav.warnings
    assert sum(nav.counts.values()) + sum(nav.skipped.values()) == len(markers) == 20398
    assert nav.counts["EPH G LNAV"] == 428 and nav.counts["EPH E FNAV"] == 2897
    assert nav.counts["EPH C CNV2"] == 926 and nav.skipped["EPH S SBAS"] == 9072
    assert len(nav.kepler) == 428 + 96 + 2943 + 2897 + 893 + 168 and len(nav.glonass) == 1240
    assert {k: len(v) for k, v in nav.modern.items()} == {
        "G CNAV": 334, "C CNV1": 634, "C CNV2": 926, "J CNAV": 98, "J CNV2": 98}  # fmt: skip


def _orbit_gap_m(
    kep_a: object, kep_b: object, dt_s: float = 600.0
) -> tuple[int, float, float]:  # pairs, max |dpos| (m), median |dclock| (m)
    from fgnss.gnss.ephemeris_types import KeplerEphemerides

    assert isinstance(kep_a, KeplerEphemerides) and isinstance(kep_b, KeplerEphemerides)
    t = kep_a.toc_ns + int(dt_s * 1e9)
    pa, _, ca = kepler_at(kep_a, np.arange(len(kep_a)), t, np.zeros(len(kep_a)))
    j = select_kepler(kep_b, kep_a.sys, kep_a.prn, t)
    ok = j >= 0
    pb, _, cb = kepler_at(kep_b, j[ok], t[ok], np.zeros(int(ok.sum())))
    d = np.linalg.norm(pa[ok] - pb, axis=1)
    return int(ok.sum()), float(d.max()), float(np.median(np.abs(ca[ok] - cb)) * 299792458.0)


def test_orbits_of_each_message_against_the_same_satellites_other(data_dir: Path) -> None:
    nav = read_nav(data_dir / MERGED)
    kep = nav.kepler
    # measured: G CNAV 2.58 m at most (LNAV toe 2 h apart), BeiDou/QZSS <= 0.16 m, FNAV 0.75 m
    limits = {"G CNAV": 3.5, "C CNV1": 0.5, "C CNV2": 0.5, "J CNAV": 0.5, "J CNV2": 0.5}
    for name, table in nav.modern.items():
        legacy = kep.take(np.flatnonzero(kep.sys == name[0]))
        n, gap, clock = _orbit_gap_m(table, legacy)
        assert n == len(table), name
        assert gap < limits[name] and clock < 0.5, (name, gap, clock)
    # without Adot and delta-n-dot the CNAV orbits are metres off: the terms are used
    cnav = nav.modern["G CNAV"]
    bare = cnav.take(np.arange(len(cnav)))
    bare.values["adot"] = np.zeros(len(cnav))
    bare.values["dndot"] = np.zeros(len(cnav))
    assert _orbit_gap_m(bare, kep.take(np.flatnonzero(kep.sys == "G")), 3600.0)[1] > 10.0
    codes = kep["codes"].astype(np.int64)
    fnav = kep.take(np.flatnonzero((kep.sys == "E") & ((codes & 0b010) != 0)))
    inav = kep.take(np.flatnonzero((kep.sys == "E") & ((codes & 0b101) != 0)))
    n, gap, clock = _orbit_gap_m(fnav, inav)
    assert n == len(fnav) and gap < 1.0 and clock < 0.5


def _rinex4_obs(rinex3: Path, out: Path) -> Path:
    """`rinex3`'s observations as a RINEX 4.00 file with 4.0x header records, Hatanaka + gzip."""
    import hatanaka

    rows = []
    for ln in rinex3.read_text().splitlines():
        if "RINEX VERSION / TYPE" in ln:
            ln = f"{'     4.00           OBSERVATION DATA    M':<60}RINEX VERSION / TYPE"
        if "END OF HEADER" in ln:
            rows += [
                f"{'https://doi.org/10.0000/example':<60}DOI",
                f"{'CC BY 4.0':<60}LICENSE OF USE",
                f"{'https://example.org/station-log':<60}STATION INFORMATION",
                f"{'G L1C':<60}SYS / PHASE SHIFT",
                f"{'    18    18  2185     7':<60}LEAP SECONDS",
            ]
        rows.append(ln)
    out.write_bytes(hatanaka.compress(("\n".join(rows) + "\n").encode()))
    return out


def test_a_drive_on_real_rinex4_ephemerides_solves_to_the_truth(
    data_dir: Path, tmp_path: Path
) -> None:
    import fgnss
    from fgnss.gnss.rinex import read_obs
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import load_scenario

    sc_file = tmp_path / "open.yaml"
    sc_file.write_text(
        "preset: static_busstop\nname: rinex4_open\nduration_s: 20.0\nlidar:\n  rate_hz: 1.0\n"
        "gnss:\n  start_gpst: '2023-03-12T10:00:00'\n  nlos: false\n"
    )
    nav4 = data_dir / MERGED
    d = tmp_path / "sim"
    simulate(load_scenario(sc_file), 3, d, nav=[nav4], progress=False)
    obs4 = _rinex4_obs(d / "rover.obs", tmp_path / "ROVR00XXX_R_20230711000_01M_01S_MO.crx.gz")
    obs = read_obs(obs4)
    assert obs.header.version == 4.0 and obs.n_epochs == 21
    res = fgnss.solve(obs4, nav=[nav4], methods=["wls-ef"], truth=d / "truth.csv")
    m = res.metrics["wls-ef"]
    assert m["n_solved"] == 21
    assert m["rmse_3d_m"] < 3.0  # measured 2.0 m (GPS + BeiDou, open sky)
    # the file's time-tagged Klobuchar is the one used, not the built-in defaults
    assert not any("built-in Klobuchar" in w for w in res.warnings)
