"""Factor-graph building blocks (GTSAM 4.3): keys, noise models, motion factors, and the
per-epoch pseudorange factors that use exactly the numpy WLS measurement model."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import gtsam
import numpy as np
import numpy.typing as npt

from fgnss.gnss.constants import CLIGHT_MPS

FloatArray = npt.NDArray[np.float64]


# gtsam.Symbol's layout: the character in the top 8 bits, the index in the low 56 (the same
# keys as gtsam.symbol, without a pybind11 call: 100,000s of keys a drive)
_CHR_SHIFT = 56


def _symbol(c: str, k: int) -> int:
    return (ord(c) << _CHR_SHIFT) | k


def key_pos(k: int) -> int:
    """Point3 antenna position (ECEF m): the single-epoch graphs' PseudorangeFactor key."""
    return _symbol("x", k)


def key_pose(k: int) -> int:
    """Pose3 of the body in the drive's local ENU frame (nav, anchored at the first fix):
    the drive graphs' PseudorangeFactorArm key."""
    return _symbol("p", k)


def key_drift(k: int) -> int:
    return _symbol("d", k)


def key_clk(sys_index: int, k: int) -> int:
    """Receiver clock (s) of clock system `sys_index` (0-4: A-E, apart from the other keys;
    with lower-case letters the fourth system's clock was the drift's key "d")."""
    return ((ord("A") + sys_index) << _CHR_SHIFT) | k


ATTITUDE_RANGE_M_PER_RAD = 10.0  # iSAM2 thresholds: 0.1 rad of attitude weighs as 1 m


def relinearize_thresholds(range_m: float, n_clk: int) -> gtsam.ISAM2ThresholdMap:
    """iSAM2's relinearisation thresholds per kind of state, all `range_m` metres of range:
    position (m), velocity (m/s), 1/10 rad of attitude, the clocks and the drift (kept in s
    and s/s: one threshold of a few metres for all left them never relinearised, and with
    them each epoch's pseudorange kernels' weights as the first guess set them; tst2019
    iSAM2 18.7 m MAE, 9.6 with these)."""
    rot = range_m / ATTITUDE_RANGE_M_PER_RAD
    per_key = [
        (key_pose(0), [rot] * 3 + [range_m] * 3),
        (key_vel(0), [range_m] * 3),
        (key_drift(0), [range_m / CLIGHT_MPS]),
        *((key_clk(c, 0), [range_m / CLIGHT_MPS]) for c in range(n_clk)),
    ]
    th = gtsam.ISAM2ThresholdMap()
    for key, limit in per_key:  # iSAM2 keys its thresholds by the symbol's character
        th.insert((chr(key >> _CHR_SHIFT), np.array(limit, dtype=np.float64)[:, None]))
    return th


ROBUST_KERNELS = ("huber", "cauchy", "dcs", "gm", "tukey")


_ESTIMATORS: dict[tuple[str, float | None], gtsam.noiseModel.mEstimator.Base] = {}


def robust(
    kernel: str, base: gtsam.noiseModel.Base, k: float | None = None
) -> gtsam.noiseModel.Base:
    """Wrap a noise model in an M-estimator (tuning constants in sigma units of the whitened
    error's norm: Huber 1.345, Cauchy 0.1 as in GTSAM's examples is too tight for
    pseudoranges, so 2.385; DCS 1, Geman-McClure 1, Tukey 4.685; or `k`). One estimator
    object per kernel and constant is shared."""
    m = gtsam.noiseModel.mEstimator
    make = {
        "huber": lambda c: m.Huber.Create(c or 1.345),
        "cauchy": lambda c: m.Cauchy.Create(c or 2.385),
        "dcs": lambda c: m.DCS.Create(c or 1.0),
        "gm": lambda c: m.GemanMcClure.Create(c or 1.0),
        "tukey": lambda c: m.Tukey.Create(c or 4.685),
    }
    if kernel not in make:
        raise ValueError(f"unknown robust kernel {kernel!r}; known: {', '.join(make)}")
    if (kernel, k) not in _ESTIMATORS:
        _ESTIMATORS[kernel, k] = make[kernel](k)
    return gtsam.noiseModel.Robust.Create(_ESTIMATORS[kernel, k], base)


@dataclass
class EpochMeasurements:
    """One epoch's pseudoranges in the factor's terms: measured = P_corr - I - T (m), the
    satellite positions, clock-system index and sigma (m), from the numpy model evaluated at
    the reference solution (so the graph and the WLS minimise the same cost)."""

    pr_m: FloatArray
    sat_ecef_m: FloatArray
    sys_index: npt.NDArray[np.intp]
    sigma_m: FloatArray
    slots: npt.NDArray[np.intp]
    doppler_hz: FloatArray | None = None
    wavelength_m: FloatArray | None = None
    v_sv_ecef_mps: FloatArray | None = None
    x_eval_ecef_m: FloatArray | None = None  # where the model was evaluated (Doppler line of sight)


def pseudorange_factors(
    graph: gtsam.NonlinearFactorGraph,
    m: EpochMeasurements,
    k: int,
    kernel: str | None,
    robust_mask: npt.NDArray[np.bool_] | None = None,
    arm: tuple[FloatArray, gtsam.Pose3] | None = None,
) -> None:
    """Add one pseudorange factor per measurement (clock keys in s); `kernel` (an M-estimator
    name) wraps the noise of the measurements where `robust_mask` is true (all if None).
    Without `arm`: PseudorangeFactor on the ECEF antenna position x_k. With `arm` = (lever
    arm in the body frame (m), ecef_T_nav): PseudorangeFactorArm on the body pose p_k."""
    for j, (pr, sv, si, sg) in enumerate(
        zip(m.pr_m, m.sat_ecef_m, m.sys_index, m.sigma_m, strict=True)
    ):
        noise: gtsam.noiseModel.Base = gtsam.noiseModel.Isotropic.Sigma(1, float(sg))
        if kernel is not None and (robust_mask is None or robust_mask[j]):
            noise = robust(kernel, noise)
        ck = key_clk(int(si), k)
        if arm is None:
            graph.add(gtsam.PseudorangeFactor(key_pos(k), ck, float(pr), sv, 0.0, noise))
        else:
            lever, ecef_t_nav = arm
            graph.add(
                gtsam.PseudorangeFactorArm(
                    key_pose(k), ck, float(pr), sv, lever, ecef_t_nav, 0.0, noise
                )
            )


def key_vel(k: int) -> int:
    """Vector3 velocity (ECEF m/s): the motion model's and GTSAM's DopplerFactor's key."""
    return _symbol("v", k)


def key_dim(key: int) -> int:
    """Tangent dimension of one of our keys: x, v -> 3; p -> 6; clocks and drift -> 1."""
    return {"x": 3, "v": 3, "p": 6}.get(chr(key >> _CHR_SHIFT), 1)


def jacobian_factor(terms: list[tuple[int, FloatArray]], b: FloatArray) -> gtsam.JacobianFactor:
    """A whitened (unit-noise) JacobianFactor of 1-3 (key, A) terms."""
    args: list[object] = []
    for key, a in terms:
        args += [key, a]
    unit = gtsam.noiseModel.Unit.Create(len(b))
    return gtsam.JacobianFactor(*args, b, unit)  # type: ignore[call-overload]


def linear_factor(
    terms: list[tuple[int, FloatArray]],
    sqrt_info: FloatArray,
    lp: gtsam.Values | None = None,
    r0: FloatArray | None = None,
) -> gtsam.LinearContainerFactor:
    """The linear residual sqrt_info @ sum(A_i x_i) (zero mean) as a C++ nonlinear factor, so
    that no Python callback runs inside GTSAM's (multi-threaded) linearisation. Linearised
    at zero, or at `lp` where the residual sum(A_i x_i) is `r0` (a point that already holds
    the keys: inserting a scalar into a Values costs ~26 us through pybind11's overloads)."""
    if lp is None:
        lp = gtsam.Values()
        for key, _ in terms:  # vector and scalar keys only (their linearisation is exact)
            dim = key_dim(key)
            if dim == 1:
                lp.insert(key, 0.0)
            else:
                lp.insert(key, np.zeros(dim))
    b = np.zeros(sqrt_info.shape[0]) if r0 is None else -(sqrt_info @ r0)
    jf = jacobian_factor([(k, sqrt_info @ a) for k, a in terms], b)
    return gtsam.LinearContainerFactor(jf, lp)


def _sqrt_info(cov: FloatArray) -> FloatArray:
    """W with W^T W = cov^-1."""
    return np.asarray(np.linalg.cholesky(np.linalg.inv(cov)).T)


def multi_key_factor(
    terms: list[tuple[int, FloatArray]], r0: FloatArray, lp: gtsam.Values
) -> gtsam.LinearContainerFactor:
    """The whitened linear residual r0 + sum(A_i dx_i) on any number of keys, linearised at
    `lp` (its own values of those keys), as one C++ factor. GTSAM's Python JacobianFactor
    takes at most three keys, so the factor is assembled in information form (a sum of
    two-key HessianFactors: the diagonal blocks in the first pair touching a key, the cross
    blocks in their pair) and converted back to a JacobianFactor. That conversion is a
    Cholesky of a rank-deficient matrix: where a pivot comes out zero (a residual that is
    exactly zero at the first guesses, e.g. predicted clocks) it is done again with 1e-12 of
    the largest information added on the diagonal (a prior at `lp` no solution feels)."""
    n = len(terms)
    gram = [[terms[i][1].T @ terms[j][1] for j in range(n)] for i in range(n)]
    lin = [-(terms[i][1].T @ r0) for i in range(n)]
    try:
        jf = gtsam.JacobianFactor(_hessian(terms, gram, lin, r0))
    except RuntimeError:  # gtsam's IndeterminantLinearSystemException
        eps = 1e-12 * max(float(np.max(np.diag(gram[i][i]))) for i in range(n))
        for i in range(n):
            gram[i][i] = gram[i][i] + eps * np.eye(gram[i][i].shape[0])
        jf = gtsam.JacobianFactor(_hessian(terms, gram, lin, r0))
    return gtsam.LinearContainerFactor(jf, lp)


def _hessian(
    terms: list[tuple[int, FloatArray]],
    gram: list[list[FloatArray]],
    lin: list[FloatArray],
    r0: FloatArray,
) -> gtsam.HessianFactor:
    """One HessianFactor from the pairs of `terms` (multi_key_factor)."""
    n = len(terms)
    gfg = gtsam.GaussianFactorGraph()
    done: set[int] = set()
    for i in range(n):
        for j in range(i + 1, n):
            ki, kj = terms[i][0], terms[j][0]
            di, dj = terms[i][1].shape[1], terms[j][1].shape[1]
            gii = gram[i][i] if i not in done else np.zeros((di, di))
            gjj = gram[j][j] if j not in done else np.zeros((dj, dj))
            gi = lin[i] if i not in done else np.zeros(di)
            gj = lin[j] if j not in done else np.zeros(dj)
            f = float(r0 @ r0) if not done else 0.0
            done |= {i, j}
            gfg.add(gtsam.HessianFactor(ki, kj, gii, gram[i][j], gi, gjj, gj, f))
    return gtsam.HessianFactor(gfg)


@lru_cache(maxsize=256)
def _cv_sqrt_info(dt: float, q_acc: float, q_up: float) -> FloatArray:
    """The constant-velocity model's whitening for one interval (the same for most epochs):
    PSD `q_acc` along nav east and north, `q_up` along up."""
    q_axes = np.diag([q_acc, q_acc, q_up])
    q = np.block([[q_axes * dt**3 / 3, q_axes * dt**2 / 2], [q_axes * dt**2 / 2, q_axes * dt]])
    w = _sqrt_info(q)
    w.setflags(write=False)
    return w


def cv_factor(
    k: int,
    dt: float,
    q_acc: tuple[float, float],
    ecef_r_nav: FloatArray,
    poses: tuple[gtsam.Pose3, gtsam.Pose3],
    v0_ecef_mps: tuple[FloatArray, FloatArray],
) -> gtsam.LinearContainerFactor:
    """Constant velocity with white-noise acceleration of PSD q_acc (m^2/s^3: horizontal, up)
    from epoch k-1 to k, on the poses' nav translations and the ECEF velocities v_{k-1}, v_k:
    (t_k - t_{k-1} - dt v_{k-1}, v_k - v_{k-1}) in nav ~ N(0, Q). Linearised at `poses`
    (GTSAM moves a translation along the body axes: t + R dv, exact while the rotation stays
    at its attitude prior) and at the velocities `v0_ecef_mps`."""
    w = _cv_sqrt_info(dt, *q_acc)
    nav_r_ecef = ecef_r_nav.T
    (p0, p1), (u0, u1) = poses, v0_ecef_mps
    r_prev = np.asarray(p0.rotation().matrix())
    r_cur = np.asarray(p1.rotation().matrix())
    t0, t1 = np.asarray(p0.translation()), np.asarray(p1.translation())
    r0 = np.r_[t1 - t0 - dt * nav_r_ecef @ u0, nav_r_ecef @ (u1 - u0)]
    # w @ [[0, -R_prev], [0, 0]] etc., without the zero blocks (the tangent is (rot, trans))
    w_t, w_v = w[:, :3], w[:, 3:]
    a_prev, a_cur = np.zeros((6, 6)), np.zeros((6, 6))
    a_prev[:, 3:] = -(w_t @ r_prev)
    a_cur[:, 3:] = w_t @ r_cur
    terms = [
        (key_pose(k - 1), a_prev),
        (key_vel(k - 1), -(dt * w_t + w_v) @ nav_r_ecef),
        (key_pose(k), a_cur),
        (key_vel(k), w_v @ nav_r_ecef),
    ]
    lp = gtsam.Values()
    lp.insert(key_pose(k - 1), p0)
    lp.insert(key_vel(k - 1), u0)
    lp.insert(key_pose(k), p1)
    lp.insert(key_vel(k), u1)
    return multi_key_factor(terms, w @ r0, lp)


def attitude_prior(k: int, nav_r_body: FloatArray, sigma_rad: FloatArray) -> gtsam.NonlinearFactor:
    """The INS attitude (roll, pitch, yaw sigmas in rad) as a prior on p_k's rotation."""
    return gtsam.PoseRotationPrior3D(
        key_pose(k), gtsam.Rot3(nav_r_body), gtsam.noiseModel.Diagonal.Sigmas(sigma_rad)
    )


def doppler_factors(
    graph: gtsam.NonlinearFactorGraph,
    m: EpochMeasurements,
    k: int,
    dt: float,
    sigma_mps: float,
    kernel: str | None,
) -> int:
    """GTSAM DopplerFactors (RINEX Doppler in Hz: positive when approaching; error
    = range rate + c * (clock_k - clock_{k-1}) / dt + wavelength * D, in m/s), with the line
    of sight from the model's evaluation point (so batch and online get the same factors);
    returns how many were added."""
    n = 0
    if (
        m.doppler_hz is None
        or m.wavelength_m is None
        or m.v_sv_ecef_mps is None
        or m.x_eval_ecef_m is None
    ):
        return 0
    noise: gtsam.noiseModel.Base = gtsam.noiseModel.Isotropic.Sigma(1, sigma_mps)
    if kernel is not None:
        noise = robust(kernel, noise)
    for j in range(len(m.pr_m)):
        d, lam = m.doppler_hz[j], m.wavelength_m[j]
        if not (np.isfinite(d) and np.isfinite(lam)):
            continue
        si = int(m.sys_index[j])
        graph.add(
            gtsam.DopplerFactor(
                key_vel(k),
                key_clk(si, k - 1),
                key_clk(si, k),
                float(d),
                float(lam),
                m.sat_ecef_m[j],
                m.v_sv_ecef_mps[j],
                m.x_eval_ecef_m,
                dt,
                0.0,
                noise,
            )
        )
        n += 1
    return n


def zero_velocity_factor(k: int, sigma_mps: float) -> gtsam.LinearContainerFactor:
    """The velocity v_k is zero (a stationary receiver)."""
    return linear_factor([(key_vel(k), np.eye(3))], np.eye(3) / sigma_mps)


def nonholonomic_factor(
    k: int, yaw_rad: float, sigma_mps: float, ecef_r_nav: FloatArray
) -> gtsam.LinearContainerFactor:
    """The non-holonomic constraint with the INS yaw (ENU, counter-clockwise from East): the
    velocity along the vehicle's left axis is ~0 (a car does not slide sideways)."""
    left_ecef = ecef_r_nav @ np.array([-np.sin(yaw_rad), np.cos(yaw_rad), 0.0])
    return linear_factor([(key_vel(k), left_ecef.reshape(1, 3))], np.eye(1) / sigma_mps)


def clock_factor(
    sys_index: int,
    k: int,
    dt: float,
    sigma_s: float,
    lp: gtsam.Values | None = None,
    clk_prev_s: float = 0.0,
    drift_prev: float = 0.0,
    clk_s: float = 0.0,
) -> gtsam.LinearContainerFactor:
    """Clock random walk driven by the drift: c_k - c_{k-1} - d_{k-1} dt (s); linearised at
    `lp` (holding c_{k-1} = clk_prev_s, d_{k-1} = drift_prev, c_k = clk_s) when given."""
    w = np.array([[1.0 / (sigma_s * np.sqrt(dt))]])
    terms = [
        (key_clk(sys_index, k - 1), np.array([[-1.0]])),
        (key_drift(k - 1), np.array([[-dt]])),
        (key_clk(sys_index, k), np.array([[1.0]])),
    ]
    r0 = None if lp is None else np.array([clk_s - clk_prev_s - drift_prev * dt])
    return linear_factor(terms, w, lp, r0)


def isb_factor(
    sys_index: int,
    k: int,
    dt: float,
    sigma_s: float,
    lp: gtsam.Values,
    clk_prev_s: FloatArray,
    clk_s: FloatArray,
) -> gtsam.LinearContainerFactor:
    """The inter-system bias's random walk: (c_i - c_0)_k - (c_i - c_0)_{k-1} (s), `sigma_s`
    per sqrt(s); linearised at `lp` (holding both epochs' clocks `clk_prev_s`, `clk_s`)."""
    w = 1.0 / (sigma_s * np.sqrt(dt))
    terms = [
        (key_clk(sys_index, k), np.array([[w]])),
        (key_clk(sys_index, k - 1), np.array([[-w]])),
        (key_clk(0, k), np.array([[-w]])),
        (key_clk(0, k - 1), np.array([[w]])),
    ]
    i = sys_index
    r0 = np.array([(clk_s[i] - clk_s[0]) - (clk_prev_s[i] - clk_prev_s[0])]) * w
    return multi_key_factor(terms, r0, lp)


@dataclass(frozen=True)
class RelativePose:
    """A measured body motion from the previous epoch (4x4: previous <- this) with its
    sigmas (rotation rad; translation m across the motion, and along it), for a
    BetweenFactorPose3; or its translation covariance (3x3, m^2, the previous body frame)."""

    rel: FloatArray
    sigma_rot_rad: float
    sigma_m: float
    sigma_along_m: float | None = None  # None: sigma_m
    cov_trans_m2: FloatArray | None = None  # given: replaces sigma_m and sigma_along_m

    def translation_cov_m2(self) -> FloatArray:
        """The translation covariance (3x3, m^2, the previous epoch's body frame):
        `cov_trans_m2`, else `sigma_along_m` along the measured displacement and `sigma_m`
        across it."""
        if self.cov_trans_m2 is not None:
            return np.asarray(self.cov_trans_m2)
        cov = np.eye(3) * self.sigma_m**2
        d = self.rel[:3, 3]
        n = float(np.linalg.norm(d))
        if self.sigma_along_m is not None and n > 0:
            u = d / n
            cov += (self.sigma_along_m**2 - self.sigma_m**2) * np.outer(u, u)
        return cov


def odometry_factor(
    k: int, odo: RelativePose, kernel: str | None = None, kernel_k: float | None = None
) -> gtsam.NonlinearFactor:
    """BetweenFactorPose3 from p_{k-1} to p_k (GTSAM's tangent order: rotation, translation)
    with the translation covariance `RelativePose.translation_cov_m2`, in the M-estimator
    `kernel` (constant `kernel_k` on the 6-D whitened error's norm) unless None."""
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * odo.sigma_rot_rad**2
    cov[3:, 3:] = odo.translation_cov_m2()
    noise: gtsam.noiseModel.Base = gtsam.noiseModel.Gaussian.Covariance(cov)
    if kernel is not None:
        noise = robust(kernel, noise, kernel_k)
    return gtsam.BetweenFactorPose3(key_pose(k - 1), key_pose(k), gtsam.Pose3(odo.rel), noise)


def displacement_factor(
    k: int,
    d_nav_m: FloatArray,
    cov_nav_m2: FloatArray,
    poses: tuple[gtsam.Pose3, gtsam.Pose3],
) -> gtsam.LinearContainerFactor:
    """A measured displacement of the body from epoch k-1 to k (nav m, covariance m^2; the
    carrier phase's) on the poses' nav translations: t_k - t_{k-1} - d ~ N(0, cov), free of
    the attitudes (a Pose3 between factor puts the displacement in p_{k-1}'s axes, which ties
    the yaw to it: 1 mrad is 1 cm over 10 m). Linear in GTSAM's chart at `poses`, as
    `cv_factor` (translations move along the body axes: exact while the rotations stay at
    their linearisation point)."""
    p0, p1 = poses
    r0 = np.asarray(p1.translation()) - np.asarray(p0.translation()) - d_nav_m
    a_prev, a_cur = np.zeros((3, 6)), np.zeros((3, 6))
    a_prev[:, 3:] = -np.asarray(p0.rotation().matrix())
    a_cur[:, 3:] = np.asarray(p1.rotation().matrix())
    lp = gtsam.Values()
    lp.insert(key_pose(k - 1), p0)
    lp.insert(key_pose(k), p1)
    terms = [(key_pose(k - 1), a_prev), (key_pose(k), a_cur)]
    return linear_factor(terms, _sqrt_info(np.asarray(cov_nav_m2)), lp, r0)
