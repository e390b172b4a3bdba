"""Pseudorange variance models (m^2): `paper` (eq. 8), `rtklib` (RTKLIB 2.4.3 SPP), `unit`;
and `ObsWeights`, what a gate makes of them per observation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import PaperWeightConfig, RtklibWeightConfig

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class ObsWeights:
    """Per-observation weights (E, S) over a batch's epochs and slots, as the NLOS gate's
    policy (`fgnss.gating.policy`) sets them and every solver takes them: observations
    dropped, variance factors of the rest, and which pseudoranges `gating.policy: robust`
    marks for a graph's robust kernel (`robust`: None = none marked; `graph.robust_all`
    puts the kernel on every pseudorange regardless)."""

    exclude: BoolArray
    var_scale: FloatArray
    robust: BoolArray | None = None

    def rows(self, idx: npt.ArrayLike) -> ObsWeights:
        """The weights of epochs `idx` (a sub-batch's rows)."""
        i = np.asarray(idx)
        return ObsWeights(
            self.exclude[i], self.var_scale[i], None if self.robust is None else self.robust[i]
        )

    def with_exclude(self, exclude: BoolArray) -> ObsWeights:
        return ObsWeights(exclude, self.var_scale, self.robust)

    def with_scale(self, var_scale: FloatArray) -> ObsWeights:
        return ObsWeights(self.exclude, var_scale, self.robust)


RTKLIB_ERR_CBIAS_M = 0.3  # code bias error std
RTKLIB_ERR_BRDCI = 0.5  # broadcast iono model error factor
RTKLIB_ERR_SAAS_M = 0.3  # Saastamoinen model error std
RTKLIB_ERR_ION_M = 5.0  # no iono correction
RTKLIB_ERR_TROP_M = 3.0  # no tropo correction
RTKLIB_MIN_EL_DEG = 5.0  # elevation floor of the receiver error term


def paper_cofactor(el_deg: FloatArray, cn0_dbhz: FloatArray, p: PaperWeightConfig) -> FloatArray:
    """Eq. (8) of Wen et al. 2019: variance cofactor from elevation and C/N0 (1 = best).

    q = 1/sin^2(el) * 10^(-(s-T)/a) * ((A / 10^(-(F-T)/a) - 1) (s-T)/(F-T) + 1)  for s < T,
    q = 1/sin^2(el) for s >= T. At s = F the C/N0 factor equals A. Without C/N0 (NaN) only
    the elevation term is used.
    """
    s = np.asarray(cn0_dbhz, dtype=np.float64)
    sin_el = np.sin(np.radians(np.maximum(np.asarray(el_deg, dtype=np.float64), 1.0)))
    t, a, big_a, f = p.T_dbhz, p.a, p.A, p.F_dbhz
    snr = 10.0 ** (-(s - t) / a) * (
        (big_a / 10.0 ** (-(f - t) / a) - 1.0) * (s - t) / (f - t) + 1.0
    )
    snr = np.where(np.isfinite(s) & (s < t), snr, 1.0)
    return np.asarray(snr / sin_el**2)


def rtklib_variance_m2(
    sys: npt.NDArray[np.str_],
    el_deg: FloatArray,
    var_eph_m2: FloatArray,
    iono_l1_m: FloatArray,
    p: RtklibWeightConfig,
    iono_on: bool,
    tropo_on: bool,
    iono_var_scale: FloatArray | float = 1.0,
) -> FloatArray:
    """RTKLIB 2.4.3 `rescode` variance: varerr + ephemeris + code bias + iono + tropo (m^2).

    `iono_l1_m` is the ionosphere model's delay at its own frequency; `iono_var_scale` takes
    its variance to the signal's (RTKLIB: (f_L1/f)^2; the ICD mode: its square). The
    elevation is floored at 5 deg in the receiver term (RTKLIB's MIN_EL).
    """
    sin_el = np.sin(np.radians(np.maximum(el_deg, RTKLIB_MIN_EL_DEG)))
    sin_el_t = np.sin(np.radians(el_deg))
    fact = np.where(sys == "R", p.efact_glonass, 1.0)
    e0, e1, e2 = p.err[0], p.err[1], p.err[2]
    var = fact**2 * e0**2 * (e1**2 + e2**2 / sin_el)
    var = var + var_eph_m2 + RTKLIB_ERR_CBIAS_M**2
    if iono_on:
        var = var + (RTKLIB_ERR_BRDCI * iono_l1_m) ** 2 * iono_var_scale
    else:
        var = var + RTKLIB_ERR_ION_M**2
    var = var + ((RTKLIB_ERR_SAAS_M / (sin_el_t + 0.1)) ** 2 if tropo_on else RTKLIB_ERR_TROP_M**2)
    return np.asarray(var)
