"""The drive graph: one set of per-epoch factors shared by the batch smoother (`fgo`), the
online iSAM2 engine (`isam2`) and the fixed-lag smoother (`fixed-lag-ne`).

States per epoch k: position x_k (ECEF Point3, m), velocity v_k (ECEF, m/s), one receiver
clock per system a_k, b_k, ... (s) and a shared clock drift d_k (s/s). Factors: GTSAM
PseudorangeFactors (the numpy model's weights, mask and delays, robust kernels per config),
constant velocity with white-noise acceleration, clock random walk driven by the drift,
drift random walk, and priors at the first epoch. Epochs without enough satellites are
bridged by the motion model (status `bridged`); receiver clock jumps seen in the WLS clocks
cut the clock link (status `clock_jump`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.epoch_solvers import EpochSolutions, EpochSolverOptions, evaluate, finalize
from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation
from fgnss.gnss.observables import EpochBatch
from fgnss.graph.factors import (
    EpochMeasurements,
    clock_factor,
    cv_factor,
    doppler_factors,
    heading_factor,
    jacobian_factor,
    key_clk,
    key_dim,
    key_drift,
    key_pos,
    key_state,
    key_vel,
    pseudorange_factors,
    tie_factor,
    velocity_tie_factor,
    zero_velocity_factor,
)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

# Clocks in seconds (PseudorangeFactor's unit) put entries of (c / sigma)^2 ~ 1e17 next to
# O(1) position ones: Cholesky of the normal equations loses the positions, QR does not.
LINEAR_SOLVER = "MULTIFRONTAL_QR"
log = logging.getLogger(__name__)
MS_M = 1e-3 * CLIGHT_MPS
STATIC_ACCEL_PSD = 1e-8  # m^2/s^3: a stationary antenna does not wander
JUMP_CLOCK_SIGMA_S = 1e-2  # a cut clock link (3000 km): the new clock is free


@dataclass
class EpochInput:
    """What the engine needs of one epoch: its time, pseudoranges (None when there are none)
    and a first guess (the WLS fix when there is one)."""

    t_s: float
    meas: EpochMeasurements | None
    x0_ecef_m: FloatArray | None  # (3,) WLS position or None
    clock0_m: FloatArray | None  # (K,) WLS clocks or None
    stationary: bool = False  # add a zero-velocity factor
    left_ecef: FloatArray | None = None  # INS yaw: the vehicle's left axis (unit, ECEF)


@dataclass
class EpochUpdate:
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    keys: list[int]
    status: str
    n_pr: int = 0  # the last n_pr factors of `graph` are pseudoranges


@dataclass
class Fix:
    """One epoch's estimate as the engine emits it."""

    k: int
    t_s: float
    x_ecef_m: FloatArray
    v_ecef_mps: FloatArray
    clock_m: FloatArray
    status: str
    latency_s: float = 0.0


class DriveGraphBuilder:
    """Turns epochs, one at a time, into new factors and initial values (no optimisation)."""

    def __init__(
        self, cfg: Config, n_clk: int, predict_init: bool = False, kernels: bool = True
    ) -> None:
        """`predict_init`: start each new epoch from the motion model's prediction rather
        than from its WLS fix (online modes, whose state is current; NLOS-biased fixes make
        poor linearisation points for the one update an epoch gets)."""
        self.predict_init = predict_init
        self.g = cfg.graph
        self.kernel = (
            None if cfg.graph.robust_kernel == "none" or not kernels else cfg.graph.robust_kernel
        )
        self.n_clk = n_clk
        self.k = -1
        self.t_prev = 0.0
        self.x = np.zeros(3)
        self.v = np.zeros(3)
        self.clk_s = np.zeros(n_clk)
        self.drift = 0.0
        self.wls_clk: tuple[float, float] | None = None  # (t_s, WLS clock of system 0, m)
        self.wls_rate_mps = 0.0
        self.wls_rate_known = False

    @property
    def started(self) -> bool:
        return self.k >= 0

    def set_state(self, x: FloatArray, v: FloatArray, clk_s: FloatArray, drift: float) -> None:
        """Replace the propagation state with the latest estimate (online modes)."""
        self.x, self.v, self.clk_s, self.drift = x.copy(), v.copy(), clk_s.copy(), drift

    def _clock_jump(self, t_s: float, clock0_m: FloatArray | None) -> bool:
        """Whether the WLS clock stepped by more than `graph.clock_jump_m` from its last value
        propagated with the running drift (receivers that keep their clock within a ms step
        it by whole ms, often several times a minute)."""
        if clock0_m is None or not np.isfinite(clock0_m[0]) or clock0_m[0] == 0.0:
            return False
        c = float(clock0_m[0])
        if self.wls_clk is None:
            self.wls_clk = (t_s, c)
            return False
        t_prev, c_prev = self.wls_clk
        dt = max(t_s - t_prev, 1e-3)
        r = c - c_prev - self.wls_rate_mps * dt
        n_ms = round(r / MS_M)
        jump = False
        if n_ms != 0 and abs(r - n_ms * MS_M) < self.g.clock_jump_m:
            jump = True  # a whole-ms step: the drift is unchanged
        else:
            if abs(r) > self.g.clock_jump_m:  # a drift change or an odd step
                jump = self.wls_rate_known
            self.wls_rate_mps = (c - c_prev) / dt
            self.wls_rate_known = True
        self.wls_clk = (t_s, c)
        return jump

    def add(self, inp: EpochInput, robust_mask: BoolArray | None = None) -> EpochUpdate | None:
        """Factors and values for the next epoch; None until the first WLS fix starts the graph."""
        if not self.started and inp.x0_ecef_m is None:
            return None
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        k = self.k + 1
        status = "ok"
        if k == 0:
            assert inp.x0_ecef_m is not None
            self.x = inp.x0_ecef_m.copy()
            if inp.clock0_m is not None:
                self.clk_s = np.nan_to_num(inp.clock0_m) / CLIGHT_MPS
            sig = np.r_[np.full(3, self.g.prior_pos_m), np.full(3, self.g.prior_vel_mps)]
            graph.add(
                gtsam.PriorFactorVector(
                    key_state(0), np.r_[self.x, np.zeros(3)], gtsam.noiseModel.Diagonal.Sigmas(sig)
                )
            )
            for c in range(self.n_clk):
                graph.add(
                    gtsam.PriorFactorDouble(
                        key_clk(c, 0),
                        float(self.clk_s[c]),
                        gtsam.noiseModel.Isotropic.Sigma(1, 1e-2),
                    )
                )
            graph.add(
                gtsam.PriorFactorDouble(
                    key_drift(0), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 1e-5)
                )
            )
            self._clock_jump(inp.t_s, inp.clock0_m)
        else:
            dt = max(inp.t_s - self.t_prev, 1e-3)
            # prediction, replaced by the WLS fix when there is one
            self.x = self.x + self.v * dt
            self.clk_s = self.clk_s + self.drift * dt
            jump = self._clock_jump(inp.t_s, inp.clock0_m)
            if inp.x0_ecef_m is not None and not self.predict_init:
                self.x = inp.x0_ecef_m.copy()
            if jump and inp.clock0_m is not None:
                self.clk_s = np.nan_to_num(inp.clock0_m) / CLIGHT_MPS
                status = "clock_jump"
            q = STATIC_ACCEL_PSD if inp.stationary else self.g.accel_psd_m2ps3
            graph.add(cv_factor(k, dt, q))
            clk_sigma = JUMP_CLOCK_SIGMA_S / np.sqrt(dt) if jump else self.g.clock_rw_m / CLIGHT_MPS
            for c in range(self.n_clk):
                graph.add(clock_factor(c, k, dt, clk_sigma))
            graph.add(
                gtsam.BetweenFactorDouble(
                    key_drift(k - 1),
                    key_drift(k),
                    0.0,
                    gtsam.noiseModel.Isotropic.Sigma(
                        1, self.g.drift_rw_mps / CLIGHT_MPS * np.sqrt(dt)
                    ),
                )
            )
        graph.add(tie_factor(k))
        graph.add(velocity_tie_factor(k))
        if k > 0 and status != "clock_jump" and inp.meas is not None and self.g.doppler:
            doppler_factors(graph, inp.meas, k, dt, self.g.doppler_sigma_mps, self.kernel)
        if inp.stationary:
            graph.add(zero_velocity_factor(k, self.g.zero_velocity_mps))
        elif inp.left_ecef is not None:
            graph.add(heading_factor(k, inp.left_ecef, self.g.heading_lateral_mps))
        n_meas = 0
        if inp.meas is not None:
            pseudorange_factors(graph, inp.meas, k, self.kernel, robust_mask)
            n_meas = len(inp.meas.pr_m)
        n_sys = 0 if inp.meas is None else len(np.unique(inp.meas.sys_index))
        if n_meas < 3 + max(n_sys, 1):
            status = "bridged"
        values.insert(key_pos(k), gtsam.Point3(*self.x))
        values.insert(key_state(k), np.r_[self.x, self.v])
        values.insert(key_vel(k), self.v.copy())
        for c in range(self.n_clk):
            values.insert(key_clk(c, k), float(self.clk_s[c]))
        values.insert(key_drift(k), float(self.drift))
        keys = [key_pos(k), key_state(k), key_vel(k), key_drift(k)] + [
            key_clk(c, k) for c in range(self.n_clk)
        ]
        self.k, self.t_prev = k, inp.t_s
        return EpochUpdate(graph, values, keys, status, n_meas)


def read_state(
    values: gtsam.Values, k: int, n_clk: int
) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """(x_ecef_m, v_ecef_mps, clocks_s, drift) of epoch k."""
    return (
        np.asarray(values.atPoint3(key_pos(k))),
        np.asarray(values.atVector(key_state(k)))[3:],
        np.array([values.atDouble(key_clk(c, k)) for c in range(n_clk)]),
        float(values.atDouble(key_drift(k))),
    )


@dataclass
class DriveInputs:
    """A prepared drive for the graph modes: per-epoch inputs and robust masks (batch rows)."""

    epochs: list[EpochInput]
    robust_masks: list[BoolArray | None]
    ref: EpochSolutions


def drive_inputs(
    batch: EpochBatch,
    cfg: Config,
    opts: EpochSolverOptions,
    ref: EpochSolutions,
    exclude: BoolArray | None = None,
    var_scale: FloatArray | None = None,
    gated: BoolArray | None = None,
    yaw_rad: FloatArray | None = None,
) -> DriveInputs:
    """Measurements of every epoch, evaluated at the WLS fix `ref` (or, without one, at the
    last fix: the elevation mask and delays hardly move over an outage). Under
    `gating.policy: robust` only the `gated` pseudoranges get the kernel unless
    `graph.robust_all`."""
    t0 = int(batch.t_ns[0])
    ok = ref.status == "ok"
    # the model is evaluated at each epoch's WLS fix, or the last one before it
    last = np.where(ok, np.arange(batch.n_epochs), -1)
    last = np.maximum.accumulate(last)
    have = (last >= 0) & np.array([not s for s in batch.epoch_status])
    idx = np.flatnonzero(have)
    x_eval = np.concatenate([ref.x_ecef_m, np.nan_to_num(ref.clock_m)], axis=1)[last[idx]]
    ev = evaluate(
        batch,
        idx,
        x_eval,
        cfg.gnss,
        opts,
        None if exclude is None else exclude[idx],
        None if var_scale is None else var_scale[idx],
    )
    meas_of: dict[int, EpochMeasurements] = {}
    for j, e in enumerate(idx.tolist()):
        sl = np.flatnonzero(ev.used[j])
        if sl.size:
            pr = batch.pr_corr_m[e, sl] - ev.iono_m[j, sl] - ev.tropo_m[j, sl]
            meas_of[e] = EpochMeasurements(
                pr,
                batch.x_sv_ecef_m[e, sl],
                batch.clock_col[e, sl],
                np.sqrt(ev.var_m2[j, sl]),
                sl,
                batch.doppler_hz[e, sl],
                CLIGHT_MPS / batch.freq_hz[e, sl],
                batch.v_sv_ecef_mps[e, sl],
                x_eval[j, :3].copy(),
            )
    static = is_static(ref, cfg)
    left = None if yaw_rad is None else _left_axes_ecef(ref, yaw_rad)
    out: list[EpochInput] = []
    masks: list[BoolArray | None] = []
    for e in range(batch.n_epochs):
        meas = meas_of.get(e)
        out.append(
            EpochInput(
                (int(batch.t_ns[e]) - t0) * 1e-9,
                meas,
                ref.x_ecef_m[e].copy() if ok[e] else None,
                ref.clock_m[e].copy() if ok[e] else None,
                static,
                None if left is None or not np.all(np.isfinite(left[e])) else left[e],
            )
        )
        mask = None  # None: the kernel on all
        if meas is not None and not cfg.graph.robust_all:
            mask = np.zeros(len(meas.pr_m), bool) if gated is None else gated[e, meas.slots]
        masks.append(mask)
    return DriveInputs(out, masks, ref)


def _enu_rotation_at(x_ecef_m: FloatArray) -> FloatArray:
    """ECEF -> ENU rotation at the median of the fixes `x_ecef_m` (N, 3)."""
    llh = ecef_to_geodetic(np.median(x_ecef_m, axis=0)[None])[0]
    return np.asarray(enu_rotation(np.array([llh[0]]), np.array([llh[1]]))[0])


def _left_axes_ecef(ref: EpochSolutions, yaw_rad: FloatArray) -> FloatArray:
    """(E, 3) the vehicle's left axis in ECEF from the ENU yaw, at the drive's median fix."""
    x = ref.x_ecef_m[ref.status == "ok"]
    if len(x) == 0:
        return np.full((len(yaw_rad), 3), np.nan)
    rot = _enu_rotation_at(x)
    left_enu = np.stack([-np.sin(yaw_rad), np.cos(yaw_rad), np.zeros_like(yaw_rad)], axis=1)
    return np.asarray(left_enu @ rot)


YAW_CHECK_MIN_SPEED_MPS = 2.0
YAW_CHECK_MAX_DEG = 20.0


def check_yaw_convention(run: GraphRun, yaw_rad: FloatArray) -> str:
    """`ok`, or why the yaw disagrees with the solution's course over ground (median over
    epochs faster than 2 m/s): e.g. a heading from north given where ENU yaw is expected."""
    v = run.v_ecef_mps
    good = np.all(np.isfinite(v), axis=1) & np.isfinite(yaw_rad)
    x = run.x_m[good, :3]
    if len(x) < 10:
        return "ok"
    rot = _enu_rotation_at(x)
    v_enu = v[good] @ rot.T
    fast = np.hypot(v_enu[:, 0], v_enu[:, 1]) > YAW_CHECK_MIN_SPEED_MPS
    if fast.sum() < 10:
        return "ok"
    course = np.arctan2(v_enu[fast, 1], v_enu[fast, 0])
    yaw = yaw_rad[good][fast]

    def spread(a: FloatArray) -> float:
        d = np.angle(np.exp(1j * (a - course)))
        return float(np.degrees(np.median(np.abs(d))))

    err = spread(yaw)
    if err <= YAW_CHECK_MAX_DEG:
        return "ok"
    alt = spread(np.pi / 2 - yaw)
    if alt <= YAW_CHECK_MAX_DEG:
        return f"median {err:.0f} deg off; as a heading from north it fits ({alt:.0f} deg)"
    return f"median {err:.0f} deg off the course"


def is_static(ref: EpochSolutions, cfg: Config) -> bool:
    """`graph.motion`, with `auto` deciding from the spread of the WLS fixes."""
    if cfg.graph.motion != "auto":
        return cfg.graph.motion == "static"
    x = ref.x_ecef_m[ref.status == "ok"]
    if len(x) < 10:
        return False
    d = np.linalg.norm(x - np.median(x, axis=0), axis=1)
    return bool(np.percentile(d, 68) < cfg.graph.static_spread_m)


@dataclass
class GraphRun:
    """A graph mode's estimates per epoch (batch rows; NaN before the graph starts)."""

    x_m: FloatArray  # (E, 3 + K): position and clocks (m), as the epoch solvers
    v_ecef_mps: FloatArray
    status: npt.NDArray[np.str_]
    cov_ecef_m2: FloatArray
    latency_s: FloatArray  # (E,) online modes: per-update time
    smoothed_x_m: FloatArray | None = None  # online modes: final smoothed estimates
    fixes: list[Fix] = field(default_factory=list)


def _empty(n_ep: int, n_clk: int) -> GraphRun:
    return GraphRun(
        np.full((n_ep, 3 + n_clk), np.nan),
        np.full((n_ep, 3), np.nan),
        np.full(n_ep, "no_fix_yet", dtype="<U24"),
        np.full((n_ep, 3, 3), np.nan),
        np.full(n_ep, np.nan),
    )


def _store(run: GraphRun, e: int, values: gtsam.Values, k: int, n_clk: int) -> None:
    x, v, c, _ = read_state(values, k, n_clk)
    run.x_m[e] = np.concatenate([x, c * CLIGHT_MPS])
    run.v_ecef_mps[e] = v


def metric_clocks(lin: gtsam.GaussianFactorGraph) -> gtsam.GaussianFactorGraph:
    """The linearised graph with clock and drift columns in m (and m/s) instead of s, so
    that Cholesky (which GTSAM's Marginals uses) sees O(1) entries; positions unchanged."""
    out = gtsam.GaussianFactorGraph()
    for i in range(lin.size()):
        jf = gtsam.JacobianFactor(lin.at(i))
        a, b = jf.jacobian()
        terms: list[tuple[int, FloatArray]] = []
        col = 0
        for key in jf.keys():  # noqa: SIM118 (a gtsam KeyVector)
            dim = key_dim(key)
            blk = a[:, col : col + dim]
            terms.append((key, blk / CLIGHT_MPS if dim == 1 else blk))
            col += dim
        out.add(jacobian_factor(terms, b))
    return out


def optimize(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, rel_tol: float
) -> gtsam.Values:
    """Levenberg-Marquardt with QR (see LINEAR_SOLVER) until the cost falls by less than
    the fraction `rel_tol` (robust kernels make the tail slow: 1e-5 gets cm, 1e-10 um)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(1000)  # the tolerance decides; robust tails are slow
    params.setRelativeErrorTol(rel_tol)
    params.setLinearSolverType(LINEAR_SOLVER)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    if rel_tol < 1e-8:  # LM can stall at its lambda bound near kernel kinks: finish with GN
        gn = gtsam.GaussNewtonParams()
        gn.setLinearSolverType(LINEAR_SOLVER)
        gn.setRelativeErrorTol(rel_tol)
        gn.setMaxIterations(50)
        result = gtsam.GaussNewtonOptimizer(graph, result, gn).optimize()
    return result


def solve_batch_graph(inputs: DriveInputs, cfg: Config, n_clk: int, gnc: bool = False) -> GraphRun:
    """`fgo`: all epochs in one graph, Levenberg-Marquardt, marginal covariances per epoch.
    `gnc`: Gaussian pseudoranges and GTSAM's graduated non-convexity (truncated least
    squares) instead of M-estimators; the motion and clock factors are known inliers."""
    n_ep = len(inputs.epochs)
    run = _empty(n_ep, n_clk)
    builder = DriveGraphBuilder(cfg, n_clk, kernels=not gnc)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    rows: dict[int, int] = {}
    inliers: list[int] = []
    for e, (inp, mask) in enumerate(zip(inputs.epochs, inputs.robust_masks, strict=True)):
        up = builder.add(inp, mask)
        if up is None:
            continue
        n0 = graph.size()
        inliers += range(n0, n0 + up.graph.size() - up.n_pr)
        graph.push_back(up.graph)
        values.insert(up.values)
        rows[builder.k] = e
        run.status[e] = up.status
    if not rows:
        return run
    if gnc:
        lm = gtsam.LevenbergMarquardtParams()
        lm.setLinearSolverType(LINEAR_SOLVER)
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setAllowNonNoiseModelFactors(True)
        params.setKnownInliers(inliers)
        opt = gtsam.GncLMOptimizer(graph, values, params)
        opt.setInlierCostThresholdsAtProbability(0.99)
        result = opt.optimize()
    else:
        result = optimize(graph, values, cfg.graph.batch_rel_tol)
    for k, e in rows.items():
        _store(run, e, result, k, n_clk)
    if cfg.graph.covariance:
        failed = 0
        try:
            marg = gtsam.Marginals(metric_clocks(graph.linearize(result)), result)
        except RuntimeError:
            failed = len(rows)
        else:
            for k, e in rows.items():
                try:
                    run.cov_ecef_m2[e] = marg.marginalCovariance(key_pos(k))
                except RuntimeError:
                    failed += 1
        if failed:
            log.warning("batch graph: no marginal covariance at %d of %d epochs", failed, len(rows))
    return run


class OnlineEngine:
    """Online positioning: `step()` takes one epoch and returns its causal fix at once.

    `mode="isam2"` keeps the whole drive in iSAM2 (smoothed estimates of every epoch at the
    end via `smoothed()`); `mode="fixed-lag"` marginalises states older than `graph.lag_s`
    (bounded memory). Each update adds only the new epoch's factors and values."""

    def __init__(self, cfg: Config, n_clk: int, mode: str = "isam2") -> None:
        self.cfg, self.n_clk, self.mode = cfg, n_clk, mode
        self.builder = DriveGraphBuilder(cfg, n_clk, predict_init=True)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.graph.relinearize_threshold)
        params.relinearizeSkip = cfg.graph.relinearize_skip
        params.setFactorization("QR")
        if mode == "isam2":
            self.isam: gtsam.ISAM2 | None = gtsam.ISAM2(params)
            self.lag: gtsam.IncrementalFixedLagSmoother | None = None
        elif mode == "fixed-lag":
            self.isam = None
            self.lag = gtsam.IncrementalFixedLagSmoother(cfg.graph.lag_s, params)
        else:
            raise ValueError(f"unknown online mode {mode!r}: isam2 | fixed-lag")

    def step(self, inp: EpochInput, robust_mask: BoolArray | None = None) -> Fix | None:
        t0 = time.perf_counter()
        up = self.builder.add(inp, robust_mask)
        if up is None:
            return None
        k = self.builder.k
        if self.isam is not None:
            self.isam.update(up.graph, up.values)
            for _ in range(self.cfg.graph.online_extra_updates):
                self.isam.update()
            # only this epoch's states: the full estimate grows with the drive
            isam = self.isam
            x = np.asarray(isam.calculateEstimatePoint3(key_pos(k)))
            v = np.asarray(isam.calculateEstimateVector(key_state(k)))[3:]
            c = np.array([isam.calculateEstimateDouble(key_clk(i, k)) for i in range(self.n_clk)])
            d = float(isam.calculateEstimateDouble(key_drift(k)))
        else:
            assert self.lag is not None
            stamps = gtsam.FixedLagSmootherKeyTimestampMap()
            for key in up.keys:
                stamps.insert((key, inp.t_s))
            self.lag.update(up.graph, up.values, stamps)
            for _ in range(self.cfg.graph.online_extra_updates):
                self.lag.update()
            x, v, c, d = read_state(self.lag.calculateEstimate(), k, self.n_clk)
        self.builder.set_state(x, v, c, d)
        return Fix(k, inp.t_s, x, v, c * CLIGHT_MPS, up.status, time.perf_counter() - t0)

    def smoothed(self) -> gtsam.Values:
        """The smoothed estimate of all states kept. iSAM2 relinearises only variables that
        moved more than `graph.relinearize_threshold`, which leaves robust-kernel weights
        stale (tens of m on urban drives); so the end state is polished by Levenberg-Marquardt
        on iSAM2's own factors, from iSAM2's estimate."""
        if self.isam is not None:
            return optimize(
                self.isam.getFactorsUnsafe(),
                self.isam.calculateEstimate(),
                self.cfg.graph.batch_rel_tol,
            )
        assert self.lag is not None
        return self.lag.calculateEstimate()


def solve_online(inputs: DriveInputs, cfg: Config, n_clk: int, mode: str) -> GraphRun:
    """Replay a drive through the online engine; the causal fixes are the result, the
    smoothed end state (iSAM2) is kept for the batch-vs-online check."""
    n_ep = len(inputs.epochs)
    run = _empty(n_ep, n_clk)
    eng = OnlineEngine(cfg, n_clk, mode)
    rows: dict[int, int] = {}
    for e, (inp, mask) in enumerate(zip(inputs.epochs, inputs.robust_masks, strict=True)):
        fix = eng.step(inp, mask)
        if fix is None:
            continue
        rows[fix.k] = e
        run.x_m[e] = np.concatenate([fix.x_ecef_m, fix.clock_m])
        run.v_ecef_mps[e] = fix.v_ecef_mps
        run.status[e] = fix.status
        run.latency_s[e] = fix.latency_s
    if mode == "isam2" and rows:
        est = eng.smoothed()
        run.smoothed_x_m = np.full_like(run.x_m, np.nan)
        for k, e in rows.items():
            x, _, c, _ = read_state(est, k, n_clk)
            run.smoothed_x_m[e] = np.concatenate([x, c * CLIGHT_MPS])
    return run


def to_solutions(
    run: GraphRun,
    batch: EpochBatch,
    cfg: Config,
    opts: EpochSolverOptions,
    exclude: BoolArray | None = None,
    var_scale: FloatArray | None = None,
) -> EpochSolutions:
    """Residuals, DOPs and per-satellite outputs at the graph's states (no GDOP gate: the
    motion model carries weak geometry)."""
    status = run.status.copy()
    status[(status == "clock_jump") | (status == "ok_yaw_rejected")] = "ok"
    n_iter = np.zeros(batch.n_epochs, dtype=np.int64)
    sol = finalize(
        batch,
        run.x_m,
        status,
        n_iter,
        cfg.gnss,
        cfg.solver,
        opts,
        exclude,
        var_scale,
        cov_ecef_m2=run.cov_ecef_m2,
        gdop_gate=False,
    )
    flagged = (run.status == "clock_jump") | (run.status == "ok_yaw_rejected")
    sol.status = np.where(flagged & (sol.status == "ok"), run.status, sol.status)
    return sol
