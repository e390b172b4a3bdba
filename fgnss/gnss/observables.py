"""The single-point measurement model's inputs, prepared once per drive.

`prepare_epochs` selects one signal per satellite (configurable code priority per system),
computes satellite states at transmission, applies the satellite clock and the signal's
group delay, marks unusable observations with a reason, and lays everything out as padded
(epoch x slot) arrays that the batched solvers and the factor graph consume.

In the ICD mode every correction belongs to the signal used: the group delay of that signal
(TGD scaled by (f_L1/f)^2 for GPS L2, BGD(E1,E5b) with I/NAV and BGD(E1,E5a) with F/NAV
clocks, BGD scaled for E5a/E5b, TGD1/TGD2 for BeiDou B1I/B2I, none for B3I, the clock's
reference), the ionosphere scaled from the model's frequency (GPS L1 or BeiDou B1I) to the
signal's, and the ionosphere variance of the scaled delay.

`gnss.compat: rtklib` follows RTKLIB 2.4.3 b34's SPP instead (docs/gnss.md lists each quirk
and its measured size):
- signals: per file and system only the first frequency's highest-priority code of RTKLIB's
  table (`RTKLIB_FIRST_CODES`); a satellite without it is not used (no B2I/E5 fallback);
- group delays from the satellite's first ephemeris record (RTKLIB's `gettgd`), BGD(E1,E5b)
  for Galileo, TGD1 only for BeiDou B1I code I (zero for B1I Q/X and B1C from RINEX 3);
- ionosphere: the GPS Klobuchar model for every system scaled by (f_L1/f)^2, and its
  variance scaled by (f_L1/f)^2 too (not its square).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import GnssConfig
from fgnss.errors import NavigationError
from fgnss.gnss import constants as k
from fgnss.gnss.corrections import KLOBUCHAR_DEFAULT
from fgnss.gnss.ephemeris import MAX_VAR_EPH_M2, first_record_index
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.obsdata import ObsData, order_epochs
from fgnss.gnss.orbits import satellite_states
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
    phase_lli: npt.NDArray[np.int8]  # the phase's loss-of-lock indicator (0 without one)
    lock_s: FloatArray  # the phase's lock time (s; u-blox), NaN where the source has none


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


# RTKLIB 2.4.3 b34 `codepris` for the first frequency index, per system, as RINEX 3 codes in
# priority order (RINEX 2 names where RTKLIB maps them: C1 -> 1C, P1 -> 1W (GPS) / 1P (GLO));
# codes of equal priority are grouped (the header's order decides between them).
RTKLIB_FIRST_CODES: dict[str, list[tuple[str, ...]]] = {
    "G": [("C1C", "C1"), ("C1P",), ("C1Y",), ("C1W", "P1"), ("C1M",), ("C1N",), ("C1S",), ("C1L",)],
    "R": [("C1C", "C1"), ("C1P", "P1")],
    "E": [("C1C",), ("C1A",), ("C1B",), ("C1X", "C1"), ("C1Z",)],
    "J": [("C1C", "C1"), ("C1L",), ("C1S",), ("C1X",), ("C1Z",)],
    "C": [("C2I", "C1I"), ("C2Q", "C1Q"), ("C2X", "C1X", "C2"), ("C1D",), ("C1P",), ("C1A",)],
}


def rtklib_codes(obs: ObsData, systems: Sequence[str]) -> dict[str, list[str]]:
    """The one pseudorange code per system RTKLIB 2.4.3's SPP reads from this file: the
    first-frequency code of highest priority among the header's types (`set_index`)."""
    out: dict[str, list[str]] = {}
    types = obs.header.obs_types
    for sys in systems:
        have = types.get(sys, types.get("G", []) if obs.header.version < 3 else [])
        for group in RTKLIB_FIRST_CODES.get(sys, []):
            present = [c for c in have if c in group]
            if present:
                out[sys] = [present[0]]
                break
        else:
            out[sys] = []
    return out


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
        phase_lli=np.zeros(n, dtype=np.int8),
        lock_s=np.full(n, np.nan),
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
            phase = _companion(code, "L")
            out.carrier_cyc[take] = obs.column(phase)[take]
            if phase in obs.types:
                col = obs.types.index(phase)
                if obs.lli is not None:
                    out.phase_lli[take] = obs.lli[take, col]
                if obs.lock_s is not None:
                    out.lock_s[take] = obs.lock_s[take, col]
            f = _band_freq_hz(sys, code, glo_k)
            out.freq_hz[take] = f[take] if isinstance(f, np.ndarray) else f
    return out


def group_delay_s(
    sys: npt.NDArray[np.str_],
    code: npt.NDArray[np.str_],
    freq_hz: FloatArray,
    tgd1_s: FloatArray,
    tgd2_s: FloatArray,
    galileo_nav: npt.NDArray[np.str_],
    rtklib: bool,
) -> FloatArray:
    """The group delay (s) to subtract from each pseudorange (times c) for its signal.

    `tgd1_s`/`tgd2_s` are the ephemeris' TGD/IODC (GPS, QZSS), TGD1/TGD2 (BeiDou) or
    BGD(E1,E5a)/BGD(E1,E5b) (Galileo). GLONASS gets none (its clock is for G1).
    """
    n = sys.shape[0]
    gd = np.zeros(n)
    band = np.array([c[1:2] for c in code]) if n else np.zeros(0, dtype="<U1")
    gps_like = (sys == "G") | (sys == "J")
    if rtklib:  # prange(): P1 - TGD; E1 - BGD(E1,E5b); B1I code I - TGD1; others nothing
        gd = np.where(gps_like, tgd1_s, gd)
        gd = np.where(sys == "E", tgd2_s, gd)
        b1i_i = (sys == "C") & np.isin(code, ["C2I", "C1I"])
        return np.asarray(np.where(b1i_i, tgd1_s, gd))
    with np.errstate(invalid="ignore", divide="ignore"):
        gamma = (k.FREQ_L1_HZ / freq_hz) ** 2
    # IS-GPS-200 20.3.3.3.3.2: TGD scaled by (f_L1/f)^2 (L2 P(Y); L2C/L5 without the CNAV
    # ISCs take the same form)
    gd = np.where(gps_like, tgd1_s * gamma, gd)
    e = sys == "E"
    gd = np.where(e & (band == "1") & (galileo_nav == "inav"), tgd2_s, gd)
    gd = np.where(e & (band == "1") & (galileo_nav == "fnav"), tgd1_s, gd)
    gd = np.where(e & (band == "5"), tgd1_s * gamma, gd)
    gd = np.where(e & (band == "7"), tgd2_s * gamma, gd)
    c = sys == "C"
    gd = np.where(c & np.isclose(freq_hz, k.FREQ_B1I_HZ), tgd1_s, gd)
    gd = np.where(c & np.isclose(freq_hz, k.FREQ_E5B_HZ), tgd2_s, gd)
    return np.asarray(gd)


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
    carrier_cyc: FloatArray  # the selected signal's carrier phase (cycles), NaN without one
    phase_lli: npt.NDArray[np.int8]  # its loss-of-lock indicator (bit 0 slip, 1 half cycle)
    lock_s: FloatArray  # its lock time (s; u-blox), NaN where the source has none
    var_eph_m2: FloatArray
    iono_model: npt.NDArray[np.int8]
    iono_scale: FloatArray
    iono_var_scale: FloatArray
    obs_row: npt.NDArray[np.intp]
    clock_systems: list[str]
    iono_coeffs: dict[str, FloatArray]
    epoch_status: list[str]
    iono_info: dict[str, dict[str, Any]] = field(default_factory=dict)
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


DAY_NS = 86_400 * 10**9


def span_warnings(obs: ObsData, nav: NavData) -> list[str]:
    """A nav file most of whose records are dated more than a day outside the observation
    span (a file for another day): named, with its first such record. A few stray records of
    the previous day in a daily file are normal and not reported."""
    ok = np.array([not st for st in obs.epoch_status], dtype=bool)
    if obs.n_epochs == 0 or not np.any(ok):
        return []
    t0, t1 = int(obs.epoch_time_ns[ok].min()), int(obs.epoch_time_ns[ok].max())
    out = []
    for src, path in enumerate(nav.sources):
        far_n, total, first = 0, 0, ""
        for s_, table in (("K", nav.kepler), ("R", nav.glonass)):
            mine = table.src == src
            far = mine & ((table.toe_ns < t0 - DAY_NS) | (table.toe_ns > t1 + DAY_NS))
            total += int(mine.sum())
            far_n += int(far.sum())
            if far.any() and not first:
                i = int(np.flatnonzero(far)[0])
                first = nav.where(str(nav.kepler.sys[i]) if s_ == "K" else "R", i)
        if total and far_n > total / 2:
            out.append(
                f"{path}: {far_n} of {total} ephemeris records are dated more than a day "
                f"outside the observation span (first at {first}): not used; a nav file for "
                "another day?"
            )
    return out


def ionosphere_in_use(
    nav: NavData, systems: Sequence[str], cfg: GnssConfig, bds_model: bool
) -> dict[str, dict[str, Any]]:
    """Per system: the ionosphere model, its coefficients and where they came from."""
    out: dict[str, dict[str, Any]] = {}
    for s in systems:
        if cfg.iono != "klobuchar":
            out[s] = {"model": "none", "coefficients": [], "source": "gnss.iono: none"}
            continue
        key = "BDS" if (s == "C" and bds_model) else "GPS"
        if key in nav.iono:
            coeffs = nav.iono[key]
            source = nav.iono_source.get(key, ", ".join(str(p) for p in nav.sources))
        else:
            coeffs = KLOBUCHAR_DEFAULT
            source = "built-in default (RTKLIB's ion_default): none in the inputs"
        model = "klobuchar_bds" if key == "BDS" else "klobuchar_gps"
        out[s] = {
            "model": model,
            "coefficients": [float(c) for c in coeffs],
            "source": source,
        }
    return out


def unmodelled_iono_note(nav: NavData) -> str:
    """Names the broadcast ionosphere models in `nav` that fgnss does not use ('' if none)."""
    names = {"GAL": "NeQuick-G (Galileo)", "BDGIM": "BDGIM (BeiDou-3)"}
    have = [names[k] for k in names if k in nav.iono]
    if not have:
        return ""
    return f" (the inputs' {' and '.join(have)} coefficients are not modelled by fgnss)"


def clock_system(sys: str) -> str:
    """Receiver clock a system's observations share: QZSS uses GPS time (as RTKLIB)."""
    return "G" if sys == "J" else sys


def prepare_epochs(obs: ObsData, nav: NavData, cfg: GnssConfig) -> EpochBatch:
    """Signals, satellite states and corrections' inputs for every epoch of `obs` (epochs
    sorted and de-duplicated first, see `order_epochs`)."""
    obs = order_epochs(obs)
    if obs.n_epochs:  # RINEX 4's time-tagged ionosphere: the broadcast in effect at the start
        nav = nav.at(int(obs.epoch_time_ns[0]))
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
    warnings += span_warnings(obs, nav)
    glo_k = _glonass_channels(obs, nav)
    rtklib = cfg.compat == "rtklib"
    codes = (
        rtklib_codes(obs, systems) if rtklib else {str(s): cfg.codes.get(s, []) for s in systems}
    )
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
    if rtklib:  # RTKLIB's default Galileo ephemeris is I/NAV whatever the signal
        galileo_nav = np.full(n, "inav", dtype="<U4")
    st = satellite_states(nav, obs.sat_sys, obs.sat_prn, t_rx, sig.pr_m, galileo_nav, rtklib)
    reason = np.where((reason == "") & ~st.ok & (st.reason != ""), st.reason, reason)
    reason = np.where((reason == "") & ~st.ok, "no_ephemeris", reason)
    for s_ in systems:  # a system with ephemerides of which none covers an epoch
        rows = (obs.sat_sys == s_) & (sig.code != "")
        if s_ in have and np.any(rows) and not np.any(st.ok[rows]):
            warnings.append(
                f"system {s_}: no ephemeris in {', '.join(str(p) for p in nav.sources)} "
                "covers any observation epoch; its observations are unused (no_ephemeris)"
            )
    svh = st.svh.astype(np.int64)
    svh = np.where(obs.sat_sys == "J", svh & 0xFE, svh)
    if not cfg.use_unhealthy:
        reason = np.where((reason == "") & (svh != 0), "unhealthy", reason)
    reason = np.where((reason == "") & (st.var_eph_m2 > MAX_VAR_EPH_M2), "bad_ura", reason)
    if cfg.min_cn0_dbhz > 0:
        reason = np.where((reason == "") & (sig.cn0_dbhz < cfg.min_cn0_dbhz), "low_cn0", reason)
    names = np.char.add(obs.sat_sys.astype("<U1"), np.char.zfill(obs.sat_prn.astype("<U2"), 2))
    if cfg.exclude:
        reason = np.where((reason == "") & np.isin(names, cfg.exclude), "user_excluded", reason)
    reason = np.where((reason == "") & ~np.isfinite(sig.freq_hz), "unknown_freq", reason)

    # group delay of the selected signal (s)
    kep_rows = (obs.sat_sys != "R") & (st.eph_index >= 0)
    ei = st.eph_index[kep_rows]
    if rtklib:  # RTKLIB's gettgd: the satellite's first record, not the selected one
        ei = first_record_index(nav.kepler)[ei]
    tgd1 = np.zeros(n)
    tgd2 = np.zeros(n)
    tgd1[kep_rows] = nav.kepler["tgd1_s"][ei]
    tgd2[kep_rows] = nav.kepler["tgd2_s"][ei]
    f = sig.freq_hz
    sys = obs.sat_sys
    gd = group_delay_s(sys, sig.code, f, tgd1, tgd2, galileo_nav, rtklib)
    pr_corr = sig.pr_m + k.CLIGHT_MPS * (st.dts_s - gd)

    bds_model = not rtklib and "BDS" in nav.iono
    iono_model = np.where((sys == "C") & bds_model, IONO_BDS, IONO_GPS).astype(np.int8)
    f_model = np.where(iono_model == IONO_BDS, k.FREQ_B1I_HZ, k.FREQ_L1_HZ)
    iono_scale = (f_model / f) ** 2  # model delay -> the signal's delay
    # variance of the delay: (0.5 I_signal)^2 = (0.5 I_model)^2 scale^2; RTKLIB scales the L1
    # variance by (f1/f)^2 once
    iono_var_scale = iono_scale if rtklib else iono_scale**2
    iono_info = ionosphere_in_use(nav, systems, cfg, bds_model)
    if (
        cfg.iono == "klobuchar"
        and "GPS" not in nav.iono
        and any(v["model"] == "klobuchar_gps" for v in iono_info.values())
    ):
        warnings.append(
            "no GPS ionosphere coefficients in "
            f"{', '.join(str(p) for p in nav.sources) or 'the inputs'}: the built-in Klobuchar "
            "defaults (RTKLIB's) are used; they can be metres off" + unmodelled_iono_note(nav)
        )
    elif cfg.iono == "klobuchar" and "C" in systems and not bds_model and "BDGIM" in nav.iono:
        warnings.append(
            "BeiDou: the navigation data's ionosphere is BDGIM only (no D1/D2 Klobuchar), which "
            "fgnss does not model: BeiDou is corrected with the GPS Klobuchar coefficients"
        )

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
    clock_col = np.zeros(len(sys), dtype=np.intp)
    for letter, c in col_lut.items():
        clock_col[sys == letter] = c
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
        carrier_cyc=pad(sig.carrier_cyc, np.nan),
        phase_lli=pad(sig.phase_lli, 0),
        lock_s=pad(sig.lock_s, np.nan),
        var_eph_m2=pad(np.nan_to_num(st.var_eph_m2), 0.0),
        iono_model=pad(iono_model, 0),
        iono_scale=pad(np.nan_to_num(iono_scale), 0.0),
        iono_var_scale=pad(np.nan_to_num(iono_var_scale), 0.0),
        obs_row=pad(np.arange(n, dtype=np.intp), -1),
        clock_systems=clock_systems,
        iono_coeffs=dict(nav.iono),
        iono_info=iono_info,
        epoch_status=list(obs.epoch_status),
        approx_xyz_m=obs.header.approx_xyz_m,
        warnings=warnings,
    )
