"""Broadcast ephemerides: their sanity checks, selection and variances (no I/O; the orbits
they give are `fgnss.gnss.orbits`).

- Ephemeris selection: for every observation the record of that satellite whose toe is nearest
  the observation time, within the system's validity window; among equally near records the
  later one (the newer upload, i.e. the new IODE after a change). Galileo prefers the
  navigation message whose clock matches the signal (I/NAV for E1/E5b, F/NAV for E5a).
  With `rtklib=True` Galileo follows RTKLIB 2.4.3 b34's `seleph`: only I/NAV records (data
  source bit 9), only toe before the epoch, |t - toe| <= 14,400 s.
- Ephemeris variance: the URA table value at or above the broadcast URA (GPS, QZSS, BeiDou);
  Galileo SISA squared (RTKLIB: through its SISA index with its truncation); a record
  without a SISA (NAPA) gets 500 m. Above 300 m the satellite is not used (RTKLIB's
  `satexclude`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from fgnss.gnss.ephemeris_types import (
    KEPLER_FIELDS,
    GlonassEphemerides,
    KeplerEphemerides,
    NavData,
)
from fgnss.gnss.navmsg import sisa_m as sisa_of_index
from fgnss.gnss.time import NS_PER_S, SECONDS_PER_WEEK

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

# validity windows |t - toe| in s (RTKLIB 2.4.3 MAXDTOE*, + 1 s)
MAX_DTOE_S = {"G": 7201.0, "J": 7201.0, "E": 14400.0, "C": 21601.0, "R": 1801.0}
MAX_VAR_EPH_M2 = 300.0**2  # RTKLIB MAX_VAR_EPH: a larger ephemeris variance is not used
STD_GAL_NAPA_M = 500.0  # RTKLIB: Galileo "no accuracy prediction available"
GAL_INAV_CLOCK_BIT = 1 << 9  # RINEX data source: af0-af2, toc are for E5b,E1 (I/NAV)
_URA_M = np.array(
    [
        2.4,
        3.4,
        4.85,
        6.85,
        9.65,
        13.65,
        24.0,
        48.0,
        96.0,
        192.0,
        384.0,
        768.0,
        1536.0,
        3072.0,
        6144.0,
    ]
)


def sat_key(sys: npt.NDArray[np.str_], prn: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Integer key of (system letter, PRN)."""
    s = np.asarray(sys, dtype="<U1")
    codes = np.frombuffer(s.tobytes(), dtype=np.uint32).astype(np.int64)
    return codes * 1000 + np.asarray(prn, dtype=np.int64)


def ura_variance_m2(sva_m: npt.ArrayLike) -> FloatArray:
    """RTKLIB's ephemeris variance: the URA table value at or above the broadcast accuracy."""
    v = np.asarray(sva_m, dtype=np.float64)
    idx = np.searchsorted(_URA_M, v, side="left")
    out = np.where(idx < len(_URA_M), _URA_M[np.minimum(idx, len(_URA_M) - 1)], 6144.0)
    return np.asarray(out**2, dtype=np.float64)


MAX_TOE_TOC_S = 4 * 3600.0  # toe (from week + toes) and the record date (toc) agree within this
SQRTA_RANGE = (4000.0, 7000.0)  # sqrt(m): MEO to GEO orbits
GLO_RADIUS_M = (2.0e7, 3.0e7)  # GLONASS orbit radius (25,500 km)
GLO_MAX_SPEED_MPS = 5000.0


def check_ephemerides(nav: NavData) -> NavData:
    """`nav` without the records that cannot be right, each warned about with its file:line.

    Rejected: non-finite fields; sqrtA or eccentricity outside any GNSS orbit; a toe (week +
    toe seconds) more than 4 h from the record's own date (a week off by 1024 or 100, or a
    date edited a day off); GLONASS states off the orbit radius or speed. A system that loses
    every record is named.
    """
    warnings = list(nav.warnings)
    kep, glo = nav.kepler, nav.glonass
    why_k = np.full(len(kep), "", dtype=object)
    if len(kep):
        vals = np.stack([kep[f] for f in KEPLER_FIELDS], axis=1)
        bad = ~np.isfinite(vals)
        for i in np.flatnonzero(bad.any(axis=1)).tolist():
            names = [f for f, b in zip(KEPLER_FIELDS, bad[i], strict=True) if b]
            why_k[i] = f"non-finite {', '.join(names)}"
        sqrta, ecc = kep["sqrta"], kep["e"]
        with np.errstate(invalid="ignore"):
            off = (why_k == "") & ~((sqrta >= SQRTA_RANGE[0]) & (sqrta <= SQRTA_RANGE[1]))
            for i in np.flatnonzero(off).tolist():
                why_k[i] = f"sqrtA {sqrta[i]:g} is no GNSS orbit"
            off = (why_k == "") & ~((ecc >= 0.0) & (ecc < 0.5))
            for i in np.flatnonzero(off).tolist():
                why_k[i] = f"eccentricity {ecc[i]:g} out of range"
        d_s = (kep.toe_ns - kep.toc_ns).astype(np.float64) / NS_PER_S
        off = (why_k == "") & (np.abs(d_s) > MAX_TOE_TOC_S)
        for i in np.flatnonzero(off).tolist():
            why_k[i] = (
                f"week {int(kep['week'][i])} and toe {kep['toes'][i]:.0f} s put toe "
                f"{d_s[i] / 86400.0:+.2f} days from the record date"
            )
    why_g = np.full(len(glo), "", dtype=object)
    if len(glo):
        st = np.concatenate(
            [glo.pos_m, glo.vel_mps, glo.acc_mps2, glo.taun_s[:, None], glo.gamn[:, None]], axis=1
        )
        why_g[~np.all(np.isfinite(st), axis=1)] = "non-finite state or clock"
        r = np.linalg.norm(np.where(np.isfinite(glo.pos_m), glo.pos_m, 0.0), axis=1)
        v = np.linalg.norm(np.where(np.isfinite(glo.vel_mps), glo.vel_mps, 0.0), axis=1)
        off = (why_g == "") & ((r < GLO_RADIUS_M[0]) | (r > GLO_RADIUS_M[1]))
        why_g[off] = "position off the GLONASS orbit"
        why_g[(why_g == "") & (v > GLO_MAX_SPEED_MPS)] = "velocity out of range"
    if not (np.any(why_k != "") or np.any(why_g != "")):
        return nav
    before = nav.systems()
    for i in np.flatnonzero(why_k != "").tolist():
        warnings.append(
            f"{nav.where(str(kep.sys[i]), i)}: {kep.sys[i]}{int(kep.prn[i]):02d} ephemeris "
            f"rejected: {why_k[i]}"
        )
    for i in np.flatnonzero(why_g != "").tolist():
        warnings.append(
            f"{nav.where('R', i)}: R{int(glo.prn[i]):02d} ephemeris rejected: {why_g[i]}"
        )
    out = dataclasses.replace(
        nav,
        kepler=kep.take(np.flatnonzero(why_k == "")),
        glonass=glo.take(np.flatnonzero(why_g == "")),
        warnings=warnings,
    )
    for s in sorted(before - out.systems()):
        warnings.append(f"system {s}: every ephemeris record was rejected; it is not used")
    return out


def galileo_sisa_variance_m2(sisa_m: npt.ArrayLike, rtklib: bool = False) -> FloatArray:
    """Galileo ephemeris variance (m^2) from the broadcast SISA (m; < 0 or > 6: NAPA).

    `rtklib=True` reproduces RTKLIB 2.4.3: the value is turned back into a SISA index by
    `sisa_index()` (truncating division; above 2 m the integer part of value - 2 is divided
    by 0.16) and the variance is that index's value squared.
    """
    v = np.asarray(sisa_m, dtype=np.float64)
    napa = ~np.isfinite(v) | (v < 0.0) | (v > 6.0)
    if not rtklib:
        return np.asarray(np.where(napa, STD_GAL_NAPA_M**2, v**2), dtype=np.float64)
    with np.errstate(invalid="ignore"):  # RTKLIB's sisa_index(), truncations included
        idx = np.select(
            [v <= 0.5, v <= 1.0, v <= 2.0],
            [np.trunc(v / 0.01), np.trunc((v - 0.5) / 0.02) + 50, np.trunc((v - 1.0) / 0.04) + 75],
            np.trunc(np.trunc(v - 2.0) / 0.16 + 100),
        )
    idx = np.where(napa, 255, idx)
    std = np.array([sisa_of_index(int(i)) if i <= 125 else STD_GAL_NAPA_M for i in idx.ravel()])
    return np.asarray(std.reshape(v.shape) ** 2, dtype=np.float64)


def first_record_index(kep: KeplerEphemerides) -> IntArray:
    """For every record, the index of its satellite's first record in RTKLIB's order (sorted
    by transmission time, then toe): the record RTKLIB 2.4.3's `gettgd` takes the group
    delay from, whichever record is selected for the orbit."""
    n = len(kep)
    if n == 0:
        return np.zeros(0, dtype=np.intp)
    key = sat_key(kep.sys, kep.prn)
    week_start = (kep.toe_ns // (SECONDS_PER_WEEK * NS_PER_S)) * SECONDS_PER_WEEK
    ttr = week_start + kep["ttr_s"]
    toe_s = kep.toe_ns.astype(np.float64) / NS_PER_S
    ttr = np.where(ttr - toe_s > SECONDS_PER_WEEK / 2, ttr - SECONDS_PER_WEEK, ttr)
    ttr = np.where(toe_s - ttr > SECONDS_PER_WEEK / 2, ttr + SECONDS_PER_WEEK, ttr)
    order = np.lexsort((np.arange(n), toe_s, ttr, key))
    ks = key[order]
    starts = np.flatnonzero(np.concatenate([[True], ks[1:] != ks[:-1]]))
    first_of_sorted = order[starts[np.searchsorted(starts, np.arange(n), side="right") - 1]]
    out = np.empty(n, dtype=np.intp)
    out[order] = first_of_sorted
    return out


def _latest_before(
    key_e: npt.NDArray[np.int64],
    t_e_s: FloatArray,
    key_o: npt.NDArray[np.int64],
    t_o_s: FloatArray,
    max_dt_s: float,
) -> IntArray:
    """Index of the record of the same key with the latest time strictly before the
    observation's, within `max_dt_s`; -1 if none (RTKLIB's Galileo rule)."""
    n_o = key_o.shape[0]
    if key_e.shape[0] == 0 or n_o == 0:
        return np.full(n_o, -1, dtype=np.intp)
    order = np.lexsort((np.arange(key_e.shape[0]), t_e_s, key_e))
    comb_e = key_e[order].astype(np.float64) * 4.0e9 + t_e_s[order]
    comb_o = key_o.astype(np.float64) * 4.0e9 + t_o_s
    j = np.searchsorted(comb_e, comb_o, side="left") - 1
    jc = np.maximum(j, 0)
    ok = (j >= 0) & (key_e[order][jc] == key_o) & (t_o_s - t_e_s[order][jc] <= max_dt_s)
    return np.where(ok, order[jc], -1).astype(np.intp)


def _nearest(
    key_e: npt.NDArray[np.int64],
    t_e_s: FloatArray,
    order_tiebreak: FloatArray,
    key_o: npt.NDArray[np.int64],
    t_o_s: FloatArray,
    max_dt_s: FloatArray,
) -> IntArray:
    """Index of the record of the same key nearest in time (later wins ties), -1 if none."""
    n_o = key_o.shape[0]
    if key_e.shape[0] == 0 or n_o == 0:
        return np.full(n_o, -1, dtype=np.intp)
    order = np.lexsort((order_tiebreak, t_e_s, key_e))
    ks, ts = key_e[order], t_e_s[order]
    # sort key (key, time) as one float: times are < 2^31 s, keys < 2^21
    comb_e = ks.astype(np.float64) * 4.0e9 + ts
    comb_o = key_o.astype(np.float64) * 4.0e9 + t_o_s
    lo = np.searchsorted(comb_e, comb_o, side="right") - 1
    hi = np.searchsorted(comb_e, comb_o, side="right")
    hi_c = np.minimum(hi, len(ks) - 1)
    hi = np.searchsorted(comb_e, comb_e[hi_c], side="right") - 1  # last of equal-time records
    lo_c = np.maximum(lo, 0)
    ok_lo = (lo >= 0) & (ks[lo_c] == key_o)
    ok_hi = (hi >= 0) & (hi < len(ks)) & (ks[np.clip(hi, 0, len(ks) - 1)] == key_o)
    hi_c = np.clip(hi, 0, len(ks) - 1)
    d_lo = np.where(ok_lo, np.abs(t_o_s - ts[lo_c]), np.inf)
    d_hi = np.where(ok_hi, np.abs(ts[hi_c] - t_o_s), np.inf)
    best = np.where(d_hi <= d_lo, hi_c, lo_c)
    d = np.minimum(d_lo, d_hi)
    return np.where(d <= max_dt_s, order[best], -1).astype(np.intp)


def select_kepler(
    kep: KeplerEphemerides,
    sys: npt.NDArray[np.str_],
    prn: npt.ArrayLike,
    t_ns: npt.NDArray[np.int64],
    galileo_nav: npt.NDArray[np.str_] | None = None,
    rtklib: bool = False,
) -> IntArray:
    """Ephemeris index per observation (-1 when none is valid).

    `galileo_nav` ("inav"/"fnav" per observation) picks the Galileo message type first; the
    other type is the fallback. `rtklib=True`: Galileo only from I/NAV records whose toe lies
    before the epoch (RTKLIB 2.4.3 b34).
    """
    key_o = sat_key(sys, prn)
    t_o = t_ns.astype(np.float64) / NS_PER_S
    max_o = np.full(len(sys), 7201.0)
    for s in "GJECR":
        max_o[sys == s] = MAX_DTOE_S.get(s, 7201.0)
    key_e = sat_key(kep.sys, kep.prn)
    t_e = kep.toe_ns.astype(np.float64) / NS_PER_S
    tie = kep["ttr_s"] + 0.0
    idx = _nearest(key_e, t_e, tie, key_o, t_o, max_o)
    if rtklib and np.any(sys == "E"):
        want = sys == "E"
        sub = np.flatnonzero(
            (kep.sys == "E") & ((kep["codes"].astype(np.int64) & GAL_INAV_CLOCK_BIT) != 0)
        )
        got = _latest_before(key_e[sub], t_e[sub], key_o[want], t_o[want], MAX_DTOE_S["E"])
        idx[want] = sub[got] if sub.size else -1
        idx[np.flatnonzero(want)[got < 0]] = -1
        return idx
    if galileo_nav is not None and np.any(sys == "E"):
        src = kep["codes"].astype(np.int64)
        is_inav = (kep.sys == "E") & ((src & 0b101) != 0)
        is_fnav = (kep.sys == "E") & ((src & 0b010) != 0)
        for kind, mask_e in (("inav", is_inav), ("fnav", is_fnav)):
            want = (sys == "E") & (galileo_nav == kind)
            if not np.any(want) or not np.any(mask_e):
                continue
            sub = np.flatnonzero(mask_e)
            got = _nearest(key_e[sub], t_e[sub], tie[sub], key_o[want], t_o[want], max_o[want])
            idx_w = idx[want]
            idx_w[got >= 0] = sub[got[got >= 0]]
            idx[want] = idx_w
    return idx


def select_glonass(
    glo: GlonassEphemerides, prn: npt.ArrayLike, t_ns: npt.NDArray[np.int64]
) -> IntArray:
    """GLONASS ephemeris index per observation (-1 when none within 30 min)."""
    p = np.asarray(prn, dtype=np.int64)
    t_o = t_ns.astype(np.float64) / NS_PER_S
    return _nearest(
        glo.prn.astype(np.int64),
        glo.toe_ns.astype(np.float64) / NS_PER_S,
        np.zeros(len(glo)),
        p,
        t_o,
        np.full(p.shape[0], MAX_DTOE_S["R"]),
    )
