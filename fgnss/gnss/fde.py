"""Solution validation and fault detection and exclusion for the single-epoch solvers.

Validation (every epoch solver, every mode): the chi-square test of the fix's residuals,
sum(v_i^2 / sigma_i^2) over the used pseudoranges against the (1 - `gnss.chi2_alpha`) quantile
of chi-square with n_used - (3 + clocks) degrees of freedom. The sigma_i are RTKLIB 2.4.3's
SPP variances whatever the method weights with, so the test means the same for LS, LS-EF and
WLS-EF (a unit or eq. (8) weight is a relative weight, not a measurement sigma). Under
`gnss.compat: rtklib` the threshold is RTKLIB's rounded table and a failing epoch is dropped,
as RTKLIB's `valsol` drops it; otherwise the fix is kept with status `chi2_fail`.

FDE (`gnss.fde: raim`): while an epoch fails the test, the pseudorange with the largest
standardized residual (Baarda's w: v_i / sqrt(Q_v,ii), Q_v = R - H N^-1 H^T) is excluded and
the epoch solved again, as long as the geometry guard allows (one redundant observation
left, at most `gnss.fde_max_exclusions` per epoch, the re-solved fix `ok` or `chi2_fail`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from scipy.stats import chi2 as chi2_dist

from fgnss.config import GnssConfig

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

# RTKLIB 2.4.3 `chisqr[]`: chi-square quantiles at alpha = 0.001, rounded as RTKLIB has them
RTKLIB_CHISQR = np.array(
    [
        10.8, 13.8, 16.3, 18.5, 20.5, 22.5, 24.3, 26.1, 27.9, 29.6,
        31.3, 32.9, 34.5, 36.1, 37.7, 39.3, 40.8, 42.3, 43.8, 45.3,
        46.8, 48.3, 49.7, 51.2, 52.6, 54.1, 55.5, 56.9, 58.3, 59.7,
        61.1, 62.5, 63.9, 65.2, 66.6, 68.0, 69.3, 70.7, 72.1, 73.4,
        74.7, 76.0, 77.3, 78.6, 80.0, 81.3, 82.6, 84.0, 85.4, 86.7,
        88.0, 89.3, 90.6, 91.9, 93.3, 94.7, 96.0, 97.4, 98.7, 100,
        101, 102, 103, 104, 105, 107, 108, 109, 110, 112,
        113, 114, 115, 116, 118, 119, 120, 122, 123, 125,
        126, 127, 128, 129, 131, 132, 133, 134, 135, 137,
        138, 139, 140, 142, 143, 144, 145, 147, 148, 149,
    ]
)  # fmt: skip


def chi2_limit(dof: IntArray, gnss: GnssConfig) -> FloatArray:
    """Test threshold per epoch (inf where dof < 1: nothing to test)."""
    d = np.asarray(dof, dtype=np.int64)
    out = np.full(d.shape, np.inf)
    ok = d >= 1
    if gnss.compat == "rtklib":
        table = ok & (d <= len(RTKLIB_CHISQR))
        out[table] = RTKLIB_CHISQR[d[table] - 1]
        rest = ok & ~table
        out[rest] = chi2_dist.isf(0.001, d[rest])
    else:
        out[ok] = chi2_dist.isf(gnss.chi2_alpha, d[ok])
    return out


def n_parameters(used: BoolArray, clock_col: npt.NDArray[np.intp], n_clk: int) -> IntArray:
    """3 + the clocks that have at least one used pseudorange, per epoch."""
    present = np.zeros((used.shape[0], n_clk), dtype=bool)
    for c in range(n_clk):
        present[:, c] = np.any(used & (clock_col == c), axis=1)
    return np.asarray(3 + present.sum(axis=1), dtype=np.int64)


def chi_square(
    residual_m: FloatArray,
    var_m2: FloatArray,
    used: BoolArray,
    clock_col: npt.NDArray[np.intp],
    n_clk: int,
) -> tuple[FloatArray, IntArray]:
    """Test statistic sum(v^2 / var) over the used pseudoranges and its degrees of freedom."""
    stat = np.sum(np.where(used, residual_m**2 / np.where(used, var_m2, 1.0), 0.0), axis=1)
    dof = used.sum(axis=1) - n_parameters(used, clock_col, n_clk)
    return np.asarray(stat, dtype=np.float64), np.asarray(dof, dtype=np.int64)


def standardized_residuals(
    residual_m: FloatArray, jac: FloatArray, var_m2: FloatArray, used: BoolArray
) -> FloatArray:
    """Baarda's w per pseudorange (n, S): v / sqrt(Q_v,ii); NaN where not used or where the
    pseudorange alone determines a parameter (Q_v,ii ~ 0)."""
    w8 = np.where(used, 1.0 / np.where(used, var_m2, 1.0), 0.0)
    h = np.where(used[..., None], jac, 0.0)
    n_mat = np.einsum("nsi,ns,nsj->nij", h, w8, h)
    absent = np.all(h == 0.0, axis=1)  # a clock without pseudoranges: hold it
    idx = np.arange(n_mat.shape[1])
    n_mat[:, idx, idx] += np.where(absent, 1.0, 0.0)
    q = np.linalg.pinv(n_mat)
    hqh = np.einsum("nsi,nij,nsj->ns", h, q, h)
    qv = var_m2 - hqh
    good = used & (qv > 1e-9 * var_m2)
    return np.where(good, residual_m / np.sqrt(np.where(good, qv, 1.0)), np.nan)


@dataclasses.dataclass
class EpochRows:
    """What FDE reads of a (re-)solved set of epochs."""

    x: FloatArray  # (n, 3 + K) state at the fix, NaN where none
    status: npt.NDArray[np.str_]
    used: BoolArray
    residual_m: FloatArray
    test_var_m2: FloatArray  # the variances of the chi-square test
    jac: FloatArray


def exclusion_loop(
    candidates: npt.NDArray[np.intp],
    rows: EpochRows,
    exclude: BoolArray,
    clock_col: npt.NDArray[np.intp],
    n_clk: int,
    gnss: GnssConfig,
    resolve: Callable[[npt.NDArray[np.intp], BoolArray, FloatArray], EpochRows],
) -> tuple[BoolArray, BoolArray]:
    """Exclude satellites from the failing `candidates` epochs one at a time (no I/O).

    `rows` holds the current solution of the candidates (same order); `exclude` (E, S) is
    the exclusion mask so far and is returned updated, with the mask of FDE's own
    exclusions. `resolve(epochs, exclude_rows, x0)` solves those epochs again.
    """
    exclude = exclude.copy()
    fde = np.zeros_like(exclude)
    active = np.arange(candidates.size)
    cur = rows
    for _ in range(gnss.fde_max_exclusions):
        fail = cur.status[active] == "chi2_fail"
        active = active[fail]
        if active.size == 0:
            break
        w = standardized_residuals(
            cur.residual_m[active], cur.jac[active], cur.test_var_m2[active], cur.used[active]
        )
        has_w = np.any(np.isfinite(w), axis=1)
        worst = np.argmax(np.where(np.isfinite(w), np.abs(w), -1.0), axis=1)
        used_after = cur.used[active].copy()
        used_after[np.arange(active.size), worst] = False
        eps = candidates[active]
        cc = clock_col[eps]
        redundant = used_after.sum(axis=1) - n_parameters(used_after, cc, n_clk) >= 1
        go = has_w & redundant
        active, worst = active[go], worst[go]
        if active.size == 0:
            break
        eps = candidates[active]
        trial = exclude[eps].copy()
        trial[np.arange(active.size), worst] = True
        new = resolve(eps, trial, cur.x[active])
        accept = np.isin(new.status, ["ok", "chi2_fail"])
        acc = active[accept]
        exclude[eps[accept]] = trial[accept]
        fde[eps[accept], worst[accept]] = True
        cur = _replace_rows(cur, acc, new, accept)
        active = acc
    return exclude, fde


def _replace_rows(
    cur: EpochRows, where: npt.NDArray[np.intp], new: EpochRows, take: BoolArray
) -> EpochRows:
    out = {}
    for f in dataclasses.fields(EpochRows):
        a = getattr(cur, f.name).copy()
        a[where] = getattr(new, f.name)[take]
        out[f.name] = a
    return EpochRows(**out)
