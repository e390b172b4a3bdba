"""What the reported σ are scaled by: the residuals' own level. Epoch methods scale their
covariance by the epoch's a-posteriori variance of unit weight (`unit_variance`); a graph's
marginals by the drive's level over a window (`drive_variance_factor`), since a graph's errors
are what persists over the epochs it pools."""

from __future__ import annotations

import bisect

import numpy as np
import numpy.typing as npt

from fgnss.gnss import fde

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

SIGMA_WINDOW_S = 120.0  # a graph's σ: the residuals' level over this window (`finalize`)


def unit_variance(
    residual_m: FloatArray,
    var_m2: FloatArray,
    used: BoolArray,
    clock_col: npt.NDArray[np.intp],
    n_clk: int,
) -> FloatArray:
    """Per epoch, the a-posteriori variance of unit weight sum(v^2/var) / (n - p); NaN where
    nothing is redundant. Times the a-priori covariance it is what the residuals say the
    errors are: urban pseudoranges are far noisier than their weights claim (on tst2019 it
    takes the 3-sigma coverage of WLS-EF's errors from 47-60 % to 93-98 %)."""
    stat, dof = fde.chi_square(np.nan_to_num(residual_m), var_m2, used, clock_col, n_clk)
    return np.where(dof >= 1, stat / np.maximum(dof, 1), np.nan)


def drive_variance_factor(
    t_ns: npt.NDArray[np.int64], unit_var: FloatArray, window_s: float, causal: bool = False
) -> FloatArray:
    """Per epoch the factor a graph's marginal covariance is scaled by: the larger of 1, the
    median `unit_var` of the drive and that of the epochs within `window_s` (`causal`: of
    the drive so far and of the last `window_s`, for the online modes). A graph pools many
    epochs, and its errors are what persists over them (NLOS biases over a stop or a block),
    which one epoch's residuals neither show nor average out: scaling the marginals by each
    epoch's own factor, as epoch methods do, left tst2019's batch errors within 3σ on
    85/87/82 % (E/N/U) with 3σ at 5.4× the median error; the level over two minutes gives
    99/100/100 % at 4.9/3.9/3.9× (tools/sigma_coverage.py)."""
    t = (t_ns - t_ns[0]) / 1e9 if t_ns.size else np.zeros(0)
    f = np.asarray(unit_var, dtype=np.float64)
    good = np.isfinite(f)
    out = np.ones(f.size)
    lo = np.searchsorted(t, t - window_s, side="left")
    hi = np.arange(1, f.size + 1) if causal else np.searchsorted(t, t + window_s, side="right")
    whole = float(np.median(f[good])) if good.any() else 1.0
    seen: list[float] = []  # causal: the drive's finite factors so far, sorted
    for e in range(f.size):
        w = f[lo[e] : hi[e]]
        w = w[np.isfinite(w)]
        level = float(np.median(w)) if w.size else 1.0
        if causal:
            if good[e]:
                bisect.insort(seen, float(f[e]))
            so_far = seen[len(seen) // 2] if seen else 1.0
            out[e] = max(1.0, so_far, level)
        else:
            out[e] = max(1.0, whole, level)
    return out
