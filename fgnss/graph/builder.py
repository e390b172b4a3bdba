"""The drive graph's building (no optimisation): epochs, one at a time, into new factors and
first guesses, one small method per factor kind.

States per epoch k, in a local ENU frame (nav) anchored at the first fix (`ecef_T_nav`):
the body pose p_k (Pose3), the ECEF velocity v_k (Vector3: the Doppler factors' and the
motion model's key), one receiver clock per system a_k, b_k, ... (s) and a shared clock
drift d_k (s/s). Factors: priors at a segment's first epoch; the INS attitude as a prior
on the pose; constant velocity with white-noise acceleration; DopplerFactors; zero velocity
at stationary epochs or a non-holonomic constraint with a yaw; clock random walk driven by
the drift, drift random walk; GTSAM PseudorangeFactorArms (the numpy model's weights, mask
and delays, the antenna lever arm `extrinsics.antenna_xyz_m`, robust kernels per config),
always last. Epochs without enough satellites are bridged by the motion model (status
`bridged`); receiver clock jumps seen in the WLS clocks cut the clock link (`clock_jump`); a
time gap longer than `graph.max_gap_s` starts a new segment at the next WLS fix
(`gap_restart`). With `graph.lidar_odometry`, a BetweenFactorPose3 links consecutive poses
with the LiDAR odometry's relative pose.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.epoch_solvers import min_satellites
from fgnss.gnss.frames import rot_rpy, rotation_to_quat_xyzw
from fgnss.gnss.tdcp import Displacement
from fgnss.graph.factors import (
    EpochMeasurements,
    RelativePose,
    attitude_prior,
    clock_factor,
    cv_factor,
    displacement_factor,
    doppler_factors,
    isb_factor,
    key_clk,
    key_drift,
    key_pose,
    key_vel,
    nonholonomic_factor,
    odometry_factor,
    pseudorange_factors,
    zero_velocity_factor,
)
from fgnss.graph.guards import enu_rotation_at

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MS_M = 1e-3 * CLIGHT_MPS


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
    odometry: RelativePose | None = None  # LiDAR odometry from the previous epoch
    tdcp: Displacement | None = None  # carrier-phase displacement from the previous epoch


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
    tdcp: TdcpLink | None = None  # the carrier-phase displacement factor, if any


@dataclass(frozen=True)
class TdcpLink:
    """Where a displacement factor sits in its update's graph and what it was built from
    (to build it again at other linearisation poses: `DriveGraphBuilder.displacement`)."""

    index: int
    k: int
    disp: Displacement
    poses: tuple[gtsam.Pose3, gtsam.Pose3]  # its linearisation poses (k-1, k)
    arms: tuple[FloatArray, FloatArray]  # the antenna offsets in nav at k-1, k (m)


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


class ClockJumpDetector:
    """Receiver clock jumps in the WLS clocks: a step of more than `jump_m` from the last
    value propagated with the running rate (receivers that keep their clock within a ms step
    it by whole ms, often several times a minute)."""

    def __init__(self, jump_m: float) -> None:
        self.jump_m = jump_m
        self.reset()

    def reset(self) -> None:
        self.last: tuple[float, float] | None = None  # (t_s, WLS clock of system 0, m)
        self.rate_mps = 0.0
        self.rate_known = False

    def update(self, t_s: float, clock0_m: FloatArray | None) -> bool:
        if clock0_m is None or not np.isfinite(clock0_m[0]) or clock0_m[0] == 0.0:
            return False
        c = float(clock0_m[0])
        if self.last is None:
            self.last = (t_s, c)
            return False
        t_prev, c_prev = self.last
        dt = max(t_s - t_prev, 1e-3)
        r = c - c_prev - self.rate_mps * dt
        n_ms = round(r / MS_M)
        jump = False
        if n_ms != 0 and abs(r - n_ms * MS_M) < self.jump_m:
            jump = True  # a whole-ms step: the rate is unchanged
        else:
            if abs(r) > self.jump_m:  # a drift change or an odd step
                jump = self.rate_known
            self.rate_mps = (c - c_prev) / dt
            self.rate_known = True
        self.last = (t_s, c)
        return jump


class DriveGraphBuilder:
    """Turns epochs, one at a time, into new factors and initial values (no optimisation)."""

    def __init__(
        self,
        cfg: Config,
        n_clk: int,
        predict_init: bool = False,
        kernels: bool = True,
        static_drive: bool = False,
    ) -> None:
        """`predict_init`: start each new epoch from the motion model's prediction rather
        than from its WLS fix (online modes, whose state is current; NLOS-biased fixes make
        poor linearisation points for the one update an epoch gets). `static_drive`: the
        stationary epochs are a static drive's (else stops: `graph.stop_accel_psd_m2ps3`)."""
        self.predict_init = predict_init
        self.g = cfg.graph
        g = cfg.graph  # the motion PSD between two stationary epochs
        self.still_psd = g.static_accel_psd_m2ps3 if static_drive else g.stop_accel_psd_m2ps3
        self.stop_corr_s = 0.0 if static_drive else g.stop_pr_corr_s
        self.kernel = (
            None if cfg.graph.robust_kernel == "none" or not kernels else cfg.graph.robust_kernel
        )
        o = cfg.odometry  # the relative-pose factors' kernel
        self.odo_kernel = (o.kernel if kernels and o.kernel != "none" else None, o.kernel_k)
        self.n_clk = n_clk
        self.isb = cfg.graph.isb_rw_m > 0
        self.prev_seen = np.zeros(n_clk, dtype=bool)  # clock systems the last epoch observed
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
        self.prev_arm = np.zeros(3)  # the last epoch's antenna offset in nav (m)
        self.lever_m = np.asarray(cfg.extrinsics.antenna_xyz_m, dtype=float)
        self.att_sigma_rad = np.radians(np.asarray(cfg.graph.attitude_sigma_deg, dtype=float))
        self.jumps = ClockJumpDetector(cfg.graph.clock_jump_m)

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

    def add(self, inp: EpochInput, robust_mask: BoolArray | None = None) -> EpochUpdate | None:
        """Factors and values for the next epoch; None until the first WLS fix starts the graph
        (and, after a gap, until the next one)."""
        if not self.started and inp.x0_ecef_m is None:
            return None
        k = self.k + 1
        restart = k > 0 and inp.t_s - self.t_prev > self.g.max_gap_s
        if restart and inp.x0_ecef_m is None:  # no motion model across the gap: wait for a fix
            return None
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        tdcp: TdcpLink | None = None
        linked = k > 0 and not restart
        dt, jump = 0.0, False
        if linked:
            dt = max(inp.t_s - self.t_prev, 1e-3)
            jump = self._predict(inp, dt)
            self._drift_link(graph, k, dt)
        else:
            self._start_segment(graph, k, inp)
        status = "gap_restart" if restart else "clock_jump" if jump else "ok"
        pose_prev, arm_prev = self.prev_pose_lin, self.prev_arm
        rot = nav_r_body(inp.yaw_rad)
        self.prev_arm = self._arm_nav(inp.yaw_rad)
        v_lin = self._motion(graph, k, inp, rot, dt, linked and not jump)
        values.insert(key_pose(k), gtsam.Pose3(gtsam.Rot3(rot), gtsam.Point3(*self.x)))
        values.insert(key_vel(k), v_lin)
        for c in range(self.n_clk):
            values.insert(key_clk(c, k), float(self.clk_s[c]))
        values.insert(key_drift(k), float(self.drift))
        seen = np.zeros(self.n_clk, dtype=bool)  # the clock systems this epoch observes
        if inp.meas is not None:
            seen[inp.meas.sys_index] = True
        if linked:
            self._clock_links(graph, values, k, dt, jump, seen)
            if inp.odometry is not None:
                graph.add(odometry_factor(k, inp.odometry, *self.odo_kernel))
            if inp.tdcp is not None:
                poses = (pose_prev, self.prev_pose_lin)  # the motion factors' points
                tdcp = TdcpLink(graph.size(), k, inp.tdcp, poses, (arm_prev, self.prev_arm))
                graph.add(self.displacement(tdcp))
        self.prev_values, self.prev_seen = values, seen
        self.prev_clk_s, self.prev_drift = self.clk_s.copy(), float(self.drift)
        still = linked and inp.stationary and self.prev_stationary
        var_scale = max(1.0, self.stop_corr_s / dt) if still else 1.0
        n_meas = self._pseudoranges(graph, inp, k, robust_mask, var_scale)
        if inp.meas is None or n_meas < self._min_sats(inp.meas):
            status = "bridged"
        keys = [key_pose(k), key_vel(k), key_drift(k)] + [key_clk(c, k) for c in range(self.n_clk)]
        self.k, self.t_prev = k, inp.t_s
        self.prev_stationary = inp.stationary
        return EpochUpdate(graph, values, keys, status, n_meas, tdcp)

    def displacement(
        self, link: TdcpLink, poses: tuple[gtsam.Pose3, gtsam.Pose3] | None = None
    ) -> gtsam.NonlinearFactor:
        """The carrier-phase displacement of the antenna from the last epoch, as the body's
        (the lever arm's turn taken off), in the nav frame, linearised at `poses` (default:
        the link's)."""
        assert self.frame is not None
        r = self.frame.ecef_r_nav
        d_nav = r.T @ link.disp.d_ecef_m - (link.arms[1] - link.arms[0])
        cov_nav = r.T @ link.disp.cov_ecef_m2 @ r
        return displacement_factor(link.k, d_nav, cov_nav, poses or link.poses)

    def _min_sats(self, meas: EpochMeasurements) -> int:
        used = np.ones((1, len(meas.pr_m)), bool)
        return int(min_satellites(used, meas.sys_index[None], self.n_clk)[0])

    def _start_segment(self, graph: gtsam.NonlinearFactorGraph, k: int, inp: EpochInput) -> None:
        """A new segment (the first epoch, or after a gap): priors about the WLS fix, no
        links to the last epoch."""
        assert inp.x0_ecef_m is not None
        if k == 0:
            self.frame = NavFrame.at(inp.x0_ecef_m)
        assert self.frame is not None
        self.x = self.frame.to_nav(inp.x0_ecef_m) - self._arm_nav(inp.yaw_rad)
        self.v = np.zeros(3)
        self.drift = 0.0
        self.jumps.reset()
        if inp.clock0_m is not None:
            self.clk_s = np.nan_to_num(inp.clock0_m) / CLIGHT_MPS
        iso = gtsam.noiseModel.Isotropic.Sigma
        pose = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*self.x))
        graph.add(gtsam.PoseTranslationPrior3D(key_pose(k), pose, iso(3, self.g.prior_pos_m)))
        graph.add(gtsam.PriorFactorVector(key_vel(k), np.zeros(3), iso(3, self.g.prior_vel_mps)))
        for c in range(self.n_clk):
            graph.add(
                gtsam.PriorFactorDouble(
                    key_clk(c, k), float(self.clk_s[c]), iso(1, self.g.prior_clock_s)
                )
            )
        graph.add(gtsam.PriorFactorDouble(key_drift(k), 0.0, iso(1, self.g.prior_drift)))
        self.jumps.update(inp.t_s, inp.clock0_m)

    def _predict(self, inp: EpochInput, dt: float) -> bool:
        """The first guess of a linked epoch: the motion model's prediction, replaced by the
        WLS fix (and Doppler velocity) when there is one outside the online modes; the WLS
        clock after a jump. Returns whether the clock jumped."""
        assert self.frame is not None
        self.x = self.x + self.v * dt
        self.clk_s = self.clk_s + self.drift * dt
        jump = self.jumps.update(inp.t_s, inp.clock0_m)
        if inp.x0_ecef_m is not None and not self.predict_init:
            self.x = self.frame.to_nav(inp.x0_ecef_m) - self._arm_nav(inp.yaw_rad)
        if inp.v0_ecef_mps is not None and not self.predict_init:
            self.v = self.frame.ecef_r_nav.T @ inp.v0_ecef_mps
        if jump and inp.clock0_m is not None:
            self.clk_s = np.nan_to_num(inp.clock0_m) / CLIGHT_MPS
        return jump

    def _drift_link(self, graph: gtsam.NonlinearFactorGraph, k: int, dt: float) -> None:
        """The clock drift's random walk."""
        sigma = self.g.drift_rw_mps / CLIGHT_MPS * np.sqrt(dt)
        noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
        graph.add(gtsam.BetweenFactorDouble(key_drift(k - 1), key_drift(k), 0.0, noise))

    def _motion(
        self,
        graph: gtsam.NonlinearFactorGraph,
        k: int,
        inp: EpochInput,
        rot: FloatArray,
        dt: float,
        doppler: bool,
    ) -> FloatArray:
        """The attitude prior, the constant-velocity link to the last epoch (`dt` > 0), the
        Doppler factors (`doppler`), and zero velocity or the non-holonomic constraint. Sets
        the motion factors' linearisation point: the model's evaluation point when there is
        one (the same in batch and online), else the prediction. Returns the first guess of
        the ECEF velocity."""
        frame = self.frame
        assert frame is not None
        t_lin = self.x
        if inp.meas is not None and inp.meas.x_eval_ecef_m is not None:
            t_lin = frame.to_nav(inp.meas.x_eval_ecef_m) - self._arm_nav(inp.yaw_rad)
        graph.add(attitude_prior(k, rot, self.att_sigma_rad))
        pose_lin = gtsam.Pose3(gtsam.Rot3(rot), gtsam.Point3(*t_lin))
        v_lin = frame.ecef_r_nav @ self.v
        if dt > 0.0:
            still = inp.stationary and self.prev_stationary
            moving = (self.g.accel_psd_m2ps3, self.g.accel_psd_up_m2ps3)
            q = (self.still_psd, self.still_psd) if still else moving
            poses, vels = (self.prev_pose_lin, pose_lin), (self.prev_v_lin, v_lin)
            graph.add(cv_factor(k, dt, q, frame.ecef_r_nav, poses, vels))
        self.prev_pose_lin, self.prev_v_lin = pose_lin, v_lin
        if doppler and inp.meas is not None and self.g.doppler:
            doppler_factors(graph, inp.meas, k, dt, self.g.doppler_sigma_mps, self.kernel)
        if inp.stationary:
            graph.add(zero_velocity_factor(k, self.g.zero_velocity_mps))
        elif inp.yaw_rad is not None and self.g.nonholonomic:
            lateral = self.g.heading_lateral_mps
            graph.add(nonholonomic_factor(k, inp.yaw_rad, lateral, frame.ecef_r_nav))
        return np.asarray(v_lin)

    def _clock_links(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        k: int,
        dt: float,
        jump: bool,
        seen: BoolArray,
    ) -> None:
        """Each clock's random walk driven by the drift, linearised at this and the last
        epoch's first guesses; loose (`graph.jump_clock_sigma_s`) across a clock jump. With
        `graph.isb_rw_m`, each further clock's bias against the first walks slowly too, across
        jumps (a jump moves every clock), where both systems are seen in one of the two epochs
        (a system not observed has no level to link: its clock stays on its own walk)."""
        sigma = self.g.jump_clock_sigma_s / np.sqrt(dt) if jump else self.g.clock_rw_m / CLIGHT_MPS
        lp = gtsam.Values()
        lp.insert(self.prev_values)
        lp.insert(values)
        sigma_isb = self.g.isb_rw_m / CLIGHT_MPS
        for c in range(self.n_clk):
            graph.add(
                clock_factor(
                    c,
                    k,
                    dt,
                    sigma,
                    lp,
                    float(self.prev_clk_s[c]),
                    self.prev_drift,
                    float(self.clk_s[c]),
                )
            )
            if c > 0 and self.isb and np.all((seen | self.prev_seen)[[0, c]]):
                graph.add(isb_factor(c, k, dt, sigma_isb, lp, self.prev_clk_s, self.clk_s))

    def _pseudoranges(
        self,
        graph: gtsam.NonlinearFactorGraph,
        inp: EpochInput,
        k: int,
        robust_mask: BoolArray | None,
        var_scale: float = 1.0,
    ) -> int:
        """The epoch's pseudorange factors on the body pose (the lever arm rotated by the
        yaw), their variances times `var_scale`; their number."""
        if inp.meas is None:
            return 0
        assert self.frame is not None
        lever = self.lever_m if inp.yaw_rad is not None else np.zeros(3)
        meas = inp.meas
        if var_scale != 1.0:
            meas = replace(meas, sigma_m=meas.sigma_m * np.sqrt(var_scale))
        pseudorange_factors(
            graph, meas, k, self.kernel, robust_mask, (lever, self.frame.ecef_t_nav())
        )
        return len(inp.meas.pr_m)
