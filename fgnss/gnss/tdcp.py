"""Time-differenced carrier phase (no I/O): the receiver's displacement between consecutive
epochs from the change of each satellite's carrier phase, with cycle slips found and left out.

For a satellite tracked at epochs k-1 and k on the same signal, with Phi = lambda * L (m),

    dPhi = drho + c d(dt_rx) - c d(dt_sv) - dI + dT + noise,

drho the change of the geometric range (Sagnac included) from the satellite's broadcast
positions at both transmit times, c d(dt_sv) the change of its broadcast clock, dI and dT of
the model's ionosphere and troposphere. Linearised about the previous reference position and
a guess of the displacement, the pair gives d (3, ECEF m) and the receiver clock's change by
weighted least squares (sigma per epoch: `tdcp.sigma_m` / sin(el), growing below
`tdcp.cn0_ref_dbhz` as the C/N0's amplitude ratio), iterated twice. `tdcp.clock_change`:
one change for all systems (default: the systems' time offsets and receiver biases do not
move within seconds, and each system's own change would cost a satellite: a GPS + BeiDou
pair needs 6 satellites instead of 7) or one per system clock. The NLOS gate's weights hold
for the phase as for the pseudorange: a satellite it drops is in no pair, one it inflates has
its phase variance scaled by the same factor.

Slips: a difference is left out when the receiver says so (RINEX LLI bit 0 at epoch k, a
half-cycle ambiguity flag that changed, a u-blox half-cycle correction that changed, a lock
time that restarted; an unresolved half cycle is kept, as it stays constant while it is
not resolved), when it departs from the Doppler-predicted change by more than
`tdcp.doppler_slip_m` (beyond the clock's common change), and, one by one, when its
standardised residual (Baarda's w-test) exceeds `tdcp.residual_k` (a one-cycle slip is 19 cm
against a few cm). The displacement is kept when enough satellites remain (3 + the clock
changes + `tdcp.min_redundancy` spare), the a-posteriori variance factor passes, and the same
satellites' Doppler give a displacement within `tdcp.doppler_gate_m` (a wrong phase that too
few satellites cannot show); its covariance is scaled by the variance factor when above 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from fgnss.config import GnssConfig, TdcpConfig
from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.corrections import sagnac_m
from fgnss.gnss.model import EpochSolverOptions, evaluate
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.weighting import ObsWeights

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

SLIP_REASONS = ("lli", "half_cycle", "lock", "doppler", "residual")


@dataclass
class PhaseEpoch:
    """One epoch's carrier phases in the terms of a pair, at a reference position."""

    t_ns: int
    sat: IntArray  # a key per slot: system letter code * 1000 + PRN
    code: npt.NDArray[np.str_]
    usable: npt.NDArray[np.bool_]  # valid signal, a phase, above the elevation mask
    phase_m: FloatArray  # lambda * L
    lli: npt.NDArray[np.int8]
    lock_s: FloatArray
    x_sv_ecef_m: FloatArray  # (S, 3)
    cdts_m: FloatArray  # c * satellite clock (m), up to a constant group delay
    range_rate_mps: FloatArray  # -lambda * Doppler (NaN without one)
    delay_m: FloatArray  # -I + T: what the atmosphere adds to the phase
    el_deg: FloatArray
    cn0_dbhz: FloatArray
    clock_col: npt.NDArray[np.intp]
    x_ref_ecef_m: FloatArray  # (3,)
    from_fix: bool  # x_ref is this epoch's own fix (else the last one before it)
    var_scale: FloatArray  # the gate's variance factor of each slot (1: not gated)


@dataclass
class Displacement:
    """The antenna's motion from the previous epoch (ECEF m) and its covariance (m^2)."""

    d_ecef_m: FloatArray
    cov_ecef_m2: FloatArray
    n_used: int
    rms_m: float


@dataclass
class PairResult:
    # ok | partial | first_epoch | gap | few_satellites | failed_test | disagrees_with_doppler |
    # no_reference
    status: str
    disp: Displacement | None = None
    dropped: dict[int, str] = field(default_factory=dict)  # slot at epoch k -> slip reason
    n_common: int = 0
    used: list[int] = field(default_factory=list)  # slots at epoch k in the displacement


def phase_epochs(
    batch: EpochBatch,
    x_ref_ecef_m: FloatArray,
    from_fix: npt.NDArray[np.bool_],
    gnss: GnssConfig,
    weights: ObsWeights | None = None,
) -> list[PhaseEpoch | None]:
    """Every epoch's PhaseEpoch at its reference position (None without one): elevation and
    atmosphere from the measurement model there. The gate's `weights` hold for the phase as
    for the pseudorange: a dropped satellite's phase is not used, an inflated one's variance
    is scaled by the same factor."""
    have = np.flatnonzero(np.all(np.isfinite(x_ref_ecef_m), axis=1))
    out: list[PhaseEpoch | None] = [None] * batch.n_epochs
    if not have.size:
        return out
    n_clk = len(batch.clock_systems)
    x = np.concatenate([x_ref_ecef_m[have], np.zeros((have.size, n_clk))], axis=1)
    ev = evaluate(batch, have, x, gnss, EpochSolverOptions(gnss.elevation_mask_deg, "unit"))
    lam = CLIGHT_MPS / batch.freq_hz[have]
    sys_code = np.array([ord(c) if c else 0 for c in batch.sys[have].ravel()]).reshape(lam.shape)
    for j, e in enumerate(have.tolist()):
        carrier = batch.carrier_cyc[e]
        usable = (
            batch.valid[e]
            & np.isfinite(carrier)
            & (carrier != 0)
            & np.isfinite(lam[j])
            & (ev.el_deg[j] >= gnss.elevation_mask_deg)
        )
        scale = np.ones(len(usable))
        if weights is not None:
            usable &= ~weights.exclude[e]
            scale = weights.var_scale[e].astype(float)
        out[e] = PhaseEpoch(
            int(batch.t_ns[e]),
            sys_code[j].astype(np.int64) * 1000 + batch.prn[e].astype(np.int64),
            batch.code[e],
            usable,
            lam[j] * carrier,
            batch.phase_lli[e],
            batch.lock_s[e],
            batch.x_sv_ecef_m[e],
            batch.pr_corr_m[e] - batch.pr_m[e],
            -lam[j] * batch.doppler_hz[e],
            ev.tropo_m[j] - ev.iono_m[j],
            ev.el_deg[j],
            batch.cn0_dbhz[e],
            batch.clock_col[e],
            x_ref_ecef_m[e].copy(),
            bool(from_fix[e]),
            scale,
        )
    return out


def _slip_reason(prev: PhaseEpoch, cur: PhaseEpoch, ip: int, ic: int, dt: float) -> str:
    """The receiver's own word on a slip between the epochs ('' when it has none)."""
    lp, lc = int(prev.lli[ip]), int(cur.lli[ic])
    if lc & 1:
        return "lli"
    if (lp ^ lc) & (2 | 8):  # the half cycle resolved (or lost), or a half cycle taken off
        return "half_cycle"
    a, b = prev.lock_s[ip], cur.lock_s[ic]
    if np.isfinite(a) and np.isfinite(b) and (b < a or b < dt - 0.05):
        return "lock"
    return ""


def tdcp_pair(prev: PhaseEpoch | None, cur: PhaseEpoch | None, cfg: TdcpConfig) -> PairResult:
    """The displacement from `prev` to `cur` (consecutive epochs)."""
    if cur is None:
        return PairResult("no_reference")
    if prev is None:
        return PairResult("first_epoch")
    dt = (cur.t_ns - prev.t_ns) * 1e-9
    if dt <= 0 or dt > cfg.max_dt_s:
        return PairResult("gap")
    pos_p = {int(s): i for i, s in enumerate(prev.sat) if prev.usable[i]}
    pairs = [
        (pos_p[int(s)], i)
        for i, s in enumerate(cur.sat)
        if cur.usable[i] and int(s) in pos_p and prev.code[pos_p[int(s)]] == cur.code[i]
    ]
    res = PairResult("few_satellites", n_common=len(pairs))
    keep: list[tuple[int, int]] = []
    for ip, ic in pairs:
        why = _slip_reason(prev, cur, ip, ic, dt)
        if why:
            res.dropped[ic] = why
        else:
            keep.append((ip, ic))
    if len(keep) < (2 if cfg.partial else 4):
        return res
    ip_a = np.array([p for p, _ in keep])
    ic_a = np.array([c for _, c in keep])
    clk = cur.clock_col[ic_a] if cfg.clock_change == "per_system" else np.zeros_like(ic_a)
    # the Doppler test: the phase change against the mean range rate, common clock change off
    dphi = cur.phase_m[ic_a] - prev.phase_m[ip_a]
    pred = 0.5 * (cur.range_rate_mps[ic_a] + prev.range_rate_mps[ip_a]) * dt
    dev = dphi - pred
    for c in np.unique(clk):
        m = (clk == c) & np.isfinite(dev)
        if m.sum() >= 2:
            dev[m] -= np.median(dev[m])
    jump = np.isfinite(dev) & (np.abs(dev) > cfg.doppler_slip_m)
    for ic in ic_a[jump].tolist():
        res.dropped[int(ic)] = "doppler"
    ok = ~jump
    ip_a, ic_a, clk, dphi, pred = ip_a[ok], ic_a[ok], clk[ok], dphi[ok], pred[ok]
    sv_p, sv_c = prev.x_sv_ecef_m[ip_a], cur.x_sv_ecef_m[ic_a]
    x_p = prev.x_ref_ecef_m
    d = cur.x_ref_ecef_m - x_p if cur.from_fix else np.zeros(3)
    rho_p = np.linalg.norm(sv_p - x_p, axis=1) + sagnac_m(sv_p, x_p[None])
    # the measured change with the satellite's clock and the atmosphere's change removed
    y0 = (
        dphi
        + (cur.cdts_m[ic_a] - prev.cdts_m[ip_a])
        - (cur.delay_m[ic_a] - prev.delay_m[ip_a])
        + rho_p
    )
    sigma = np.hypot(_sigma(prev, ip_a, cfg), _sigma(cur, ic_a, cfg))
    if len(y0) - 3 - len(np.unique(clk)) < cfg.min_redundancy:  # no outlier test possible
        if cfg.partial:
            return _partial_pair(res, y0, sv_c, x_p, d, clk, sigma, y0 - dphi + pred, ic_a, cfg)
        return res
    active = np.ones(len(y0), dtype=bool)
    while True:
        n_par = 3 + len(np.unique(clk[active]))
        if active.sum() < n_par + 1:
            return res
        fit = _solve(y0[active], sv_c[active], x_p, d, clk[active], sigma[active])
        d_hat, info, r, redundancy = fit
        # Baarda's w-test: residuals standardised by their own sigma (redundancy numbers), so
        # that an outlier the clocks and the height soak up still stands out
        z = np.abs(r) / (sigma[active] * np.sqrt(np.maximum(redundancy, 1e-3)))
        worst = int(np.argmax(z))
        if z[worst] <= cfg.residual_k:
            break
        drop = np.flatnonzero(active)[worst]
        res.dropped[int(ic_a[drop])] = "residual"
        active[drop] = False
    dof = int(active.sum()) - n_par
    vf = float(np.sum((r / sigma[active]) ** 2) / dof)
    if vf > cfg.max_variance_factor or dof < cfg.min_redundancy:
        res.status = "failed_test" if dof >= cfg.min_redundancy else "few_satellites"
        return res
    # the same satellites' Doppler (the mean range rate times dt) give a coarse displacement:
    # a carrier-phase one far from it has an error no residual shows (too few satellites)
    y_dop = y0 - dphi + pred
    fin = active & np.isfinite(y_dop)
    if fin.sum() >= n_par + 1:
        d_dop = _solve(y_dop[fin], sv_c[fin], x_p, d, clk[fin], np.ones(int(fin.sum())))[0]
        if np.linalg.norm(d_dop - d_hat) > cfg.doppler_gate_m:
            res.status = "disagrees_with_doppler"
            return res
    res.status = "ok"
    res.used = [int(c) for c in ic_a[active]]
    cov = np.linalg.inv(info) * max(vf, 1.0)
    res.disp = Displacement(d_hat, cov, int(active.sum()), float(np.sqrt(np.mean(r**2))))
    return res


FREE_SIGMA_M = 100.0  # a partial pair's sigma along the directions its satellites leave free


def _partial_pair(
    res: PairResult,
    y0: FloatArray,
    sv: FloatArray,
    x_p: FloatArray,
    d0: FloatArray,
    clk: npt.NDArray[np.intp],
    sigma: FloatArray,
    y_doppler: FloatArray,
    ic: npt.NDArray[np.intp],
    cfg: TdcpConfig,
) -> PairResult:
    """A pair with too few satellites for the redundancy its outlier test needs (2-5 of one
    clock): the displacement in the directions they constrain (the clocks' change
    eliminated: n - clocks of them, at most 3), FREE_SIGMA_M along the rest (where it stays
    at the fixes' difference `d0`); status `partial`, or `disagrees_with_doppler` when the
    same satellites' Doppler puts it more than `tdcp.doppler_gate_m` away there (the only
    check such a pair has: a slip the receiver did not flag; tst2019 without it: MAE 3D
    227 m)."""
    n_clk = len(np.unique(clk))
    if len(y0) < n_clk + 1:  # nothing left once the clock change is taken out
        return res
    d_hat, info, r, _ = _solve(y0, sv, x_p, d0, clk, sigma)
    evals, evecs = np.linalg.eigh(info)
    held = evals > 1e-9 * max(float(evals[-1]), 1e-30)
    fin = np.isfinite(y_doppler)
    if fin.all():
        d_dop = _solve(y_doppler, sv, x_p, d0, clk, np.ones(len(y0)))[0]
        if np.linalg.norm(evecs[:, held].T @ (d_dop - d_hat)) > cfg.doppler_gate_m:
            res.status = "disagrees_with_doppler"
            return res
    var = np.where(held, 1.0 / np.maximum(evals, 1e-30), FREE_SIGMA_M**2)
    res.status = "partial"
    res.used = [int(c) for c in ic]
    cov = np.asarray(evecs @ np.diag(var) @ evecs.T, dtype=np.float64)
    res.disp = Displacement(d_hat, cov, len(y0), float(np.sqrt(np.mean(r**2))))
    return res


def _sigma(ph: PhaseEpoch, i: npt.NDArray[np.intp], cfg: TdcpConfig) -> FloatArray:
    """A phase's sigma (m): `tdcp.sigma_m` at zenith and `tdcp.cn0_ref_dbhz` or more, growing
    as 1/sin(el) and by 10^((C/N0_ref - C/N0) / 20) below it (weak, often reflected signals),
    times the square root of the gate's variance factor."""
    sin_el = np.sin(np.radians(np.maximum(ph.el_deg[i], 5.0)))
    cn0 = np.nan_to_num(ph.cn0_dbhz[i], nan=cfg.cn0_ref_dbhz)
    weak = 10.0 ** (np.maximum(cfg.cn0_ref_dbhz - cn0, 0.0) / 20.0)
    return np.asarray(cfg.sigma_m * weak * np.sqrt(ph.var_scale[i]) / sin_el, dtype=np.float64)


def _solve(
    y0: FloatArray,
    sv: FloatArray,
    x_p: FloatArray,
    d0: FloatArray,
    clk: npt.NDArray[np.intp],
    sigma: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Gauss-Newton (two steps) for y0 = |sv - (x_p + d)| + sagnac + c dt_rx[clk]: the
    displacement d, its information (3x3, m^-2, the clocks eliminated: singular with too few
    satellites), the residuals and their redundancy numbers."""
    d = d0.copy()
    use = np.unique(clk)
    a = np.zeros((len(y0), 3 + len(use)))
    a[np.arange(len(y0)), 3 + np.searchsorted(use, clk)] = 1.0
    w = 1.0 / sigma
    clocks = np.zeros(len(use))
    for _ in range(2):
        x = x_p + d
        rng = np.linalg.norm(sv - x, axis=1)
        pred = rng + sagnac_m(sv, x[None]) + clocks[np.searchsorted(use, clk)]
        a[:, :3] = -(sv - x) / rng[:, None]
        step, *_ = np.linalg.lstsq(a * w[:, None], (y0 - pred) * w, rcond=None)
        d = d + step[:3]
        clocks = clocks + step[3:]
    x = x_p + d
    r = y0 - (
        np.linalg.norm(sv - x, axis=1) + sagnac_m(sv, x[None]) + clocks[np.searchsorted(use, clk)]
    )
    aw = a * w[:, None]
    n = aw.T @ aw
    n_inv = np.linalg.pinv(n)  # rank-deficient with too few satellites (partial pairs)
    info = n[:3, :3] - n[:3, 3:] @ np.linalg.solve(n[3:, 3:], n[3:, :3])  # Schur: clocks out
    redundancy = 1.0 - np.einsum("ij,jk,ik->i", aw, n_inv, aw)  # 1 - diag of the hat matrix
    return d, np.asarray(info, dtype=np.float64), r, redundancy


@dataclass
class DriveTdcp:
    """Per epoch (batch rows) the pair from the previous epoch, and the last PhaseEpoch (the
    next batch's previous epoch, online)."""

    pairs: list[PairResult]
    last: PhaseEpoch | None


def drive_tdcp(
    batch: EpochBatch,
    x_ref_ecef_m: FloatArray,
    from_fix: npt.NDArray[np.bool_],
    gnss: GnssConfig,
    cfg: TdcpConfig,
    prev: PhaseEpoch | None = None,
    weights: ObsWeights | None = None,
) -> DriveTdcp:
    """Every epoch's displacement from the one before (`prev`: the epoch before the batch),
    under the gate's `weights` (`phase_epochs`)."""
    phases = phase_epochs(batch, x_ref_ecef_m, from_fix, gnss, weights)
    pairs = []
    for ph in phases:
        pairs.append(tdcp_pair(prev, ph, cfg))
        prev = ph  # an epoch without a reference breaks the chain: pairs are consecutive
    return DriveTdcp(pairs, prev)
