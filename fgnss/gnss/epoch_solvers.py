"""Single-epoch LS / WLS position solvers, batched over all epochs of a drive.

State per epoch: ECEF position (m) and one receiver clock (m) per clock system. Each
Gauss-Newton iteration evaluates the full measurement model for every still-active epoch at
once (numpy), so a drive of thousands of epochs costs a few dozen vectorised passes.
Epochs that do not converge within `max_iter` iterations are re-solved with
Levenberg-Marquardt (Nielsen damping) stopped by the relative step criterion
|h| <= eps (|x| + eps) used by Kumar et al.

An epoch that cannot be solved is reported through `status`, never by an exception:
`too_few_sats`, `singular_geometry`, `no_convergence`, `high_gdop` (GDOP above
`solver.max_gdop`, RTKLIB's geometry check) and upstream `corrupt_record`. Every fix is
validated by the chi-square test of `fgnss.gnss.fde` (`chi2_fail`: dropped under
`gnss.compat: rtklib`, kept and flagged otherwise); `gnss.fde: raim` excludes satellites from
failing epochs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import GnssConfig, SolverConfig
from fgnss.gnss import fde
from fgnss.gnss.constants import RE_WGS84_M
from fgnss.gnss.model import (
    EpochSolverOptions,
    Evaluation,
    dops,
    evaluate,
    min_satellites,
    normal_equations,
    solve_normal,
    spd_cond,
)
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.sigma import drive_variance_factor, unit_variance
from fgnss.gnss.weighting import ObsWeights

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IdxArray = npt.NDArray[np.intp]

_COARSE_STEP_M = 10.0
_COARSE_MAX_ITER = 10
# without a first guess the coarse phase starts every this many epochs from the Earth's
# centre (5-6 iterations) and the others from the nearest of them (1-2 iterations)
_SEED_EVERY = 30


@dataclass
class EpochSolutions:
    """Per-epoch results of one method."""

    x_ecef_m: FloatArray  # (E, 3), NaN where status != ok
    clock_m: FloatArray  # (E, K)
    status: npt.NDArray[np.str_]
    n_sats: npt.NDArray[np.int64]
    n_iter: npt.NDArray[np.int64]
    used: BoolArray  # (E, S)
    residual_m: FloatArray  # (E, S) at the solution (NaN where not evaluated)
    var_m2: FloatArray
    az_deg: FloatArray
    el_deg: FloatArray
    dop: FloatArray  # (E, 4): gdop, pdop, hdop, vdop
    cov_ecef_m2: FloatArray  # (E, 3, 3)
    clock_systems: list[str]
    chi2: FloatArray | None = None  # (E,) test statistic of the fix (NaN: not tested)
    chi2_limit: FloatArray | None = None  # (E,) its threshold
    fde_excluded: BoolArray | None = None  # (E, S) excluded by FDE


def ref_fixes(sol: EpochSolutions) -> BoolArray:
    """Epochs where an epoch solver's result carries a position: `ok` and the `chi2_fail`
    fixes kept outside compat (the graph linearises there)."""
    ok = (sol.status == "ok") | (sol.status == "chi2_fail")
    return np.asarray(ok & np.isfinite(sol.x_ecef_m[:, 0]))


def solve_epochs(
    batch: EpochBatch,
    gnss: GnssConfig,
    solver: SolverConfig,
    opts: EpochSolverOptions,
    weights: ObsWeights | None = None,
    x0: FloatArray | None = None,
) -> EpochSolutions:
    """Solve every epoch of `batch`; `weights` (E, S) drop observations (e.g. NLOS) and
    inflate variances. Fixes are validated; with `gnss.fde: raim` failing epochs lose
    satellites until they pass (see `fgnss.gnss.fde`)."""
    rtklib = gnss.compat == "rtklib"
    raim = gnss.fde == "raim"
    sol = _solve_all(batch, gnss, solver, opts, weights, x0, raim or not rtklib)
    if raim and np.any(sol.status == "chi2_fail"):
        sol = _fault_exclusion(batch, gnss, solver, opts, sol, weights)
        if rtklib:  # as RTKLIB: what still fails is dropped
            _drop_rows(sol, sol.status == "chi2_fail")
    return sol


def _fault_exclusion(
    batch: EpochBatch,
    gnss: GnssConfig,
    solver: SolverConfig,
    opts: EpochSolverOptions,
    sol: EpochSolutions,
    weights: ObsWeights | None,
) -> EpochSolutions:
    """`gnss.fde: raim` on the `chi2_fail` epochs of `sol` (their fixes kept): see fde."""

    def rows(s: EpochSolutions) -> fde.EpochRows:
        x = np.concatenate([s.x_ecef_m, s.clock_m], axis=1)
        assert s.chi2 is not None and s.chi2_limit is not None
        return fde.EpochRows(x, s.status, s.used, s.chi2, s.chi2_limit)

    def resolve(ep: npt.NDArray[np.intp], exc: BoolArray, x_start: FloatArray) -> fde.EpochRows:
        w = _sub_weights(weights, ep, exc)
        return rows(_solve_all(batch.take(ep), gnss, solver, opts, w, x_start, True))

    base = np.zeros(batch.valid.shape, bool) if weights is None else weights.exclude
    cand = np.flatnonzero(sol.status == "chi2_fail")
    new_exc, fde_mask = fde.exclusion_loop(
        cand,
        rows(_take_rows(sol, cand)),
        base,
        batch.clock_col,
        len(batch.clock_systems),
        gnss,
        resolve,
    )
    changed = np.flatnonzero(np.any(fde_mask, axis=1))
    if changed.size:  # the epochs that lost satellites, solved with their final exclusions
        w = _sub_weights(weights, changed, new_exc[changed])
        x_all = np.concatenate([sol.x_ecef_m, sol.clock_m], axis=1)
        s = _solve_all(batch.take(changed), gnss, solver, opts, w, x_all[changed], True)
        for f in dataclasses.fields(EpochSolutions):
            v = getattr(sol, f.name)
            if isinstance(v, np.ndarray) and f.name != "fde_excluded":
                v[changed] = getattr(s, f.name)
    sol.fde_excluded = fde_mask
    return sol


def _sub_weights(
    weights: ObsWeights | None, ep: npt.NDArray[np.intp], exclude: BoolArray
) -> ObsWeights:
    """The weights of the sub-batch `ep` with its own exclusions."""
    if weights is None:
        return ObsWeights(exclude, np.ones(exclude.shape))
    return weights.rows(ep).with_exclude(exclude)


def _drop_rows(sol: EpochSolutions, rows: BoolArray) -> None:
    """No position for `rows` (in place): what finalize does to an epoch that is not a fix."""
    for name in ("x_ecef_m", "clock_m", "residual_m", "dop"):
        getattr(sol, name)[rows] = np.nan
    sol.used[rows] = False
    sol.n_sats[rows] = 0


def _test_opts(opts: EpochSolverOptions) -> EpochSolverOptions:
    """The options of the chi-square test: the method's mask, RTKLIB's variances."""
    return EpochSolverOptions(opts.elevation_mask_deg, "rtklib")


def _take_rows(s: EpochSolutions, ep: npt.NDArray[np.intp]) -> EpochSolutions:
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(EpochSolutions):
        v = getattr(s, f.name)
        kw[f.name] = v[ep] if isinstance(v, np.ndarray) else v
    return EpochSolutions(**kw)


def _solve_all(
    batch: EpochBatch,
    gnss: GnssConfig,
    solver: SolverConfig,
    opts: EpochSolverOptions,
    weights: ObsWeights | None = None,
    x0: FloatArray | None = None,
    keep_failed: bool = True,
) -> EpochSolutions:
    n_ep = batch.n_epochs
    n_clk = len(batch.clock_systems)
    n_x = 3 + n_clk
    x = np.zeros((n_ep, n_x)) if x0 is None else x0.copy()
    status = np.full(n_ep, "no_convergence", dtype="<U24")
    for i, s in enumerate(batch.epoch_status):
        if s:
            status[i] = s.split(":")[0]
    n_iter = np.zeros(n_ep, dtype=np.int64)
    active = np.array([not s for s in batch.epoch_status], dtype=bool)
    no_obs = ~np.any(batch.valid, axis=1) & active
    status[no_obs] = "no_valid_obs"
    active &= ~no_obs
    reached = np.zeros(n_ep, dtype=bool)
    if x0 is None:  # every _SEED_EVERY-th epoch from the centre, the others from the nearest
        sub = np.zeros(n_ep, dtype=bool)
        sub[np.flatnonzero(active)[::_SEED_EVERY]] = True
        reached = _coarse(batch, gnss, opts, weights, x, sub)
        on_earth = np.abs(np.linalg.norm(x[:, :3], axis=1) - RE_WGS84_M) < 1e5
        seeded = np.flatnonzero(reached & on_earth)
        if seeded.size:
            near = np.clip(np.searchsorted(seeded, np.arange(n_ep)), 0, seeded.size - 1)
            rest = active & ~reached
            x[rest] = x[seeded[near[rest]]]
            # a system the epoch does not observe keeps its clock at zero (no estimate), as
            # when starting from the centre, not the seed's
            unseen = ~fde.clocks_present(batch.valid, batch.clock_col, n_clk)
            x[:, 3:][rest[:, None] & unseen] = 0.0
    _coarse(batch, gnss, opts, weights, x, active & ~reached)  # the seeds are done
    for it in range(solver.max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        ev = evaluate(batch, idx, x[idx], gnss, opts, weights)
        n_mat, b, _ = normal_equations(ev, n_clk)
        few = ev.used.sum(axis=1) < min_satellites(ev.used, batch.clock_col[idx], n_clk)
        status[idx[few]] = "too_few_sats"
        active[idx[few]] = False
        keep = ~few
        dx, ok = solve_normal(n_mat[keep], b[keep])
        idk = idx[keep]
        status[idk[~ok]] = "singular_geometry"
        active[idk[~ok]] = False
        x[idk[ok]] += dx[ok]
        n_iter[idk] = it + 1
        conv = np.linalg.norm(dx[ok], axis=1) < solver.tol_m
        status[idk[ok][conv]] = "ok"
        active[idk[ok][conv]] = False
    # Levenberg-Marquardt fallback for epochs that did not converge
    for i in np.flatnonzero(active).tolist():
        x[i], st, nit = _levenberg_marquardt(batch, i, x[i], gnss, solver, opts, weights)
        status[i] = st
        n_iter[i] += nit

    return finalize(batch, x, status, n_iter, gnss, solver, opts, weights, keep_failed=keep_failed)


def _coarse(
    batch: EpochBatch,
    gnss: GnssConfig,
    opts: EpochSolverOptions,
    weights: ObsWeights | None,
    x: FloatArray,
    epochs: BoolArray,
) -> BoolArray:
    """The coarse phase on `epochs`, in place: iterate without the elevation mask until the
    step is below _COARSE_STEP_M (so that the mask is first applied near the solution:
    RTKLIB gets the same effect by starting from the previous epoch's fix). Returns the
    epochs that got there."""
    n_clk = len(batch.clock_systems)
    coarse_opts = EpochSolverOptions(None, opts.weighting)
    todo, reached = epochs.copy(), np.zeros_like(epochs)
    for _ in range(_COARSE_MAX_ITER):
        idx = np.flatnonzero(todo)
        if idx.size == 0:
            break
        ev = evaluate(batch, idx, x[idx], gnss, coarse_opts, weights)
        n_mat, b, _ = normal_equations(ev, n_clk)
        dx, ok = solve_normal(n_mat, b)
        x[idx[ok]] += dx[ok]
        small = ok & (np.linalg.norm(np.where(ok[:, None], dx, 0.0), axis=1) < _COARSE_STEP_M)
        reached[idx[small]] = True
        todo[idx[~ok | small]] = False
    return reached


def finalize(
    batch: EpochBatch,
    x: FloatArray,
    status: npt.NDArray[np.str_],
    n_iter: npt.NDArray[np.int64],
    gnss: GnssConfig,
    solver: SolverConfig,
    opts: EpochSolverOptions,
    weights: ObsWeights | None = None,
    cov_ecef_m2: FloatArray | None = None,
    gdop_gate: bool = True,
    validate: bool = True,
    keep_failed: bool | None = None,
    factor_window_s: float | None = None,
    causal: bool = False,
) -> EpochSolutions:
    """Residuals, DOPs, the GDOP gate, the chi-square test (`validate`) and covariances at
    the states `x` (E, 3 + K) in m; epochs whose `status` is not `ok` (or `bridged`, kept as
    is, or `chi2_fail` when `keep_failed`, by default outside compat) get NaN states. The
    covariances are scaled by each epoch's a-posteriori variance factor, or with
    `factor_window_s` by the drive's (`drive_variance_factor`: a graph's marginals)."""
    n_ep = batch.n_epochs
    n_clk = len(batch.clock_systems)
    status = status.copy()
    all_idx = np.arange(n_ep)
    x_eval = np.where(np.isfinite(x), x, 0.0)
    ev = evaluate(batch, all_idx, x_eval, gnss, opts, weights)
    dop_all = dops(ev.los_enu, ev.used, batch.clock_col, n_clk)
    # RTKLIB 2.4.3 checks a GDOP computed with one receiver clock for all systems
    gate = (
        dop_all
        if gnss.compat != "rtklib"
        else dops(ev.los_enu, ev.used, np.zeros_like(batch.clock_col), 1)
    )
    if gdop_gate:
        status[(status == "ok") & ~(gate[:, 0] <= solver.max_gdop)] = "high_gdop"
    chi2 = np.full(n_ep, np.nan)
    limit = np.full(n_ep, np.nan)
    if validate:
        tested = status == "ok"
        ev_t = (
            ev
            if opts.weighting == "rtklib"
            else evaluate(batch, all_idx, x_eval, gnss, _test_opts(opts), weights)
        )
        used_t = ev.used & tested[:, None]
        stat, dof = fde.chi_square(ev.residual_m, ev_t.var_m2, used_t, batch.clock_col, n_clk)
        lim = fde.chi2_limit(dof, gnss)
        chi2 = np.where(tested & (dof >= 1), stat, np.nan)
        limit = np.where(tested & (dof >= 1), lim, np.nan)
        status[tested & (stat > lim)] = "chi2_fail"
    good = status == "ok"
    if keep_failed is None:  # the paper's baselines keep their fixes: flagged, not dropped
        keep_failed = gnss.compat != "rtklib"
    if keep_failed:
        good |= status == "chi2_fail"
    used = ev.used & good[:, None]
    if cov_ecef_m2 is None:
        n_mat, _, _ = normal_equations(ev, n_clk)
        cov = np.full((n_ep, 3, 3), np.nan)
        if np.any(good):
            ok_c = spd_cond(n_mat[good]) < 1e14
            gi = np.flatnonzero(good)[ok_c]
            cov[gi] = np.linalg.inv(n_mat[gi])[:, :3, :3]
    else:
        cov = cov_ecef_m2.copy()
    if gnss.compat != "rtklib":  # RTKLIB reports the a-priori covariance; we scale it
        f_e = unit_variance(ev.residual_m, ev.var_m2, used, batch.clock_col, n_clk)
        if factor_window_s is None:
            k = np.maximum(np.nan_to_num(f_e, nan=1.0), 1.0)
        else:
            k = drive_variance_factor(batch.t_ns, f_e, factor_window_s, causal)
        cov = cov * k[:, None, None]
    # a graph epoch the motion model bridges still holds its (too few) pseudoranges: they
    # are reported used, with their residuals
    keep = good | (status == "bridged")
    x_out = np.where(keep[:, None], x, np.nan)
    used_out = ev.used & keep[:, None]
    return EpochSolutions(
        x_ecef_m=x_out[:, :3],
        clock_m=x_out[:, 3:],
        status=status,
        n_sats=used_out.sum(axis=1),
        n_iter=n_iter,
        used=used_out,
        residual_m=np.where(keep[:, None] & batch.valid, ev.residual_m, np.nan),
        var_m2=ev.var_m2,
        az_deg=np.where(batch.valid, ev.az_deg, np.nan),
        el_deg=np.where(batch.valid, ev.el_deg, np.nan),
        dop=np.where(good[:, None], dop_all, np.nan),
        cov_ecef_m2=cov,
        clock_systems=list(batch.clock_systems),
        chi2=chi2,
        chi2_limit=limit,
        fde_excluded=np.zeros(batch.valid.shape, dtype=bool),
    )


def _cost(ev: Evaluation) -> float:
    return float(np.sum(np.where(ev.used, ev.residual_m**2 / ev.var_m2, 0.0)))


def _levenberg_marquardt(
    batch: EpochBatch,
    i: int,
    x: FloatArray,
    gnss: GnssConfig,
    solver: SolverConfig,
    opts: EpochSolverOptions,
    weights: ObsWeights | None,
) -> tuple[FloatArray, str, int]:
    """Solve one epoch with LM from `x`; returns state, status and iterations."""
    n_clk = len(batch.clock_systems)
    idx = np.array([i])
    xk = np.where(np.isfinite(x), x, 0.0)
    ev = evaluate(batch, idx, xk[None], gnss, opts, weights)
    n_mat, b, _ = normal_equations(ev, n_clk)
    if ev.used.sum() < min_satellites(ev.used, batch.clock_col[idx], n_clk)[0]:
        return xk, "too_few_sats", 0
    lam = 1e-3 * float(np.max(np.diag(n_mat[0])))
    nu = 2.0
    cost = _cost(ev)
    eps = solver.lm_rel_tol
    for it in range(1, solver.lm_max_iter + 1):
        a = n_mat[0] + lam * np.eye(n_mat.shape[1])
        try:
            h = np.linalg.solve(a, b[0])
        except np.linalg.LinAlgError:
            return xk, "singular_geometry", it
        if np.linalg.norm(h) <= eps * (np.linalg.norm(xk) + eps):
            return xk, "ok", it
        x_new = xk + h
        ev_new = evaluate(batch, idx, x_new[None], gnss, opts, weights)
        cost_new = _cost(ev_new)
        denom = float(h @ (lam * h + b[0]))
        rho = (cost - cost_new) / denom if denom > 0 else -1.0
        if rho > 0:
            xk, ev, cost = x_new, ev_new, cost_new
            n_mat, b, _ = normal_equations(ev, n_clk)
            if ev.used.sum() < min_satellites(ev.used, batch.clock_col[idx], n_clk)[0]:
                return xk, "too_few_sats", it
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if np.linalg.norm(h) < solver.tol_m:
                return xk, "ok", it
        else:
            lam *= nu
            nu *= 2.0
    return xk, "no_convergence", solver.lm_max_iter
