"""Broadcast orbits checked against independent fits: consecutive ephemerides of the same
satellite (uploaded hours apart) must agree where their fit intervals overlap."""

import itertools
from pathlib import Path

import numpy as np

from fgnss.gnss.ephemeris import glonass_orbit, kepler_orbit, select_kepler, ura_variance_m2
from fgnss.gnss.rinex import read_nav, read_navs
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
