"""Satellite positions, velocities and clocks from the selected broadcast records,
vectorised over all observations of a drive (no I/O).

- GPS/QZSS per IS-GPS-200 (20.3.3.4.3), Galileo per the OS SIS ICD (5.1.1), BeiDou per the
  BDS ICD B1I (5.2.4.12) including the GEO transform (a -5 deg rotation about X, then Earth
  rotation), GLONASS by 4th-order Runge-Kutta integration of the broadcast state vector with
  J2 and the luni-solar accelerations held constant (GLONASS ICD A.3.1.2).
- Satellite clock: polynomial plus the relativistic term -2 sqrt(mu A) e sin(E) / c^2. Group
  delays (TGD/BGD) are signal dependent and applied by the measurement model.
- Transmit time: t_tx = t_rx - P/c - dt_sv, with dt_sv iterated on the clock polynomial
  (as RTKLIB's satposs/eph2clk); the geometric light-time is iterated in the solver through
  the Sagnac-corrected range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.gnss.constants import (
    CLIGHT_MPS,
    J2_GLO,
    MU_BDS_M3PS2,
    MU_GAL_M3PS2,
    MU_GLO_M3PS2,
    MU_GPS_M3PS2,
    OMGE_BDS_RADPS,
    OMGE_GLO_RADPS,
    OMGE_GPS_RADPS,
    RE_GLO_M,
)
from fgnss.gnss.ephemeris import (
    galileo_sisa_variance_m2,
    select_glonass,
    select_kepler,
    ura_variance_m2,
)
from fgnss.gnss.ephemeris_types import GlonassEphemerides, KeplerEphemerides, NavData
from fgnss.gnss.time import NS_PER_S

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

_GLO_EPH_STD_M = 5.0  # GLONASS ephemeris error std (RTKLIB)
_KEPLER_TOL = 1e-13
_KEPLER_MAX_ITER = 30
_SIN_M5 = np.sin(np.radians(-5.0))
_COS_M5 = np.cos(np.radians(-5.0))
_GLO_STEP_S = 60.0


def _system_constants(sys: npt.NDArray[np.str_]) -> tuple[FloatArray, FloatArray]:
    mu = np.where(sys == "E", MU_GAL_M3PS2, np.where(sys == "C", MU_BDS_M3PS2, MU_GPS_M3PS2))
    omge = np.where(sys == "C", OMGE_BDS_RADPS, OMGE_GPS_RADPS)
    return mu.astype(np.float64), omge.astype(np.float64)


def is_bds_geo(sys: npt.NDArray[np.str_], prn: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """BeiDou GEO satellites: C01-C05 and C59-C63."""
    p = np.asarray(prn)
    return (sys == "C") & ((p <= 5) | (p >= 59))


def kepler_orbit(
    kep: KeplerEphemerides, idx: IntArray, tk_s: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """ECEF positions (n, 3) in m at `tk_s` seconds from toe, and sin(E) (for relativity).

    Records of the CNAV family (GPS/QZSS CNAV, CNAV-2; BeiDou B-CNAV1/2) carry `adot`
    (m/s) and `dndot` (rad/s^2): A_k = A_0 + Adot t_k, n_A = n_0 + dn_0 + dndot t_k / 2
    (IS-GPS-200 30.3.3.1.3, BDS-SIS-ICD-B1C 7.8.2); the legacy records have neither.
    """
    v = kep.values
    sys = kep.sys[idx]
    mu, omge = _system_constants(sys)
    a = v["sqrta"][idx] ** 2
    e = v["e"][idx]
    dn = v["deln"][idx]
    n0 = np.sqrt(mu / a**3)
    if "adot" in v:
        dn = dn + 0.5 * v["dndot"][idx] * tk_s
        a = a + v["adot"][idx] * tk_s
    m = v["m0"][idx] + (n0 + dn) * tk_s
    ecc = m.copy()
    for _ in range(_KEPLER_MAX_ITER):
        d = (ecc - e * np.sin(ecc) - m) / (1.0 - e * np.cos(ecc))
        ecc -= d
        if np.all(np.abs(d) <= _KEPLER_TOL):
            break
    sin_e, cos_e = np.sin(ecc), np.cos(ecc)
    u = np.arctan2(np.sqrt(1.0 - e * e) * sin_e, cos_e - e) + v["omg"][idx]
    r = a * (1.0 - e * cos_e)
    inc = v["i0"][idx] + v["idot"][idx] * tk_s
    s2u, c2u = np.sin(2.0 * u), np.cos(2.0 * u)
    u = u + v["cus"][idx] * s2u + v["cuc"][idx] * c2u
    r = r + v["crs"][idx] * s2u + v["crc"][idx] * c2u
    inc = inc + v["cis"][idx] * s2u + v["cic"][idx] * c2u
    x, y = r * np.cos(u), r * np.sin(u)
    cos_i, sin_i = np.cos(inc), np.sin(inc)
    toes = v["toes"][idx]
    geo = is_bds_geo(sys, kep.prn[idx])
    om = np.where(
        geo,
        v["omg0"][idx] + v["omgd"][idx] * tk_s - omge * toes,
        v["omg0"][idx] + (v["omgd"][idx] - omge) * tk_s - omge * toes,
    )
    so, co = np.sin(om), np.cos(om)
    xg = x * co - y * cos_i * so
    yg = x * so + y * cos_i * co
    zg = y * sin_i
    pos = np.stack([xg, yg, zg], axis=-1)
    if np.any(geo):
        # BDS GEO: orbit elements are in an inertial-like frame; rotate by -5 deg about X,
        # then by the Earth rotation angle omge * tk about Z (BDS ICD 5.2.4.12)
        sw, cw = np.sin(omge[geo] * tk_s[geo]), np.cos(omge[geo] * tk_s[geo])
        xg_, yg_, zg_ = xg[geo], yg[geo], zg[geo]
        pos[geo, 0] = xg_ * cw + yg_ * sw * _COS_M5 + zg_ * sw * _SIN_M5
        pos[geo, 1] = -xg_ * sw + yg_ * cw * _COS_M5 + zg_ * cw * _SIN_M5
        pos[geo, 2] = -yg_ * _SIN_M5 + zg_ * _COS_M5
    return pos, sin_e


@dataclass
class SatStates:
    """Satellite states at signal transmission, one row per observation.

    `dts_s` is the satellite clock offset including the relativistic term but no group delay;
    `ok` is False where no valid ephemeris exists (then `reason` says why).
    """

    x_sv_ecef_m: FloatArray
    v_sv_ecef_mps: FloatArray
    dts_s: FloatArray
    var_eph_m2: FloatArray
    svh: FloatArray
    eph_index: IntArray  # into nav.kepler (or nav.glonass for GLONASS rows)
    ok: npt.NDArray[np.bool_]
    reason: npt.NDArray[np.str_]


def kepler_at(
    kep: KeplerEphemerides, idx: IntArray, t_ns: npt.NDArray[np.int64], dt_s: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position (n, 3), velocity (n, 3) and clock (s, with relativity) at GPST t_ns + dt_s."""
    v = kep.values
    tk_toc = (t_ns - kep.toc_ns[idx]).astype(np.float64) / NS_PER_S + dt_s
    tk_toe = (t_ns - kep.toe_ns[idx]).astype(np.float64) / NS_PER_S + dt_s
    pos, sin_e = kepler_orbit(kep, idx, tk_toe)
    dt_vel = 1e-3
    pos2, _ = kepler_orbit(kep, idx, tk_toe + dt_vel)
    mu, _ = _system_constants(kep.sys[idx])
    a = v["sqrta"][idx] ** 2
    dts = v["af0"][idx] + v["af1"][idx] * tk_toc + v["af2"][idx] * tk_toc**2
    dts = dts - 2.0 * np.sqrt(mu * a) * v["e"][idx] * sin_e / CLIGHT_MPS**2
    return pos, (pos2 - pos) / dt_vel, dts


def _kepler_states(
    kep: KeplerEphemerides, idx: IntArray, t_rx_ns: npt.NDArray[np.int64], pr_m: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    v = kep.values
    tau = pr_m / CLIGHT_MPS
    ts = (t_rx_ns - kep.toc_ns[idx]).astype(np.float64) / NS_PER_S - tau
    af0, af1, af2 = v["af0"][idx], v["af1"][idx], v["af2"][idx]
    t = ts.copy()
    for _ in range(2):
        t = ts - (af0 + af1 * t + af2 * t * t)
    dt_poly = af0 + af1 * t + af2 * t * t
    return kepler_at(kep, idx, t_rx_ns, -tau - dt_poly)


def _glonass_deriv(x: FloatArray, acc: FloatArray) -> FloatArray:
    r2 = np.sum(x[:, :3] ** 2, axis=1)
    r = np.sqrt(r2)
    r3 = r2 * r
    a = 1.5 * J2_GLO * MU_GLO_M3PS2 * RE_GLO_M**2 / (r2 * r3)
    b = 5.0 * x[:, 2] ** 2 / r2
    c = -MU_GLO_M3PS2 / r3 - a * (1.0 - b)
    w2 = OMGE_GLO_RADPS**2
    out = np.empty_like(x)
    out[:, :3] = x[:, 3:]
    out[:, 3] = (c + w2) * x[:, 0] + 2.0 * OMGE_GLO_RADPS * x[:, 4] + acc[:, 0]
    out[:, 4] = (c + w2) * x[:, 1] - 2.0 * OMGE_GLO_RADPS * x[:, 3] + acc[:, 1]
    out[:, 5] = (c - 2.0 * a) * x[:, 2] + acc[:, 2]
    return out


def glonass_orbit(
    glo: GlonassEphemerides, idx: IntArray, tk_s: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """PZ-90 ECEF position (n, 3) and velocity (n, 3) at tk_s seconds from toe (RK4, 60 s)."""
    x = np.concatenate([glo.pos_m[idx], glo.vel_mps[idx]], axis=1)
    acc = glo.acc_mps2[idx]
    rem = tk_s.astype(np.float64).copy()
    while np.any(np.abs(rem) > 1e-9):
        h = np.clip(rem, -_GLO_STEP_S, _GLO_STEP_S)[:, None]
        k1 = _glonass_deriv(x, acc)
        k2 = _glonass_deriv(x + k1 * h / 2.0, acc)
        k3 = _glonass_deriv(x + k2 * h / 2.0, acc)
        k4 = _glonass_deriv(x + k3 * h, acc)
        x = x + (k1 + 2.0 * k2 + 2.0 * k3 + k4) * h / 6.0
        rem = rem - h[:, 0]
    return x[:, :3], x[:, 3:]


def _glonass_states(
    glo: GlonassEphemerides, idx: IntArray, t_rx_ns: npt.NDArray[np.int64], pr_m: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    tau = pr_m / CLIGHT_MPS
    ts = (t_rx_ns - glo.toe_ns[idx]).astype(np.float64) / NS_PER_S - tau
    taun, gamn = glo.taun_s[idx], glo.gamn[idx]
    t = ts.copy()
    for _ in range(2):
        t = ts - (-taun + gamn * t)
    tk = ts - (-taun + gamn * t)
    pos, vel = glonass_orbit(glo, idx, tk)
    return pos, vel, -taun + gamn * tk


def satellite_states(
    nav: NavData,
    sys: npt.NDArray[np.str_],
    prn: npt.ArrayLike,
    t_rx_ns: npt.NDArray[np.int64],
    pr_m: FloatArray,
    galileo_nav: npt.NDArray[np.str_] | None = None,
    rtklib: bool = False,
) -> SatStates:
    """Satellite position, velocity and clock at transmission for every observation
    (`rtklib`: RTKLIB 2.4.3's Galileo selection and SISA variance)."""
    n = sys.shape[0]
    prn_a = np.asarray(prn, dtype=np.int64)
    pos = np.full((n, 3), np.nan)
    vel = np.full((n, 3), np.nan)
    dts = np.full(n, np.nan)
    var = np.full(n, np.nan)
    svh = np.zeros(n)
    eph_idx = np.full(n, -1, dtype=np.intp)
    reason = np.full(n, "", dtype="<U16")
    has_pr = np.isfinite(pr_m) & (pr_m > 0)
    reason[~has_pr] = "no_pseudorange"
    is_glo = sys == "R"
    kmask = ~is_glo & has_pr
    if np.any(kmask):
        k = np.flatnonzero(kmask)
        idx = select_kepler(
            nav.kepler,
            sys[k],
            prn_a[k],
            t_rx_ns[k],
            None if galileo_nav is None else galileo_nav[k],
            rtklib,
        )
        good = idx >= 0
        kk, ii = k[good], idx[good]
        if kk.size:
            p, vv, d = _kepler_states(nav.kepler, ii, t_rx_ns[kk], pr_m[kk])
            pos[kk], vel[kk], dts[kk] = p, vv, d
            sva = nav.kepler["sva_m"][ii]
            gal = nav.kepler.sys[ii] == "E"
            var[kk] = np.where(
                gal, galileo_sisa_variance_m2(sva, rtklib), ura_variance_m2(np.where(gal, 0, sva))
            )
            svh[kk] = nav.kepler["svh"][ii]
            eph_idx[kk] = ii
        reason[k[~good]] = "no_ephemeris"
    gmask = is_glo & has_pr
    if np.any(gmask):
        g = np.flatnonzero(gmask)
        idx = select_glonass(nav.glonass, prn_a[g], t_rx_ns[g])
        good = idx >= 0
        gg, ii = g[good], idx[good]
        if gg.size:
            p, vv, d = _glonass_states(nav.glonass, ii, t_rx_ns[gg], pr_m[gg])
            pos[gg], vel[gg], dts[gg] = p, vv, d
            var[gg] = _GLO_EPH_STD_M**2
            svh[gg] = nav.glonass.svh[ii]
            eph_idx[gg] = ii
        reason[g[~good]] = "no_ephemeris"
    ok = (eph_idx >= 0) & np.all(np.isfinite(pos), axis=1)
    return SatStates(pos, vel, dts, var, svh, eph_idx, ok, reason)
