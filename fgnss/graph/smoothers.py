"""The drive graph's smoothers: the batch smoother (`fgo`: Gauss-Newton, Levenberg-Marquardt
as the fallback, marginal covariances per epoch; `fgo-gnc`: graduated non-convexity) and the
online engine (iSAM2 over the whole drive, or the fixed-lag smoother), all on the factors of
`fgnss.graph.builder`."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.tdcp import PairResult
from fgnss.graph.builder import DriveGraphBuilder, EpochInput, Fix, TdcpLink
from fgnss.graph.factors import key_dim, key_pose, relinearize_thresholds
from fgnss.graph.inputs import DriveInputs

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

# Clocks in seconds (PseudorangeFactor's unit) put entries of (c / sigma)^2 ~ 1e17 next to
# O(1) position ones: Cholesky of the normal equations loses the positions, QR does not.
LINEAR_SOLVER = "MULTIFRONTAL_QR"
log = logging.getLogger(__name__)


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
    quat_nav_body: FloatArray | None = None  # (E, 4) x, y, z, w: the estimated attitude
    ecef_r_nav: FloatArray | None = None  # the nav (local ENU) frame's axes in ECEF
    tdcp: list[PairResult] | None = None  # graph.tdcp: each epoch's carrier-phase pair


def _empty(n_ep: int, n_clk: int) -> GraphRun:
    return GraphRun(
        np.full((n_ep, 3 + n_clk), np.nan),
        np.full((n_ep, 3), np.nan),
        np.full(n_ep, "no_fix_yet", dtype="<U24"),
        np.full((n_ep, 3, 3), np.nan),
        np.full(n_ep, np.nan),
    )


def _store(run: GraphRun, e: int, fix: Fix) -> None:
    run.x_m[e] = np.concatenate([fix.x_ecef_m, fix.clock_m])
    _store_attitude(run, e, fix)


def _store_attitude(run: GraphRun, e: int, fix: Fix) -> None:
    if fix.quat_nav_body is None:
        return
    if run.quat_nav_body is None:
        run.quat_nav_body = np.full((len(run.status), 4), np.nan)
    run.quat_nav_body[e] = fix.quat_nav_body
    run.v_ecef_mps[e] = fix.v_ecef_mps


def chrono_ordering(keys: list[int]) -> gtsam.Ordering:
    """Eliminate epoch by epoch (`keys` in time order): a drive graph is a chain, and this
    keeps the fill-in to one epoch's states (LM on tst2019: 3.8 s vs 8.3 s with COLAMD)."""
    order = gtsam.Ordering()
    for key in keys:
        order.push_back(key)
    return order


GN_MAX_ITER = 30


def _gauss_newton(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    rel_tol: float,
    ordering: gtsam.Ordering | None,
) -> tuple[gtsam.Values, bool]:
    """Gauss-Newton with QR; (result, converged within GN_MAX_ITER without raising the cost)."""
    params = gtsam.GaussNewtonParams()
    params.setLinearSolverType(LINEAR_SOLVER)
    params.setRelativeErrorTol(rel_tol)
    params.setMaxIterations(GN_MAX_ITER)
    if ordering is not None:
        params.setOrdering(ordering)
    opt = gtsam.GaussNewtonOptimizer(graph, values, params)
    result = opt.optimize()
    e0, e1 = graph.error(values), graph.error(result)
    return result, bool(np.isfinite(e1) and e1 <= e0 and opt.iterations() < GN_MAX_ITER)


def optimize(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    rel_tol: float,
    ordering: gtsam.Ordering | None = None,
) -> gtsam.Values:
    """Minimise until the cost falls by less than the fraction `rel_tol` per iteration
    (robust kernels make the tail slow: 1e-5 gets cm, 1e-10 um), with QR (see
    LINEAR_SOLVER). From the WLS start Gauss-Newton converges (tst2019: the same fixes as
    Levenberg-Marquardt within 3e-5 m, 14 % faster); where it does not (cost up, or no
    convergence in GN_MAX_ITER), Levenberg-Marquardt takes over from the better point."""
    result, ok = _gauss_newton(graph, values, rel_tol, ordering)
    if ok:
        return result
    start = result if graph.error(result) <= graph.error(values) else values
    params = gtsam.LevenbergMarquardtParams()
    params.setlambdaInitial(1e-9)  # close to the optimum: begin as Gauss-Newton
    if ordering is not None:
        params.setOrdering(ordering)
    params.setMaxIterations(1000)  # the tolerance decides; robust tails are slow
    params.setRelativeErrorTol(rel_tol)
    params.setLinearSolverType(LINEAR_SOLVER)
    result = gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()
    if rel_tol < 1e-8:  # LM can stall at its lambda bound near kernel kinks: finish with GN
        result = _gauss_newton(graph, result, rel_tol, ordering)[0]
    return result


# A displacement factor whose chart bends its translations by more than this (m) at the
# solution is built again there (relinearise_tdcp).
TDCP_BEND_M = 1e-3


def relinearise_tdcp(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    builder: DriveGraphBuilder,
    links: list[TdcpLink],
) -> bool:
    """Carrier-phase displacements are linear in GTSAM's Pose3 chart at their linearisation
    poses, and that chart turns a translation with the rotation: where the solve `values`
    turned a pose by w rad from there (LiDAR odometry does), the factor's translation is off
    by ~w/2 times the pose's distance from its point (hk with odometry and TDCP: fgo-ne
    1.007 m, relinearised once 0.954, twice the same). Replaces (`graph.replace`, at
    `link.index`) each factor bent by more than TDCP_BEND_M with one linearised at
    `values`; whether any was."""
    done = False
    for link in links:
        poses = (values.atPose3(key_pose(link.k - 1)), values.atPose3(key_pose(link.k)))
        bend_m = max(
            0.5 * float(np.linalg.norm(gtsam.Rot3.Logmap(lp.rotation().between(p.rotation()))))
            * float(np.linalg.norm(np.asarray(p.translation()) - np.asarray(lp.translation())))
            for lp, p in zip(link.poses, poses, strict=True)
        )  # fmt: skip
        if bend_m > TDCP_BEND_M:
            graph.replace(link.index, builder.displacement(link, poses))
            done = True
    return done


def optimize_relinearised(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    builder: DriveGraphBuilder,
    links: list[TdcpLink],
    rel_tol: float,
    ordering: gtsam.Ordering,
) -> gtsam.Values:
    """`optimize`, and once more where `relinearise_tdcp` rebuilt a displacement factor."""
    result = optimize(graph, values, rel_tol, ordering)
    if relinearise_tdcp(graph, result, builder, links):
        result = optimize(graph, result, rel_tol, ordering)
    return result


def pose_cov_ecef(
    builder: DriveGraphBuilder, rot: npt.ArrayLike, cov6: npt.ArrayLike
) -> FloatArray:
    """ECEF covariance (3x3, m^2) of a pose's translation from its 6x6 tangent covariance
    and its rotation `rot` (nav <- body; GTSAM moves the translation along the body axes)."""
    rot = np.asarray(rot, dtype=np.float64)
    c_nav = rot @ np.asarray(cov6)[3:, 3:] @ rot.T
    r = builder.frame.ecef_r_nav if builder.frame is not None else np.eye(3)
    return np.asarray(r @ c_nav @ r.T)


def _epochs(inputs: DriveInputs, label: str, progress: bool) -> Any:
    """The drive's (input, robust mask) pairs, with a progress bar named `label`."""
    from tqdm import tqdm

    pairs = zip(inputs.epochs, inputs.robust_masks, strict=True)
    return tqdm(pairs, total=len(inputs.epochs), desc=label, unit="epoch", disable=not progress,
                leave=False)  # fmt: skip


def solve_batch_graph(
    inputs: DriveInputs,
    cfg: Config,
    n_clk: int,
    gnc: bool = False,
    progress: bool = False,
    name: str = "fgo",
) -> GraphRun:
    """`fgo`: all epochs in one graph, Levenberg-Marquardt, marginal covariances per epoch.
    `gnc`: Gaussian pseudoranges and GTSAM's graduated non-convexity (truncated least
    squares) instead of M-estimators; the motion and clock factors are known inliers."""
    n_ep = len(inputs.epochs)
    run = _empty(n_ep, n_clk)
    builder = DriveGraphBuilder(cfg, n_clk, kernels=not gnc, static_drive=inputs.static)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    rows: dict[int, int] = {}
    inliers: list[int] = []
    keys: list[int] = []
    tdcp: list[TdcpLink] = []  # index in `graph`
    for e, (inp, mask) in enumerate(_epochs(inputs, f"{name}: building the graph", progress)):
        up = builder.add(inp, mask)
        if up is None:
            continue
        keys += up.keys
        n0 = graph.size()
        if up.tdcp is not None:
            tdcp.append(replace(up.tdcp, index=n0 + up.tdcp.index))
        inliers += range(n0, n0 + up.graph.size() - up.n_pr)
        graph.push_back(up.graph)
        values.insert(up.values)
        rows[builder.k] = e
        run.status[e] = up.status
    if not rows:
        return run
    if progress:  # GTSAM's optimisers report nothing while they run: say what is going on
        from tqdm import tqdm

        how = "graduated non-convexity (TLS)" if gnc else "Gauss-Newton / Levenberg-Marquardt"
        tqdm.write(f"{name}: optimising {len(rows)} epochs, {graph.size()} factors ({how})")
    if gnc:
        result = _gnc(graph, values, keys, inliers, cfg.graph.gnc_step)
    else:
        result = optimize_relinearised(graph, values, builder, tdcp, cfg.graph.batch_rel_tol,
                                       chrono_ordering(keys))  # fmt: skip
    for k, e in rows.items():
        _store(run, e, builder.fix(builder.read(result, k), k, 0.0, ""))
    run.ecef_r_nav = None if builder.frame is None else builder.frame.ecef_r_nav
    if cfg.graph.covariance:
        _marginal_covariances(run, graph, result, builder, keys, rows)
    return run


GNC_INNER_ITERATIONS = 1


def _gnc(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    keys: list[int],
    inliers: list[int],
    step: float,
) -> gtsam.Values:
    """GTSAM's graduated non-convexity with the truncated-least-squares loss, the non-pseudo-
    range factors known inliers. Each step of the continuation re-weights and then takes
    GNC_INNER_ITERATIONS Gauss-Newton step(s) (QR, in time order) instead of solving to
    convergence with Levenberg-Marquardt, and the continuation grows super-linearly: on
    tst2019 that is 15.5 s instead of 50 s, at a lower error (3D MAE 15.5 m vs 19.2 m; two
    inner steps give the same fixes within 2e-5 m). The continuation steps by `step`
    (`graph.gnc_step`; GTSAM's default 1.4: tst2019 23 steps, 12.45 m; 3.0: 9 steps, 11.69 m)."""
    gn = gtsam.GaussNewtonParams()
    gn.setLinearSolverType(LINEAR_SOLVER)
    gn.setOrdering(chrono_ordering(keys))
    gn.setMaxIterations(GNC_INNER_ITERATIONS)
    params = gtsam.GncGaussNewtonParams(gn)
    params.setLossType(gtsam.GncLossType.TLS)
    params.setScheduler(gtsam.GncScheduler.SuperLinear)
    params.setLambdaStep(step)
    params.setAllowNonNoiseModelFactors(True)
    params.setKnownInliers(inliers)
    opt = gtsam.GncGaussNewtonOptimizer(graph, values, params)
    opt.setInlierCostThresholdsAtProbability(0.99)
    return opt.optimize()


def _marginal_covariances(
    run: GraphRun,
    graph: gtsam.NonlinearFactorGraph,
    result: gtsam.Values,
    builder: DriveGraphBuilder,
    keys: list[int],
    rows: dict[int, int],
) -> None:
    """Each epoch's position covariance (ECEF m^2) into `run`. QR throughout: elimination in
    time order (the Bayes tree's marginalCovariance uses Cholesky, which loses the positions
    next to clocks in seconds), then `tree_marginals`; equal to the dense inverse within 1e-9
    (tests/test_graph.py)."""
    try:
        tree = graph.linearize(result).eliminateMultifrontal(
            chrono_ordering(keys), gtsam.EliminateQR
        )
        cov6 = tree_marginals(tree, {key_pose(k) for k in rows})
    except (RuntimeError, np.linalg.LinAlgError):
        cov6 = {}
    failed = 0
    for k, e in rows.items():
        c = cov6.get(key_pose(k))
        if c is None or not np.all(np.isfinite(c)):
            failed += 1
            continue
        rot = result.atPose3(key_pose(k)).rotation().matrix()
        run.cov_ecef_m2[e] = pose_cov_ecef(builder, rot, c)
    if failed:
        log.warning("batch graph: no marginal covariance at %d of %d epochs", failed, len(rows))


def tree_marginals(tree: gtsam.GaussianBayesTree, wanted: set[int]) -> dict[int, FloatArray]:
    """The marginal covariance of each `wanted` key (tangent units) from a Bayes tree, from
    the roots down: a clique's conditional R x_F + S x_S = d (whitened: QR's conditionals
    carry unit noise) gives, with G = R^-1 S, cov(F) = R^-1 R^-T + G cov(S) G^T and
    cov(F, S) = -G cov(S); every separator is within its parent clique's keys. The R^-1 of
    one shape are inverted in one call. tst2019 (3,519 cliques): 0.33 s against 0.7 s for
    GTSAM's marginalFactor per epoch."""
    cliques: list[tuple[Any, int]] = []  # (clique, its parent's index), parents first
    todo: list[tuple[Any, int]] = [(r, -1) for r in tree.roots()]
    while todo:
        clique, parent = todo.pop()
        cliques.append((clique.conditional(), parent))
        todo += [(clique[i], len(cliques) - 1) for i in range(clique.nrChildren())]
    r_mats = [c.R() for c, _ in cliques]
    r_inv: list[FloatArray] = [np.empty(0)] * len(cliques)
    for n in {r.shape[0] for r in r_mats}:
        at = [i for i, r in enumerate(r_mats) if r.shape[0] == n]
        for i, inv in zip(at, np.linalg.inv(np.stack([r_mats[i] for i in at])), strict=True):
            r_inv[i] = inv
    out: dict[int, FloatArray] = {}
    dims: dict[int, int] = {}
    joint: list[tuple[dict[int, int], FloatArray]] = []  # per clique: its keys' offsets, cov
    for (cond, parent), ri in zip(cliques, r_inv, strict=True):
        ks = list(cond.keys())
        n_f = ri.shape[0]
        offs: dict[int, int] = {}
        o = 0
        for k in ks:
            offs[k], dims[k] = o, key_dim(k)
            o += dims[k]
        cov = np.empty((o, o))
        cov[:n_f, :n_f] = ri @ ri.T
        if o > n_f:  # a separator: its covariance is in the parent's
            p_offs, p_cov = joint[parent]
            idx = [i for k in ks if offs[k] >= n_f for i in range(p_offs[k], p_offs[k] + dims[k])]
            c_ss = p_cov[idx][:, idx]
            g = ri @ cond.S()
            c_fs = -g @ c_ss
            cov[:n_f, :n_f] -= c_fs @ g.T
            cov[:n_f, n_f:] = c_fs
            cov[n_f:, :n_f] = c_fs.T
            cov[n_f:, n_f:] = c_ss
        joint.append((offs, cov))
        for k in ks:
            if k in wanted and offs[k] < n_f:
                out[k] = cov[offs[k] : offs[k] + dims[k], offs[k] : offs[k] + dims[k]]
    return out


class OnlineEngine:
    """Online positioning: `step()` takes one epoch and returns its causal fix at once.

    `mode="isam2"` keeps the whole drive in iSAM2 (smoothed estimates of every epoch at the
    end via `smoothed()`): each update adds only the new epoch's factors and relinearises
    the states it moved past `graph.relinearize_threshold` metres of range
    (`relinearize_thresholds`; the kernels' weights follow only then). `mode="fixed-lag"`
    keeps the last `graph.lag_s` (older states marginalised: bounded memory) and solves that
    window again (Levenberg-Marquardt, every kernel's weight from the current estimate) at
    every epoch. tst2019 causal MAE 3D: iSAM2 9.61 m, fixed-lag 9.34, batch 6.92 (iSAM2 was
    18.8 while its clocks never relinearised; GTSAM's IncrementalFixedLagSmoother 22.8)."""

    def __init__(
        self, cfg: Config, n_clk: int, mode: str = "isam2", static_drive: bool = False
    ) -> None:
        self.cfg, self.n_clk, self.mode = cfg, n_clk, mode
        self.builder = DriveGraphBuilder(cfg, n_clk, predict_init=True, static_drive=static_drive)
        self.keys: list[int] = []  # iSAM2: every state key in time order (smoothed())
        self.tdcp: list[TdcpLink] = []  # iSAM2: the displacement factors (index in iSAM2's)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(
            relinearize_thresholds(cfg.graph.relinearize_threshold, n_clk)
        )
        params.relinearizeSkip = cfg.graph.relinearize_skip
        params.setFactorization("QR")
        # relinearisation checked from the newest clique down, only as deep as states moved:
        # the whole-tree check each update grew with the drive (tst2019 median 11 -> 4 ms)
        params.enablePartialRelinearizationCheck = True
        if mode == "isam2":
            self.isam: gtsam.ISAM2 | None = gtsam.ISAM2(params)
            self.lag: gtsam.BatchFixedLagSmoother | None = None
        elif mode == "fixed-lag":
            self.isam = None
            lm = gtsam.LevenbergMarquardtParams()
            lm.setLinearSolverType(LINEAR_SOLVER)
            lm.setlambdaInitial(1e-9)  # from the last estimate: begin as Gauss-Newton
            lm.setRelativeErrorTol(cfg.graph.batch_rel_tol)
            self.lag = gtsam.BatchFixedLagSmoother(cfg.graph.lag_s, lm)
        else:
            raise ValueError(f"unknown online mode {mode!r}: isam2 | fixed-lag")

    def step(self, inp: EpochInput, robust_mask: BoolArray | None = None) -> Fix | None:
        t0 = time.perf_counter()
        up = self.builder.add(inp, robust_mask)
        if up is None:
            return None
        k = self.builder.k
        if self.isam is not None:
            self.keys += up.keys
            res = self.isam.update(up.graph, up.values)
            if up.tdcp is not None:
                at = res.getNewFactorsIndices()[up.tdcp.index]
                self.tdcp.append(replace(up.tdcp, index=at))
            for _ in range(self.cfg.graph.online_extra_updates):
                self.isam.update()
            # only this epoch's states: the full estimate grows with the drive
            st = self.builder.read(self.isam, k)
        else:
            assert self.lag is not None
            stamps = gtsam.FixedLagSmootherKeyTimestampMap()
            for key in up.keys:
                stamps.insert((key, inp.t_s))
            self.lag.update(up.graph, up.values, stamps)  # the window solved to convergence
            window = self.lag.calculateEstimate()
            st = self.builder.read(window, k)
        self.builder.set_state(st)
        cov = None
        try:  # the causal covariance of this epoch's position, at the state just read
            assert st.rot_nav_body is not None  # read() always sets it
            if self.isam is not None:
                cov6 = self.isam.marginalCovariance(key_pose(k))
            else:  # the window's factors (its marginal prior included) at their estimate
                assert self.lag is not None
                marg = gtsam.Marginals(self.lag.getFactors(), window)
                cov6 = marg.marginalCovariance(key_pose(k))
            cov = pose_cov_ecef(self.builder, st.rot_nav_body, cov6)
        except RuntimeError:  # an indefinite marginal: no covariance for this epoch
            cov = None
        fix = self.builder.fix(st, k, inp.t_s, up.status, time.perf_counter() - t0)
        fix.cov_ecef_m2 = cov
        return fix

    def smoothed(self) -> gtsam.Values:
        """The smoothed estimate of all states kept. iSAM2 relinearises only variables that
        moved more than `graph.relinearize_threshold`, which leaves robust-kernel weights
        stale (tens of m on urban drives); so the end state is polished as the batch solves
        (`optimize_relinearised`) on iSAM2's own factors, from iSAM2's estimate."""
        if self.isam is not None:
            graph = gtsam.NonlinearFactorGraph()
            graph.push_back(self.isam.getFactorsUnsafe())  # a copy: iSAM2's stay as they are
            return optimize_relinearised(graph, self.isam.calculateEstimate(), self.builder,
                                         self.tdcp, self.cfg.graph.batch_rel_tol,
                                         chrono_ordering(self.keys))  # fmt: skip
        assert self.lag is not None
        return self.lag.calculateEstimate()


def solve_online(
    inputs: DriveInputs,
    cfg: Config,
    n_clk: int,
    mode: str,
    progress: bool = False,
    name: str = "isam2",
) -> GraphRun:
    """Replay a drive through the online engine; the causal fixes are the result, the
    smoothed end state (iSAM2) is kept for the batch-vs-online check."""
    n_ep = len(inputs.epochs)
    run = _empty(n_ep, n_clk)
    eng = OnlineEngine(cfg, n_clk, mode, inputs.static)
    rows: dict[int, int] = {}
    for e, (inp, mask) in enumerate(_epochs(inputs, f"{name}: epoch by epoch", progress)):
        fix = eng.step(inp, mask)
        if fix is None:
            continue
        rows[fix.k] = e
        run.x_m[e] = np.concatenate([fix.x_ecef_m, fix.clock_m])
        run.v_ecef_mps[e] = fix.v_ecef_mps
        run.status[e] = fix.status
        run.latency_s[e] = fix.latency_s
        _store_attitude(run, e, fix)
        if fix.cov_ecef_m2 is not None:
            run.cov_ecef_m2[e] = fix.cov_ecef_m2
    if eng.builder.frame is not None:
        run.ecef_r_nav = eng.builder.frame.ecef_r_nav
    if mode == "isam2" and rows:
        est = eng.smoothed()
        run.smoothed_x_m = np.full_like(run.x_m, np.nan)
        for k, e in rows.items():
            fix = eng.builder.fix(eng.builder.read(est, k), k, 0.0, "")
            run.smoothed_x_m[e] = np.concatenate([fix.x_ecef_m, fix.clock_m])
    return run
