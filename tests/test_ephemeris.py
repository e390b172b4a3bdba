"""Broadcast orbits checked against independent fits: consecutive ephemerides of the same
satellite (uploaded hours apart) must agree where their fit intervals overlap."""

import itertools
from pathlib import Path

import numpy as np

from fgnss.gnss.ephemeris import select_kepler, ura_variance_m2
from fgnss.gnss.orbits import glonass_orbit, kepler_orbit
from fgnss.gnss.rinex_nav import read_nav, read_navs
from fgnss.gnss.time import NS_PER_S

REPO = Path(__file__).resolve().parent.parent


def _consecutive_pairs_max_diff(nav, sys: str, max_gap_s: float) -> tuple[float, int]:  # type: ignore[no-untyped-def]
    kep = nav.kepler
    worst, n = 0.0, 0
    for prn in np.unique(kep.prn[kep.sys == sys]):
        idx = np.flatnonzero((kep.sys == sys) & (kep.prn == prn) & (kep["svh"] == 0))
        idx = idx[np.argsort(kep.toe_ns[idx])]
        for a, b in itertools.pairwise(idx):
            gap = (kep.toe_ns[b] - kep.toe_ns[a]) / NS_PER_S
            if not 0 < gap <= max_gap_s:
                continue
            mid = kep.toe_ns[a] + (kep.toe_ns[b] - kep.toe_ns[a]) // 2
            pa, _ = kepler_orbit(kep, np.array([a]), np.array([(mid - kep.toe_ns[a]) / NS_PER_S]))
            pb, _ = kepler_orbit(kep, np.array([b]), np.array([(mid - kep.toe_ns[b]) / NS_PER_S]))
            worst = max(worst, float(np.linalg.norm(pa - pb)))
            n += 1
    return worst, n


def test_gps_consecutive_ephemerides_agree() -> None:
    worst, n = _consecutive_pairs_max_diff(
        read_nav(REPO / "datasets/geonet0759/07590920.05n"), "G", 7200
    )
    assert n > 50 and worst < 10.0
    r = np.linalg.norm(
        kepler_orbit(
            read_nav(REPO / "datasets/geonet0759/07590920.05n").kepler,
            np.array([0]),
            np.array([0.0]),
        )[0]
    )
    assert 26.0e6 < r < 27.0e6  # GPS orbit radius (a = 26,560 km, e < 0.02)


def test_beidou_meo_igso_geo_consecutive_ephemerides_agree(dataset) -> None:  # type: ignore[no-untyped-def]
    nav = read_navs([dataset("tst2019") / "hksc1180.19b"])
    kep = nav.kepler
    for geo_prns in ([1, 2, 3, 4, 5], [p for p in range(6, 40)]):
        sub = np.isin(kep.prn, geo_prns)
        part = type(nav)(kep.take(np.flatnonzero(sub)), nav.glonass)
        worst, n = _consecutive_pairs_max_diff(part, "C", 3600)
        assert n > 20 and worst < 10.0, (geo_prns[:2], worst)
    # GEO stays put over Asia: C01 at ~140 E, radius ~42,164 km
    i = np.flatnonzero(kep.prn == 1)[:1]
    p, _ = kepler_orbit(kep, i, np.array([0.0]))
    assert abs(np.linalg.norm(p) - 42.164e6) < 0.1e6
    assert abs(np.degrees(np.arctan2(p[0, 1], p[0, 0])) - 140.0) < 1.0


def test_ephemeris_selection_nearest_toe_and_validity() -> None:
    nav = read_nav(REPO / "datasets/geonet0759/07590920.05n")
    kep = nav.kepler
    g3 = np.flatnonzero((kep.sys == "G") & (kep.prn == 3))
    toes = np.sort(kep.toe_ns[g3])
    t = np.array([toes[0] + 3599 * NS_PER_S, toes[0] + 3601 * NS_PER_S, toes[-1] + 7300 * NS_PER_S])
    idx = select_kepler(kep, np.array(["G"] * 3), np.array([3, 3, 3]), t)
    assert kep.toe_ns[idx[0]] == toes[0] and kep.toe_ns[idx[1]] == toes[1]
    assert idx[2] == -1  # beyond the 2 h validity window


def test_ura_variance_table() -> None:
    np.testing.assert_allclose(
        ura_variance_m2([0.0, 2.0, 2.4, 3.0, 10000.0]), [2.4**2, 2.4**2, 2.4**2, 3.4**2, 6144.0**2]
    )


def test_glonass_rk4_round_trip_and_next_record(dataset) -> None:  # type: ignore[no-untyped-def]
    nav = read_nav(dataset("ubx") / "f9p_rawx_sfrbx.convbin.nav")
    glo = nav.glonass
    assert len(glo) >= 4
    idx = np.arange(len(glo))
    p_f, v_f = glonass_orbit(glo, idx, np.full(len(glo), 900.0))
    back = type(glo)(**{**glo.__dict__, "pos_m": p_f, "vel_mps": v_f})
    p_b, _ = glonass_orbit(back, idx, np.full(len(glo), -900.0))
    assert np.max(np.linalg.norm(p_b - glo.pos_m, axis=1)) < 0.01
    r = np.linalg.norm(p_f, axis=1)
    assert np.all((r > 25.4e6) & (r < 25.6e6))  # GLONASS orbit radius


def _galileo_table(toe_s: list[float], codes: list[int]):  # type: ignore[no-untyped-def]
    from fgnss.gnss.ephemeris_types import KEPLER_FIELDS, KeplerEphemerides

    n = len(toe_s)
    toe = (np.array(toe_s) * NS_PER_S).astype(np.int64)
    vals = {f: np.zeros(n) for f in KEPLER_FIELDS}
    vals["codes"] = np.array(codes, dtype=float)
    return KeplerEphemerides(
        sys=np.full(n, "E"), prn=np.full(n, 5, np.int16), toc_ns=toe, toe_ns=toe,
        line=np.arange(n, dtype=np.int32), values=vals,
    )  # fmt: skip


def test_galileo_selection_rtklib_rules() -> None:
    """RTKLIB 2.4.3 b34 seleph: I/NAV clock bit 9 needed, toe strictly before the epoch,
    |t - toe| <= 14400 s; the ICD mode takes the nearest toe of the matching message type."""
    kep = _galileo_table([1000.0, 1600.0, 2200.0, 2800.0], [513, 258, 513, 516])
    t = np.array([2199.0, 2200.0, 2201.0, 2800.0 + 14400.0, 2800.0 + 14401.0]) * NS_PER_S
    sys = np.full(t.size, "E")
    prn = np.full(t.size, 5)
    got = select_kepler(kep, sys, prn, t.astype(np.int64), None, rtklib=True)
    # 2199: 2200 lies after -> 1000 (1600 is F/NAV); 2200: toe == t is skipped -> 1000
    assert got.tolist() == [0, 0, 2, 3, -1]
    icd = select_kepler(kep, sys, prn, t.astype(np.int64), np.full(t.size, "inav"))
    assert icd[:3].tolist() == [2, 2, 2]


def test_galileo_sisa_variance_rtklib_truncation() -> None:
    from fgnss.gnss.ephemeris import galileo_sisa_variance_m2

    v = np.array([0.29, 0.5, 0.98, 1.96, 3.12, 3.6, -1.0, 7.0])
    rtk = np.sqrt(galileo_sisa_variance_m2(v, rtklib=True))
    # 0.29/0.01 = 28.9999...: index 28; 3.12 and 3.6: (int)(v - 2)/0.16 + 100 = 106 -> 2.96 m
    np.testing.assert_allclose(rtk, [0.28, 0.50, 0.98, 1.96, 2.96, 2.96, 500.0, 500.0], atol=1e-9)
    icd = np.sqrt(galileo_sisa_variance_m2(v))
    np.testing.assert_allclose(icd, [0.29, 0.5, 0.98, 1.96, 3.12, 3.6, 500.0, 500.0], atol=1e-12)


def test_first_record_index_by_transmission_time() -> None:
    from fgnss.gnss.ephemeris import first_record_index

    kep = _galileo_table([7200.0, 0.0, 3600.0], [513, 513, 513])
    kep.values["ttr_s"] = np.array([7000.0, -100.0 + 604800.0, 3500.0])  # last week's ttr
    kep.prn[2] = 6
    assert first_record_index(kep).tolist() == [1, 1, 2]


def test_rtklib_code_choice_per_file() -> None:
    from fgnss.gnss.obsdata import ObsHeader
    from fgnss.gnss.observables import rtklib_codes

    class Obs:  # only the header matters
        header = ObsHeader(
            version=3.04,
            system="M",
            obs_types={
                "G": ["C1W", "C1C", "C2W"],
                "R": ["C1P", "C1C"],
                "E": ["C1X", "C7Q", "C5Q"],
                "C": ["C7I", "C2X", "C1X", "C6I"],
                "J": ["C2L"],
            },
        )

    got = rtklib_codes(Obs(), ["G", "R", "E", "C", "J"])  # type: ignore[arg-type]
    assert got == {"G": ["C1C"], "R": ["C1C"], "E": ["C1X"], "C": ["C2X"], "J": []}
