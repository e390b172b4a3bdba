"""Synthetic broadcast ephemerides: GPS (6 planes) and BeiDou (MEO Walker 24/3/1, IGSO over
118 E, GEO at the BDS-2 slots), as KeplerEphemerides that the RINEX writer and the orbit code
share, so the simulator's satellites are exactly those of its `rover.nav`."""

from __future__ import annotations

import numpy as np

from fgnss.gnss.constants import MU_BDS_M3PS2, OMGE_BDS_RADPS
from fgnss.gnss.ephemeris_types import KEPLER_FIELDS, KeplerEphemerides
from fgnss.gnss.time import BDT_MINUS_GPST_S, NS_PER_S, week_tow

# Klobuchar coefficients as broadcast on 2019-04-28 (HK SatRef hksc1180.19n / .19b)
IONO_GPS = np.array(
    [9.3132e-09, 1.4901e-08, -5.9605e-08, -1.1921e-07, 8.8064e04, 4.9152e04, -1.3107e05, -3.2768e05]
)
IONO_BDS = np.array(
    [9.3132e-09, 8.9407e-08, -1.0133e-06, 2.0862e-06, 1.2493e05, -6.8813e05, 6.8813e06, -7.4056e06]
)
GEO_LON_DEG = {1: 140.0, 2: 80.0, 3: 110.5, 4: 160.0, 5: 58.75}


def synthetic_constellation(start_ns: int, seed: int, systems: list[str]) -> KeplerEphemerides:
    """One ephemeris per satellite, toe at the hour nearest the start."""
    rng = np.random.default_rng(seed + 7)
    hour = 3600 * NS_PER_S
    toe_ns = int(round(start_ns / hour) * hour)
    rows: list[tuple[str, int, dict[str, float]]] = []

    def common(
        sys: str, sqrta: float, e: float, i0: float, omg0: float, m0: float, omg: float, omgd: float
    ) -> dict[str, float]:
        return {
            "af0": rng.uniform(-4e-4, 4e-4),
            "af1": rng.uniform(-5e-12, 5e-12),
            "af2": 0.0,
            "iode": float(rng.integers(1, 250)),
            "crs": rng.uniform(-60, 60),
            "deln": rng.uniform(3e-9, 5e-9) if sqrta < 6000 else 0.0,
            "m0": m0,
            "cuc": rng.uniform(-5e-6, 5e-6),
            "e": e,
            "cus": rng.uniform(-5e-6, 5e-6),
            "sqrta": sqrta,
            "cic": rng.uniform(-1e-7, 1e-7),
            "omg0": omg0,
            "cis": rng.uniform(-1e-7, 1e-7),
            "i0": i0,
            "crc": rng.uniform(-250, 250),
            "omg": omg,
            "omgd": omgd,
            "idot": rng.uniform(-3e-10, 3e-10),
            "codes": 1.0,
            "l2p": 0.0,
            "sva_m": 2.0,
            "svh": 0.0,
            "tgd1_s": rng.uniform(-1e-8, 1e-8),
            "tgd2_s": rng.uniform(-1e-8, 1e-8),
            "ttr_s": 0.0,
            "fit": 4.0,
        }

    gw, gtow = week_tow(toe_ns)
    if "G" in systems:
        prn = 1
        for plane in range(6):
            for slot in range(5 if plane % 2 == 0 else 4):
                v = common(
                    "G",
                    np.sqrt(26559.7e3),
                    rng.uniform(0.002, 0.015),
                    np.radians(55.0 + rng.uniform(-1, 1)),
                    np.radians(plane * 60.0 + rng.uniform(-3, 3)),
                    np.radians(slot * 360.0 / (5 if plane % 2 == 0 else 4) + plane * 17.0),
                    rng.uniform(-np.pi, np.pi),
                    -8.0e-9,
                )
                v["week"], v["toes"] = float(gw), float(gtow)
                v["tgd2_s"] = v["iode"]  # IODC
                rows.append(("G", prn, v))
                prn += 1
    if "C" in systems:
        bw, btow = week_tow(toe_ns + BDT_MINUS_GPST_S * NS_PER_S)
        bdt_week, toes = float(bw - 1356), float(btow)
        a_geo = (MU_BDS_M3PS2 / OMGE_BDS_RADPS**2) ** (1.0 / 3.0)  # mean motion = Earth rotation
        for prn, lon in GEO_LON_DEG.items():
            # elements in the BDS GEO frame (inclined by 5 deg about X): node on that frame's
            # -X axis at every tk, so the -5 deg rotation makes the orbit equatorial
            v = common(
                "C",
                np.sqrt(a_geo),
                0.0002,
                np.radians(5.0),
                OMGE_BDS_RADPS * toes + np.pi,
                np.radians(lon) + np.pi,
                0.0,
                0.0,
            )
            v["deln"] = 0.0
            v["week"], v["toes"] = bdt_week, toes
            rows.append(("C", prn, v))
        for k in range(5):  # IGSO C06-C10, ground track crossing the equator at ~118 E
            lon_node = np.radians(118.0 + rng.uniform(-3, 3))
            v = common(
                "C",
                np.sqrt(42164.2e3),
                0.003,
                np.radians(55.0),
                lon_node + OMGE_BDS_RADPS * toes,
                np.radians(k * 72.0),
                0.0,
                0.0,
            )
            v["week"], v["toes"] = bdt_week, toes
            rows.append(("C", 6 + k, v))
        for k in range(24):  # MEO Walker 24/3/1 from C11
            plane, slot = divmod(k, 8)
            v = common(
                "C",
                np.sqrt(27906.1e3),
                rng.uniform(0.0005, 0.003),
                np.radians(55.0),
                np.radians(plane * 120.0),
                np.radians(slot * 45.0 + plane * 15.0),
                rng.uniform(-np.pi, np.pi),
                -7.0e-9,
            )
            v["week"], v["toes"] = bdt_week, toes
            rows.append(("C", 11 + k, v))
    n = len(rows)
    values = {
        f: np.array([r[2].get(f, 0.0) for r in rows], dtype=np.float64) for f in KEPLER_FIELDS
    }
    return KeplerEphemerides(
        sys=np.array([r[0] for r in rows], dtype="<U1"),
        prn=np.array([r[1] for r in rows], dtype=np.int16),
        toc_ns=np.full(n, toe_ns, dtype=np.int64),
        toe_ns=np.full(n, toe_ns, dtype=np.int64),
        line=np.zeros(n, dtype=np.int32),
        values=values,
    )
