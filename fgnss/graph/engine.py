"""The drive graph: one set of per-epoch factors shared by the batch smoother (`fgo`), the
online iSAM2 engine (`isam2`) and the fixed-lag smoother (`fixed-lag-ne`).

States per epoch k, in a local ENU frame (nav) anchored at the first fix (`ecef_T_nav`):
the body pose p_k (Pose3), the ECEF velocity v_k (Vector3: the Doppler factors' and the
motion model's key), one receiver clock per system a_k, b_k, ... (s) and a shared clock
drift d_k (s/s).
Factors: GTSAM PseudorangeFactorArms (the numpy model's weights, mask and delays, the
antenna lever arm, robust kernels per config), DopplerFactors, constant velocity with
white-noise acceleration, zero velocity at stationary epochs, the INS attitude as a prior on
the pose and a non-holonomic constraint, clock random walk driven by the drift, drift random
walk, and priors at the first epoch. Epochs without enough satellites are
bridged by the motion model (status `bridged`); receiver clock jumps seen in the WLS clocks
cut the clock link (status `clock_jump`); a time gap longer than `graph.max_gap_s` starts a
new segment with first-epoch priors at the next WLS fix (status `gap_restart`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.epoch_solvers import (
    EpochSolutions,
    EpochSolverOptions,
    evaluate,
    finalize,
    ref_fixes,
)
from fgnss.gnss.frames import rot_rpy, rotation_to_quat_xyzw
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.velocity import DopplerVelocity, doppler_velocity
from fgnss.graph.factors import (
    EpochMeasurements,
    attitude_prior,
    clock_factor,
    cv_factor,
    doppler_factors,
    key_clk,
    key_drift,
    key_pose,
    key_vel,
    measurements_from,
    nonholonomic_factor,
    pseudorange_factors,
    zero_velocity_factor,
)
from fgnss.graph.guards import StopDetector, enu_rotation_at, yaw_verdict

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
    yaw_rad: float | None = None  # INS yaw (ENU, counter-clockwise from East)
    v0_ecef_mps: FloatArray | None = None  # Doppler velocity: the batch modes' first guess


@dataclass(frozen=True)
class NavFrame:
    """The drive graph's local ENU frame, anchored at `anchor_ecef_m` (the first fix)."""

    anchor_ecef_m: FloatArray
    ecef_r_nav: FloatArray  # (3, 3): nav (ENU) vectors to ECEF

    @classmethod
    def at(cls, x_ecef_m: FloatArray) -> NavFrame:
        return cls(x_ecef_m.copy(), enu_rotation_at(x_ecef_m[None]).T)

    def to_nav(self, x_ecef_m: FloatArray) -> FloatArray:
        return np.asarray(self.ecef_r_nav.T @ (x_ecef_m - self.anchor_ecef_m))

    def to_ecef(self, x_nav_m: FloatArray) -> FloatArray:
        return np.asarray(self.anchor_ecef_m + self.ecef_r_nav @ x_nav_m)

    def ecef_t_nav(self) -> gtsam.Pose3:
        return gtsam.Pose3(gtsam.Rot3(self.ecef_r_nav), gtsam.Point3(*self.anchor_ecef_m))


def nav_r_body(yaw_rad: float | None) -> FloatArray:
    """Body (x forward, y left, z up) to nav rotation of a level vehicle with this ENU yaw."""
    return np.eye(3) if yaw_rad is None else rot_rpy(0.0, 0.0, yaw_rad)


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
    cov_ecef_m2: FloatArray | None = None  # 3x3 position covariance (online: causal)
    quat_nav_body: FloatArray | None = None  # (x, y, z, w): body attitude in the nav frame


@dataclass
class State:
    """One epoch's estimate in the builder's terms: nav position and velocity, clocks (s),
    drift (s/s)."""

    x_nav_m: FloatArray
    v_nav_mps: FloatArray
    clk_s: FloatArray
    drift: float
    rot_nav_body: FloatArray | None = None  # 3x3 body attitude in the nav (ENU) frame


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
        self.frame: NavFrame | None = None
        self.x = np.zeros(3)  # nav frame
        self.v = np.zeros(3)
        self.clk_s = np.zeros(n_clk)
        self.drift = 0.0
        self.prev_stationary = False
        self.prev_values = gtsam.Values()  # the last epoch's first guesses (clock factors)
        self.prev_clk_s = np.zeros(n_clk)
        self.prev_drift = 0.0
        self.prev_pose_lin = gtsam.Pose3()  # the last epoch's linearisation point (motion)
        self.prev_v_lin = np.zeros(3)
        self.lever_m = np.asarray(cfg.graph.lever_arm_m, dtype=float)
        self.att_sigma_rad = np.radians(np.asarray(cfg.graph.attitude_sigma_deg, dtype=float))
        self.wls_clk: tuple[float, float] | None = None  # (t_s, WLS clock of system 0, m)
        self.wls_rate_mps = 0.0
        self.wls_rate_known = False

    @property
    def started(self) -> bool:
        return self.k >= 0

    def _arm_nav(self, yaw_rad: float | None) -> FloatArray:
        """The antenna's offset from the body origin in the nav frame (zero without a yaw)."""
        if yaw_rad is None:
            return np.zeros(3)
        return np.asarray(nav_r_body(yaw_rad) @ self.lever_m)

    def set_state(self, st: State) -> None:
        """Replace the propagation state with the latest estimate (online modes)."""
        self.x, self.v = st.x_nav_m.copy(), st.v_nav_mps.copy()
        self.clk_s, self.drift = st.clk_s.copy(), st.drift

    def read(self, values: gtsam.Values | gtsam.ISAM2, k: int) -> State:
        """Epoch k's estimate from Values or (only its own keys) from an ISAM2."""
        if isinstance(values, gtsam.ISAM2):
            pose = values.calculateEstimatePose3(key_pose(k))
            v = np.asarray(values.calculateEstimateVector(key_vel(k)))
            clk = [values.calculateEstimateDouble(key_clk(c, k)) for c in range(self.n_clk)]
            drift = values.calculateEstimateDouble(key_drift(k))
        else:
            pose = values.atPose3(key_pose(k))
            v = np.asarray(values.atVector(key_vel(k)))
            clk = [values.atDouble(key_clk(c, k)) for c in range(self.n_clk)]
            drift = values.atDouble(key_drift(k))
        assert self.frame is not None
        v_nav = self.frame.ecef_r_nav.T @ v
        rot = np.asarray(pose.rotation().matrix())
        return State(np.asarray(pose.translation()), v_nav, np.array(clk), float(drift), rot)

    def fix(self, st: State, k: int, t_s: float, status: str, latency_s: float = 0.0) -> Fix:
        """The ECEF fix of a state."""
        assert self.frame is not None
        quat = None
        if st.rot_nav_body is not None:
            quat = rotation_to_quat_xyzw(st.rot_nav_body)
        return Fix(
            k,
            t_s,
            self.frame.to_ecef(st.x_nav_m),
            self.frame.ecef_r_nav @ st.v_nav_mps,
            st.clk_s * CLIGHT_MPS,
            status,
            latency_s,
            quat_nav_body=quat,
        )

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
        k = self.k + 1
        restart = k > 0 and inp.t_s - self.t_prev > self.g.max_gap_s
        if restart and inp.x0_ecef_m is None:  # no motion model across the gap: wait for a fix
            return None
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        status = "gap_restart" if restart else "ok"
        dt = 0.0
        clk_sigma = 0.0
        cv_q = 0.0
        if k == 0 or restart:  # a new segment: priors about the fix, no links to the last
            assert inp.x0_ecef_m is not None
            if k == 0:
                self.frame = NavFrame.at(inp.x0_ecef_m)
            assert self.frame is not None
            self.x = self.frame.to_nav(inp.x0_ecef_m) - self._arm_nav(inp.yaw_rad)
            self.v = np.zeros(3)
            self.drift = 0.0
            self.wls_clk = None
            self.wls_rate_known = False
            if inp.clock0_m is not None:
                self.clk_s = np.nan_to_num(inp.clock0_m) / CLIGHT_MPS
            graph.add(
                gtsam.PoseTranslationPrior3D(
                    key_pose(k),
                    gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*self.x)),
                    gtsam.noiseModel.Isotropic.Sigma(3, self.g.prior_pos_m),
                )
            )
            graph.add(
                gtsam.PriorFactorVector(
                    key_vel(k),
                    np.zeros(3),
                    gtsam.noiseModel.Isotropic.Sigma(3, self.g.prior_vel_mps),
                )
            )
            for c in range(self.n_clk):
                graph.add(
                    gtsam.PriorFactorDouble(
                        key_clk(c, k),
                        float(self.clk_s[c]),
                        gtsam.noiseModel.Isotropic.Sigma(1, 1e-2),
                    )
                )
            graph.add(
                gtsam.PriorFactorDouble(
                    key_drift(k), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 1e-5)
                )
            )
            self._clock_jump(inp.t_s, inp.clock0_m)
        else:
            assert self.frame is not None
            dt = max(inp.t_s - self.t_prev, 1e-3)
            # prediction, replaced by the WLS fix when there is one
            self.x = self.x + self.v * dt
            self.clk_s = self.clk_s + self.drift * dt
            jump = self._clock_jump(inp.t_s, inp.clock0_m)
            if inp.x0_ecef_m is not None and not self.predict_init:
                self.x = self.frame.to_nav(inp.x0_ecef_m) - self._arm_nav(inp.yaw_rad)
            if inp.v0_ecef_mps is not None and not self.predict_init:
                self.v = self.frame.ecef_r_nav.T @ inp.v0_ecef_mps
            if jump and inp.clock0_m is not None:
                self.clk_s = np.nan_to_num(inp.clock0_m) / CLIGHT_MPS
                status = "clock_jump"
            still = inp.stationary and self.prev_stationary
            q = STATIC_ACCEL_PSD if still else self.g.accel_psd_m2ps3
            cv_q = q
            clk_sigma = JUMP_CLOCK_SIGMA_S / np.sqrt(dt) if jump else self.g.clock_rw_m / CLIGHT_MPS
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
        frame = self.frame
        assert frame is not None
        # the body pose: attitude from the INS yaw (level vehicle), the lever arm rotated by it
        rot = nav_r_body(inp.yaw_rad)
        lever = self.lever_m if inp.yaw_rad is not None else np.zeros(3)
        # the motion factor's linearisation point: the model's evaluation point when there is
        # one (the same in batch and online), else the prediction
        t_lin = self.x
        if inp.meas is not None and inp.meas.x_eval_ecef_m is not None:
            t_lin = frame.to_nav(inp.meas.x_eval_ecef_m) - self._arm_nav(inp.yaw_rad)
        graph.add(attitude_prior(k, rot, self.att_sigma_rad))
        pose_lin = gtsam.Pose3(gtsam.Rot3(rot), gtsam.Point3(*t_lin))
        v_lin = frame.ecef_r_nav @ self.v
        if k > 0 and not restart:
            graph.add(
                cv_factor(
                    k,
                    dt,
                    cv_q,
                    frame.ecef_r_nav,
                    (self.prev_pose_lin, pose_lin),
                    (self.prev_v_lin, v_lin),
                )
            )
        self.prev_pose_lin, self.prev_v_lin = pose_lin, v_lin
        linked = k > 0 and not restart
        if linked and status != "clock_jump" and inp.meas is not None and self.g.doppler:
            doppler_factors(graph, inp.meas, k, dt, self.g.doppler_sigma_mps, self.kernel)
        if inp.stationary:
            graph.add(zero_velocity_factor(k, self.g.zero_velocity_mps))
        elif inp.yaw_rad is not None and self.g.nonholonomic:
            graph.add(
                nonholonomic_factor(k, inp.yaw_rad, self.g.heading_lateral_mps, frame.ecef_r_nav)
            )
        values.insert(key_pose(k), gtsam.Pose3(gtsam.Rot3(rot), gtsam.Point3(*self.x)))
        values.insert(key_vel(k), v_lin)
        for c in range(self.n_clk):
            values.insert(key_clk(c, k), float(self.clk_s[c]))
        values.insert(key_drift(k), float(self.drift))
        if linked:  # linearised at this and the last epoch's first guesses (no scalar inserts)
            lp = gtsam.Values()
            lp.insert(self.prev_values)
            lp.insert(values)
            for c in range(self.n_clk):
                graph.add(
                    clock_factor(
                        c,
                        k,
                        dt,
                        clk_sigma,
                        lp,
                        float(self.prev_clk_s[c]),
                        self.prev_drift,
                        float(self.clk_s[c]),
                    )
                )
        self.prev_values = values
        self.prev_clk_s, self.prev_drift = self.clk_s.copy(), float(self.drift)
        n_meas = 0
        if inp.meas is not None:
            arm = (lever, frame.ecef_t_nav())
            pseudorange_factors(graph, inp.meas, k, self.kernel, robust_mask, arm)
            n_meas = len(inp.meas.pr_m)
        n_sys = 0 if inp.meas is None else len(np.unique(inp.meas.sys_index))
        if n_meas < 3 + max(n_sys, 1):
            status = "bridged"
        keys = [key_pose(k), key_vel(k), key_drift(k)] + [key_clk(c, k) for c in range(self.n_clk)]
        self.k, self.t_prev = k, inp.t_s
        self.prev_stationary = inp.stationary
        return EpochUpdate(graph, values, keys, status, n_meas)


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
    last_fix_m: FloatArray | None = None,
) -> DriveInputs:
    """Measurements of every epoch, evaluated at the WLS fix `ref` (or, without one, at the
    last fix: the elevation mask and delays hardly move over an outage; `last_fix_m` =
    (x, y, z, clocks) in m is the last fix before this batch, for live epoch-by-epoch use).
    Under `gating.policy: robust` only the `gated` pseudoranges get the kernel unless
    `graph.robust_all`."""
    t0 = int(batch.t_ns[0])
    ok = ref_fixes(ref)
    # the model is evaluated at each epoch's WLS fix, or the last one before it
    last = np.where(ok, np.arange(batch.n_epochs), -1)
    last = np.maximum.accumulate(last)
    fixes = np.concatenate([ref.x_ecef_m, np.nan_to_num(ref.clock_m)], axis=1)
    if last_fix_m is not None:  # row -1: the fix before the batch
        fixes = np.vstack([fixes, last_fix_m[None]])
    have = (last >= (-1 if last_fix_m is not None else 0)) & np.array(
        [not s for s in batch.epoch_status]
    )
    idx = np.flatnonzero(have)
    x_eval = fixes[last[idx]]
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
        m = measurements_from(batch, ev, j, e, x_eval[j])
        if m is not None:
            meas_of[e] = m
    vel = doppler_velocity(batch, ref.x_ecef_m, ok)
    stationary = stationary_epochs(batch, ref, cfg, vel)
    out: list[EpochInput] = []
    masks: list[BoolArray | None] = []
    for e in range(batch.n_epochs):
        meas = meas_of.get(e)
        yaw = None if yaw_rad is None or not np.isfinite(yaw_rad[e]) else float(yaw_rad[e])
        out.append(
            EpochInput(
                (int(batch.t_ns[e]) - t0) * 1e-9,
                meas,
                ref.x_ecef_m[e].copy() if ok[e] else None,
                ref.clock_m[e].copy() if ok[e] else None,
                bool(stationary[e]),
                yaw,
                vel.v_ecef_mps[e].copy() if np.all(np.isfinite(vel.v_ecef_mps[e])) else None,
            )
        )
        mask = None  # None: the kernel on all
        if meas is not None and not cfg.graph.robust_all:
            mask = np.zeros(len(meas.pr_m), bool) if gated is None else gated[e, meas.slots]
        masks.append(mask)
    return DriveInputs(out, masks, ref)


def check_yaw_convention(run: GraphRun, yaw_rad: FloatArray) -> str:
    """`ok`, or why the yaw disagrees with the solution's course over ground (median over
    epochs faster than 2 m/s): e.g. a heading from north given where ENU yaw is expected."""
    return yaw_verdict(run.x_m[:, :3], run.v_ecef_mps, yaw_rad)


def stationary_epochs(
    batch: EpochBatch, ref: EpochSolutions, cfg: Config, vel: DopplerVelocity | None = None
) -> BoolArray:
    """Per epoch, whether the receiver stands still: every epoch of a static drive
    (`is_static`), else the epochs of every slow run `StopDetector` declares a stop, from the
    run's start (a car at a light or a stop)."""
    n = batch.n_epochs
    if is_static(ref, cfg):
        return np.ones(n, bool)
    if not cfg.graph.stationary_detection:
        return np.zeros(n, bool)
    if vel is None:
        vel = doppler_velocity(batch, ref.x_ecef_m, ref_fixes(ref))
    speed = np.where(vel.n_used >= 5, np.linalg.norm(vel.v_ecef_mps, axis=1), np.nan)
    t_s = (batch.t_ns - batch.t_ns[0]) * 1e-9
    det = StopDetector(cfg.graph.stationary_speed_mps, cfg.graph.stationary_min_s)
    out = np.zeros(n, bool)
    for e in range(n):
        if det.update(e, float(t_s[e]), float(speed[e])) and det.run_start is not None:
            out[det.run_start : e + 1] = True
    return out


def is_static(ref: EpochSolutions, cfg: Config) -> bool:
    """`graph.motion`, with `auto` deciding from the spread of the WLS fixes."""
    if cfg.graph.motion != "auto":
        return cfg.graph.motion == "static"
    x = ref.x_ecef_m[ref_fixes(ref)]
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
    quat_nav_body: FloatArray | None = None  # (E, 4) x, y, z, w: the estimated attitude
    ecef_r_nav: FloatArray | None = None  # the nav (local ENU) frame's axes in ECEF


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
    builder = DriveGraphBuilder(cfg, n_clk, kernels=not gnc)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    rows: dict[int, int] = {}
    inliers: list[int] = []
    keys: list[int] = []
    for e, (inp, mask) in enumerate(_epochs(inputs, f"{name}: building the graph", progress)):
        up = builder.add(inp, mask)
        if up is None:
            continue
        keys += up.keys
        n0 = graph.size()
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
        lm = gtsam.LevenbergMarquardtParams()
        lm.setLinearSolverType(LINEAR_SOLVER)
        lm.setOrdering(chrono_ordering(keys))
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setAllowNonNoiseModelFactors(True)
        params.setKnownInliers(inliers)
        opt = gtsam.GncLMOptimizer(graph, values, params)
        opt.setInlierCostThresholdsAtProbability(0.99)
        result = opt.optimize()
    else:
        result = optimize(graph, values, cfg.graph.batch_rel_tol, chrono_ordering(keys))
    for k, e in rows.items():
        _store(run, e, builder.fix(builder.read(result, k), k, 0.0, ""))
    run.ecef_r_nav = None if builder.frame is None else builder.frame.ecef_r_nav
    if cfg.graph.covariance:
        failed = 0
        # QR throughout: elimination in time order, then each epoch's marginal factor (the
        # Bayes tree's marginalCovariance uses Cholesky, which loses the positions next to
        # clocks in seconds); equal to the dense inverse within 1e-9 (tests/test_graph.py)
        try:
            tree = graph.linearize(result).eliminateMultifrontal(
                chrono_ordering(keys), gtsam.EliminateQR
            )
        except RuntimeError:
            failed = len(rows)
        else:
            for k, e in rows.items():
                try:
                    marg = tree.marginalFactor(key_pose(k), gtsam.EliminateQR)
                    cov6 = np.linalg.inv(marg.information())
                    rot = result.atPose3(key_pose(k)).rotation().matrix()
                    run.cov_ecef_m2[e] = pose_cov_ecef(builder, rot, cov6)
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
        self.keys: list[int] = []  # iSAM2: every state key in time order (smoothed())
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
            self.keys += up.keys
            self.isam.update(up.graph, up.values)
            for _ in range(self.cfg.graph.online_extra_updates):
                self.isam.update()
            # only this epoch's states: the full estimate grows with the drive
            st = self.builder.read(self.isam, k)
        else:
            assert self.lag is not None
            stamps = gtsam.FixedLagSmootherKeyTimestampMap()
            for key in up.keys:
                stamps.insert((key, inp.t_s))
            self.lag.update(up.graph, up.values, stamps)
            for _ in range(self.cfg.graph.online_extra_updates):
                self.lag.update()
            st = self.builder.read(self.lag.calculateEstimate(), k)
        self.builder.set_state(st)
        cov = None
        smoother: Any = self.isam if self.isam is not None else self.lag
        try:  # the causal covariance of this epoch's position, at the state just read
            assert st.rot_nav_body is not None  # read() always sets it
            cov6 = smoother.marginalCovariance(key_pose(k))
            cov = pose_cov_ecef(self.builder, st.rot_nav_body, cov6)
        except RuntimeError:  # an indefinite marginal: no covariance for this epoch
            cov = None
        fix = self.builder.fix(st, k, inp.t_s, up.status, time.perf_counter() - t0)
        fix.cov_ecef_m2 = cov
        return fix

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
                chrono_ordering(self.keys),
            )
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
    eng = OnlineEngine(cfg, n_clk, mode)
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
    for e, why in enumerate(batch.epoch_status):  # unreadable or misdated epochs say so
        if why and status[e] == "no_fix_yet":
            status[e] = why.split(":")[0]
    # fixes with a note (clock_jump, gap_restart, ok_yaw_rejected, ok_no_scan, ok_no_yaw)
    flagged = np.isin(run.status, ["clock_jump", "gap_restart"]) | np.char.startswith(
        run.status, "ok_"
    )
    status[flagged] = "ok"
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
        validate=False,
    )
    sol.status = np.where(flagged & (sol.status == "ok"), run.status, sol.status)
    return sol
