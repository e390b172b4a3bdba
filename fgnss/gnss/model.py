"""The pseudorange measurement model, batched over epochs (no I/O): residuals, Jacobian and
variances at given states (`evaluate`), the normal equations, the dilution of precision and
the fewest satellites that fix an epoch. The epoch solvers and the graph share it, so both
minimise the same cost."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import GnssConfig
from fgnss.gnss.constants import CLIGHT_MPS, OMGE_GPS_RADPS, RE_WGS84_M
from fgnss.gnss.corrections import klobuchar_bds_m, klobuchar_gps_m, saastamoinen_m, sagnac_m
from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation, enu_to_azel
from fgnss.gnss.observables import IONO_BDS, EpochBatch
from fgnss.gnss.time import BDT_MINUS_GPST_S, SECONDS_PER_WEEK
from fgnss.gnss.weighting import ObsWeights, paper_cofactor, rtklib_variance_m2

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IdxArray = npt.NDArray[np.intp]

_CLOCK_PRIOR_VAR_M2 = 0.01  # pseudo-observation fixing the clock of an absent system (RTKLIB)


@dataclass(frozen=True)
class EpochSolverOptions:
    """What distinguishes LS, LS-EF and WLS-EF (and the NLOS-gated variants)."""

    elevation_mask_deg: float | None  # None: no mask
    weighting: str  # "unit" | "paper" | "rtklib"


@dataclass
class Evaluation:
    """The measurement model evaluated at given states (n epochs x S slots)."""

    residual_m: FloatArray
    jac: FloatArray  # (n, S, 3 + K)
    var_m2: FloatArray
    used: BoolArray
    az_deg: FloatArray
    el_deg: FloatArray
    los_enu: FloatArray
    iono_m: FloatArray
    tropo_m: FloatArray


def evaluate(
    batch: EpochBatch,
    epochs: IdxArray,
    x: FloatArray,
    gnss: GnssConfig,
    opts: EpochSolverOptions,
    weights: ObsWeights | None = None,
) -> Evaluation:
    """Residuals, Jacobian and variances for `epochs` at states `x` (n, 3 + K); `weights`
    (rows of the whole batch) drop observations and multiply variances (the NLOS gate)."""
    n_clk = len(batch.clock_systems)
    pos = x[:, :3]
    sv = batch.x_sv_ecef_m[epochs]
    valid = batch.valid[epochs]
    if weights is not None:
        valid = valid & ~weights.exclude[epochs]
    d = sv - pos[:, None, :]
    rng = np.linalg.norm(d, axis=2)
    e = d / rng[..., None]
    rho = rng + sagnac_m(sv, pos[:, None, :])
    near_surface = np.linalg.norm(pos, axis=1) > 0.5 * RE_WGS84_M
    llh = np.zeros((len(epochs), 3))
    llh[:, 2] = -RE_WGS84_M
    if np.any(near_surface):
        llh[near_surface] = ecef_to_geodetic(pos[near_surface])
    rot = enu_rotation(llh[:, 0], llh[:, 1])
    los = e @ rot.transpose(0, 2, 1)  # batched matmul: 5x faster than the einsum
    az, el = enu_to_azel(los)
    el = np.where(near_surface[:, None], el, 90.0)  # far from the Earth: no geometry yet

    iono_l1 = np.zeros_like(rho)
    iono = np.zeros_like(rho)
    if gnss.iono == "klobuchar":  # each model on the observations it serves
        ok_h = (llh[:, 2] >= -1e3)[:, None]
        lat_b = np.broadcast_to(llh[:, 0:1], el.shape)
        lon_b = np.broadcast_to(llh[:, 1:2], el.shape)
        tow = np.broadcast_to(batch.tow_s[epochs][:, None], el.shape)
        is_bds = batch.iono_model[epochs] == IONO_BDS
        if "BDS" not in batch.iono_coeffs:
            is_bds = np.zeros_like(is_bds)
        for bds, sel in ((False, valid & ok_h & ~is_bds), (True, valid & ok_h & is_bds)):
            if not np.any(sel):
                continue
            args = (lat_b[sel], lon_b[sel], az[sel], el[sel])
            if bds:
                sow_bdt = np.mod(tow[sel] + BDT_MINUS_GPST_S, SECONDS_PER_WEEK)
                iono_l1[sel] = klobuchar_bds_m(sow_bdt, *args, batch.iono_coeffs["BDS"])
            else:
                coeffs = batch.iono_coeffs.get("GPS", np.zeros(8))
                iono_l1[sel] = klobuchar_gps_m(tow[sel], *args, coeffs)
        iono = iono_l1 * batch.iono_scale[epochs]
    tropo = np.zeros_like(rho)
    if gnss.tropo == "saastamoinen":
        tropo = saastamoinen_m(llh[:, 0:1], llh[:, 2:3], el, gnss.humidity)

    clk_col = batch.clock_col[epochs]
    clk = np.take_along_axis(x[:, 3:], clk_col, axis=1)
    v = batch.pr_corr_m[epochs] - (rho + clk + iono + tropo)
    used = valid & np.isfinite(v)
    if opts.elevation_mask_deg is not None:
        used &= el >= opts.elevation_mask_deg
    jac = np.zeros((*el.shape, 3 + n_clk))
    jac[..., :3] = -e
    if gnss.compat != "rtklib":  # the exact Jacobian, with the Sagnac term's (as GTSAM's)
        jac[..., 0] -= OMGE_GPS_RADPS * sv[..., 1] / CLIGHT_MPS
        jac[..., 1] += OMGE_GPS_RADPS * sv[..., 0] / CLIGHT_MPS
    np.put_along_axis(jac[..., 3:], clk_col[..., None], 1.0, axis=2)

    if opts.weighting == "unit":
        var = np.full_like(rho, gnss.sigma0_m**2)
    elif opts.weighting == "paper":
        var = gnss.sigma0_m**2 * paper_cofactor(el, batch.cn0_dbhz[epochs], gnss.paper_weight)
    elif opts.weighting == "rtklib":
        var = rtklib_variance_m2(
            batch.sys[epochs],
            np.maximum(el, 1e-3),
            batch.var_eph_m2[epochs],
            iono_l1,
            gnss.rtklib_weight,
            gnss.iono == "klobuchar",
            gnss.tropo == "saastamoinen",
            batch.iono_var_scale[epochs],
        )
    else:
        raise ValueError(f"unknown weighting {opts.weighting!r}")
    if weights is not None:
        var = var * weights.var_scale[epochs]
    return Evaluation(v, jac, var, used, az, el, los, iono, tropo)


def spd_cond(n_mat: FloatArray) -> FloatArray:
    """The 2-norm condition numbers of symmetric positive semi-definite matrices (n, k, k):
    the ratio of their extreme eigenvalues (inf when singular), as np.linalg.cond gives for
    them, at a third of its cost (no SVD)."""
    ev = np.linalg.eigvalsh(n_mat)
    lo, hi = ev[..., 0], ev[..., -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(np.where(lo > 0, hi / lo, np.inf))


def normal_equations(ev: Evaluation, n_clk: int) -> tuple[FloatArray, FloatArray, BoolArray]:
    w = np.where(ev.used, 1.0 / ev.var_m2, 0.0)
    jac = np.where(ev.used[..., None], ev.jac, 0.0)
    jw = jac * w[..., None]
    jw_t = jw.transpose(0, 2, 1)
    n_mat = jw_t @ jac
    b = (jw_t @ np.where(ev.used, ev.residual_m, 0.0)[..., None])[..., 0]
    has_clk = np.zeros((ev.used.shape[0], n_clk), dtype=bool)
    for c in range(n_clk):
        has_clk[:, c] = np.any(jac[..., 3 + c] > 0, axis=1)
    idx = np.arange(n_clk) + 3
    n_mat[:, idx, idx] += np.where(has_clk, 0.0, 1.0 / _CLOCK_PRIOR_VAR_M2)
    return n_mat, b, has_clk


def solve_normal(n_mat: FloatArray, b: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Batched solve; rows whose normal matrix is singular get NaN and ok=False."""
    try:
        cond_ok = spd_cond(n_mat) < 1e12
    except np.linalg.LinAlgError:
        cond_ok = np.zeros(n_mat.shape[0], dtype=bool)
    dx = np.full(b.shape, np.nan)
    if np.any(cond_ok):
        dx[cond_ok] = np.linalg.solve(n_mat[cond_ok], b[cond_ok][..., None])[..., 0]
    return dx, cond_ok


def dops(
    los_enu: FloatArray, used: BoolArray, clock_col: npt.NDArray[np.intp], n_clk: int
) -> FloatArray:
    """GDOP, PDOP, HDOP, VDOP (n, 4) with one clock per system; NaN when not computable."""
    g = np.zeros((*los_enu.shape[:2], 3 + n_clk))
    g[..., :3] = -los_enu
    np.put_along_axis(g[..., 3:], clock_col[..., None], 1.0, axis=2)
    g = np.where(used[..., None], g, 0.0)
    n_mat = g.transpose(0, 2, 1) @ g
    present = np.any(g[..., 3:] != 0, axis=1)
    idx = np.arange(n_clk) + 3
    n_mat[:, idx, idx] += np.where(present, 0.0, 1.0)
    out = np.full((los_enu.shape[0], 4), np.nan)
    ok = spd_cond(n_mat) < 1e12 if len(n_mat) else np.zeros(0, bool)
    if np.any(ok):
        q = np.linalg.inv(n_mat[ok])
        diag = np.diagonal(q, axis1=1, axis2=2)
        clk_diag = np.where(present[ok], diag[:, 3:], 0.0)
        out[ok, 0] = np.sqrt(diag[:, :3].sum(axis=1) + clk_diag.sum(axis=1))
        out[ok, 1] = np.sqrt(diag[:, :3].sum(axis=1))
        out[ok, 2] = np.sqrt(diag[:, :2].sum(axis=1))
        out[ok, 3] = np.sqrt(diag[:, 2])
    return out


def min_satellites(
    used: BoolArray, clock_col: npt.NDArray[np.intp], n_clk: int
) -> npt.NDArray[np.int64]:
    """The fewest satellites that fix each epoch (n,) with the observations `used` (n, S):
    three for the position and one per receiver clock they need (one per system present,
    QZSS on GPS's clock: `clock_col`), at least one. Every solver and gate uses this."""
    if used.shape[0] == 1:  # one epoch (the graph builder's, per epoch): 10x less overhead
        cols = np.broadcast_to(clock_col, used.shape)[0][used[0]]
        n_present = len({c for c in cols.tolist() if 0 <= c < n_clk})
        return np.array([3 + max(n_present, 1)], dtype=np.int64)
    present = np.zeros((used.shape[0], max(n_clk, 1)), bool)
    for c in range(n_clk):
        present[:, c] = np.any(used & (clock_col == c), axis=1)
    return np.asarray(3 + np.maximum(present.sum(axis=1), 1), dtype=np.int64)
