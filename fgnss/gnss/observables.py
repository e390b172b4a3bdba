"""The single-point measurement model's inputs, prepared once per drive.

`prepare_epochs` selects one signal per satellite (configurable code priority per system),
computes satellite states at transmission, applies the satellite clock and the signal's
group delay, marks unusable observations with a reason, and lays everything out as padded
(epoch x slot) arrays that the batched solvers and the factor graph consume.

Choices where RTKLIB 2.4.3 departs from the ICDs (`gnss.compat: rtklib` follows RTKLIB):
- BeiDou ionosphere: the ICD uses the BeiDou Klobuchar form with the BDSA/BDSB coefficients;
  RTKLIB uses the GPS model and coefficients scaled by (f_L1/f_B1)^2.
- Galileo E1 group delay: the ICD pairs BGD(E1,E5b) with I/NAV clocks; RTKLIB always uses
  BGD(E1,E5a).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import GnssConfig
from fgnss.errors import NavigationError
from fgnss.gnss import constants as k
from fgnss.gnss.ephemeris import satellite_states
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.rinex import ObsData
from fgnss.gnss.time import week_tow

FloatArray = npt.NDArray[np.float64]

IONO_GPS = 0
IONO_BDS = 1


@dataclass
class SignalTable:
    """One selected signal per observation row (flat, same rows as ObsData)."""

    code: npt.NDArray[np.str_]
    pr_m: FloatArray
    cn0_dbhz: FloatArray
    doppler_hz: FloatArray
    carrier_cyc: FloatArray
    freq_hz: FloatArray


def _companion(code: str, kind: str) -> str:
    """'C1C' -> 'S1C'; RINEX 2 'C1'/'P1' -> 'S1'."""
    if len(code) == 2:
        return kind + code[1]
    return kind + code[1:]


def _band_freq_hz(sys: str, code: str, glo_k: FloatArray) -> FloatArray | float:
    band = code[1]
    attr = code[2] if len(code) > 2 else ""
    if sys in ("G", "J"):
        return {"1": k.FREQ_L1_HZ, "2": k.FREQ_L2_HZ, "5": k.FREQ_L5_HZ, "6": k.FREQ_E6_HZ}.get(
            band, np.nan
        )
    if sys == "E":
        return {
            "1": k.FREQ_L1_HZ,
            "5": k.FREQ_L5_HZ,
            "7": k.FREQ_E5B_HZ,
            "6": k.FREQ_E6_HZ,
            "8": 1191.795e6,
        }.get(band, np.nan)
    if sys == "C":
        if band == "1":  # RINEX 3.02 writes B1I as C1I; B1C is C1D/C1P/C1X in 3.04
            return k.FREQ_B1I_HZ if attr in ("I", "Q", "") else k.FREQ_L1_HZ
        return {
            "2": k.FREQ_B1I_HZ,
            "7": k.FREQ_E5B_HZ,
            "6": k.FREQ_B3I_HZ,
            "5": k.FREQ_L5_HZ,
            "8": 1191.795e6,
        }.get(band, np.nan)
    if sys == "R":
        if band == "1":
            return k.FREQ_G1_HZ + glo_k * k.FREQ_G1_STEP_HZ
        if band == "2":
            return k.FREQ_G2_HZ + glo_k * k.FREQ_G2_STEP_HZ
        return 1202.025e6 if band == "3" else np.nan
    return np.nan


def select_signals(obs: ObsData, codes: dict[str, list[str]], glo_k: FloatArray) -> SignalTable:
    """Pick per row the first code of the system's priority list that has a pseudorange."""
    n = obs.values.shape[0]
    out = SignalTable(
        code=np.full(n, "", dtype="<U3"),
        pr_m=np.full(n, np.nan),
        cn0_dbhz=np.full(n, np.nan),
        doppler_hz=np.full(n, np.nan),
        carrier_cyc=np.full(n, np.nan),
        freq_hz=np.full(n, np.nan),
    )
    for sys, prio in codes.items():
        rows = obs.sat_sys == sys
        if not np.any(rows):
            continue
        for code in prio:
            if code not in obs.types:
                continue
            pr = obs.column(code)
            take = rows & (out.code == "") & np.isfinite(pr) & (pr != 0)
            if not np.any(take):
                continue
            out.code[take] = code
            out.pr_m[take] = pr[take]
            out.cn0_dbhz[take] = obs.column(_companion(code, "S"))[take]
            out.doppler_hz[take] = obs.column(_companion(code, "D"))[take]
            out.carrier_cyc[take] = obs.column(_companion(code, "L"))[take]
            f = _band_freq_hz(sys, code, glo_k)
            out.freq_hz[take] = f[take] if isinstance(f, np.ndarray) else f
    return out


def _glonass_channels(obs: ObsData, nav: NavData) -> FloatArray:
    kk = np.zeros(obs.values.shape[0])
    slots = dict(obs.header.glonass_slots)
    for prn, fn in zip(nav.glonass.prn, nav.glonass.freq_num, strict=True):
        slots.setdefault(int(prn), int(fn))
    is_r = obs.sat_sys == "R"
    if np.any(is_r):
        kk[is_r] = [slots.get(int(p), np.nan) for p in obs.sat_prn[is_r]]
    return kk


@dataclass
class EpochBatch:
    """Padded per-epoch arrays (E epochs x S slots) of the single-point measurement model.

    `pr_corr_m` = P + c dt_sv - c TGD_signal: the pseudorange with satellite clock and group
    delay applied, so that pr_corr = |x_sv - x| + sagnac + c dt_rx[sys] + I + T + noise.
    """

    t_ns: npt.NDArray[np.int64]
    week: npt.NDArray[np.int64]
    tow_s: FloatArray
    valid: npt.NDArray[np.bool_]
    reason: npt.NDArray[np.str_]
    sys: npt.NDArray[np.str_]
    prn: npt.NDArray[np.int16]
    code: npt.NDArray[np.str_]
    clock_col: npt.NDArray[np.intp]
    pr_corr_m: FloatArray
    pr_m: FloatArray
    x_sv_ecef_m: FloatArray
    v_sv_ecef_mps: FloatArray
    cn0_dbhz: FloatArray
    doppler_hz: FloatArray
    freq_hz: FloatArray
    var_eph_m2: FloatArray
    iono_model: npt.NDArray[np.int8]
    iono_scale: FloatArray
    obs_row: npt.NDArray[np.intp]
    clock_systems: list[str]
    iono_coeffs: dict[str, FloatArray]
    epoch_status: list[str]
    approx_xyz_m: FloatArray | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def n_epochs(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def n_slots(self) -> int:
        return int(self.valid.shape[1])

    def take(self, epochs: npt.NDArray[np.intp]) -> EpochBatch:
        """A sub-batch of the given epochs (same slots)."""
        kw: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if isinstance(v, np.ndarray) and v.shape[:1] == (self.n_epochs,):
                kw[name] = v[epochs]
            elif name == "epoch_status":
                kw[name] = [self.epoch_status[i] for i in epochs]
            else:
                kw[name] = v
        return EpochBatch(**kw)


def clock_system(sys: str) -> str:
    """Receiver clock a system's observations share: QZSS uses GPS time (as RTKLIB)."""
    return "G" if sys == "J" else sys


def prepare_epochs(obs: ObsData, nav: NavData, cfg: GnssConfig) -> EpochBatch:
    """Signals, satellite states and corrections' inputs for every epoch of `obs`."""
    systems = list(dict.fromkeys(cfg.systems))
    have = nav.systems()
    in_obs = set(np.unique(obs.sat_sys).tolist())
    missing_nav = [s for s in systems if s in in_obs and s not in have]
    warnings = list(obs.warnings) + list(nav.warnings)
    if missing_nav and not any(s in have for s in systems):
        raise NavigationError(
            f"no navigation data for the configured systems {systems}: the nav files "
            f"({', '.join(str(p) for p in nav.sources)}) hold {sorted(have)}"
        )
    for s in missing_nav:
        warnings.append(
            f"no navigation data for system {s} in {', '.join(str(p) for p in nav.sources)}: "
            f"its observations are unused (status no_ephemeris)"
        )
    glo_k = _glonass_channels(obs, nav)
    codes: dict[str, list[str]] = {str(s): cfg.codes.get(s, []) for s in systems}
    sig = select_signals(obs, codes, glo_k)

    n = obs.values.shape[0]
    t_rx = obs.epoch_time_ns[obs.sat_epoch]
    reason = np.full(n, "", dtype="<U16")
    sel = np.isin(obs.sat_sys, systems)
    reason[~sel] = "system_off"
    reason[sel & (sig.code == "")] = "no_signal"
    galileo_nav = np.where(
        np.isin(np.char.add("x", sig.code), ["xC5Q", "xC5X", "xC5I"]), "fnav", "inav"
    )
    st = satellite_states(nav, obs.sat_sys, obs.sat_prn, t_rx, sig.pr_m, galileo_nav)
    reason = np.where((reason == "") & ~st.ok & (st.reason != ""), st.reason, reason)
    reason = np.where((reason == "") & ~st.ok, "no_ephemeris", reason)
    svh = st.svh.astype(np.int64)
    svh = np.where(obs.sat_sys == "J", svh & 0xFE, svh)
    if not cfg.use_unhealthy:
        reason = np.where((reason == "") & (svh != 0), "unhealthy", reason)
    if cfg.min_cn0_dbhz > 0:
        reason = np.where((reason == "") & (sig.cn0_dbhz < cfg.min_cn0_dbhz), "low_cn0", reason)
    names = np.char.add(obs.sat_sys.astype("<U1"), np.char.zfill(obs.sat_prn.astype("<U2"), 2))
    if cfg.exclude:
        reason = np.where((reason == "") & np.isin(names, cfg.exclude), "user_excluded", reason)
    reason = np.where((reason == "") & ~np.isfinite(sig.freq_hz), "unknown_freq", reason)

    # group delay of the selected signal (s)
    gd = np.zeros(n)
    kep_rows = (obs.sat_sys != "R") & (st.eph_index >= 0)
    ei = st.eph_index[kep_rows]
    tgd1 = np.zeros(n)
    tgd2 = np.zeros(n)
    tgd1[kep_rows] = nav.kepler["tgd1_s"][ei]
    tgd2[kep_rows] = nav.kepler["tgd2_s"][ei]
    f = sig.freq_hz
    sys = obs.sat_sys
    gps_like = (sys == "G") | (sys == "J")
    gd = np.where(gps_like, tgd1 * (k.FREQ_L1_HZ / f) ** 2, gd)
    b1i = (sys == "C") & np.isclose(f, k.FREQ_B1I_HZ)
    if cfg.compat == "rtklib":
        gd = np.where(sys == "E", tgd1, gd)
        gd = np.where(b1i, tgd1, gd)
    else:
        band = np.array([c[1:2] for c in sig.code]) if n else np.zeros(0, dtype="<U1")
        e1 = (sys == "E") & (band == "1")
        gd = np.where(e1 & (galileo_nav == "inav"), tgd2, gd)
        gd = np.where(e1 & (galileo_nav == "fnav"), tgd1, gd)
        gd = np.where((sys == "E") & (band == "5"), tgd1 * (k.FREQ_L1_HZ / f) ** 2, gd)
        gd = np.where((sys == "E") & (band == "7"), tgd2 * (k.FREQ_L1_HZ / f) ** 2, gd)
        b2i = (sys == "C") & np.isclose(f, k.FREQ_E5B_HZ)
        gd = np.where(b1i, tgd1, np.where(b2i, tgd2, gd))
    pr_corr = sig.pr_m + k.CLIGHT_MPS * (st.dts_s - gd)

    bds_model = cfg.compat == "icd" and "BDS" in nav.iono
    iono_model = np.where((sys == "C") & bds_model, IONO_BDS, IONO_GPS).astype(np.int8)
    iono_scale = np.where(iono_model == IONO_BDS, 1.0, (k.FREQ_L1_HZ / f) ** 2)
    if cfg.compat == "rtklib":  # RTKLIB scales by the system's first-frequency wavelength
        iono_scale = np.where(sys == "C", (k.FREQ_L1_HZ / k.FREQ_B1I_HZ) ** 2, iono_scale)

    # padded layout
    n_ep = obs.n_epochs
    counts = np.bincount(obs.sat_epoch, minlength=n_ep)
    n_slots = max(int(counts.max()) if n else 0, 1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(n) - starts[obs.sat_epoch]
    e_i, s_i = obs.sat_epoch, slot

    def pad(values: npt.NDArray[Any], fill: object) -> npt.NDArray[Any]:
        shape = (n_ep, n_slots, *values.shape[1:])
        out = np.full(shape, fill, dtype=values.dtype)
        out[e_i, s_i] = values
        return out

    clock_systems = list(dict.fromkeys(clock_system(s) for s in systems))
    col_lut: dict[str, int] = {str(s): clock_systems.index(clock_system(s)) for s in systems}
    clock_col = np.array([col_lut.get(str(s), 0) for s in sys], dtype=np.intp)
    valid = reason == ""
    reason_p = pad(reason, "")
    reason_p[:, :] = np.where(pad(np.ones(n, bool), False), reason_p, "padding")
    week, tow = week_tow(obs.epoch_time_ns)
    return EpochBatch(
        t_ns=obs.epoch_time_ns,
        week=week,
        tow_s=tow,
        valid=pad(valid, False),
        reason=reason_p,
        sys=pad(sys.astype("<U1"), ""),
        prn=pad(obs.sat_prn, 0),
        code=pad(sig.code, ""),
        clock_col=pad(clock_col, 0),
        pr_corr_m=pad(pr_corr, np.nan),
        pr_m=pad(sig.pr_m, np.nan),
        x_sv_ecef_m=pad(st.x_sv_ecef_m, np.nan),
        v_sv_ecef_mps=pad(st.v_sv_ecef_mps, np.nan),
        cn0_dbhz=pad(sig.cn0_dbhz, np.nan),
        doppler_hz=pad(sig.doppler_hz, np.nan),
        freq_hz=pad(f, np.nan),
        var_eph_m2=pad(np.nan_to_num(st.var_eph_m2), 0.0),
        iono_model=pad(iono_model, 0),
        iono_scale=pad(np.nan_to_num(iono_scale), 0.0),
        obs_row=pad(np.arange(n, dtype=np.intp), -1),
        clock_systems=clock_systems,
        iono_coeffs=dict(nav.iono),
        epoch_status=list(obs.epoch_status),
        approx_xyz_m=obs.header.approx_xyz_m,
        warnings=warnings,
    )
