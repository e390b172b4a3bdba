"""Solution validation and fault detection and exclusion for the single-epoch solvers.

Validation (every epoch solver, every mode): the chi-square test of the fix's residuals,
sum(v_i^2 / sigma_i^2) over the used pseudoranges against the (1 - `gnss.chi2_alpha`) quantile
of chi-square with n_used - (3 + clocks) degrees of freedom. The sigma_i are RTKLIB 2.4.3's
SPP variances whatever the method weights with, so the test means the same for LS, LS-EF and
WLS-EF (a unit or eq. (8) weight is a relative weight, not a measurement sigma). Under
`gnss.compat: rtklib` the threshold is RTKLIB's rounded table and a failing epoch is dropped,
as RTKLIB's `valsol` drops it; otherwise the fix is kept with status `chi2_fail`.

FDE (`gnss.fde: raim`): while an epoch fails the test, the satellite whose exclusion gives
the smallest test statistic (relative to its threshold) is excluded, as RTKLIB's RAIM picks
among leave-one-out solutions but repeated, as long as the geometry guard allows (one
redundant pseudorange left, a fix that passes the GDOP check, at most
`gnss.fde_max_exclusions` per epoch) and the exclusion is identifiable: when two different
exclusions would both pass, the epoch keeps `chi2_fail` rather than a fix that may be the
wrong one's. Leave-one-out rather than the largest standardized
residual: with the few redundant ranges of an urban epoch, one biased range leaks into the
others' residuals and the largest is often not the biased one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from functools import lru_cache

import numpy as np
import numpy.typing as npt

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


def chi2_sf(x: float, dof: int) -> float:
    """P(X > x) for X ~ chi-square with `dof` (integer) degrees of freedom, in closed form
    (the regularised upper incomplete gamma of integer and half-integer shape)."""
    if x <= 0:
        return 1.0
    h = x / 2.0
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= h / i
            total += term
        return math.exp(-h) * total
    total = math.erfc(math.sqrt(h))
    term = math.sqrt(h) / math.gamma(1.5)
    for i in range(1, (dof - 1) // 2 + 1):
        if i > 1:
            term *= h / (i - 0.5)
        total += math.exp(-h) * term
    return total


@lru_cache(maxsize=4096)
def chi2_quantile(alpha: float, dof: int) -> float:
    """The x with P(X > x) = alpha (bisection on the log-scale sf; scipy-free: importing
    scipy.stats cost 0.35 s per run)."""
    lo, hi = 0.0, max(2.0 * dof, 10.0)
    while chi2_sf(hi, dof) > alpha:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_sf(mid, dof) > alpha:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-10 * hi:
            break
    return 0.5 * (lo + hi)


def chi2_limit(dof: IntArray, gnss: GnssConfig) -> FloatArray:
    """Test threshold per epoch (inf where dof < 1: nothing to test)."""
    d = np.asarray(dof, dtype=np.int64)
    out = np.full(d.shape, np.inf)
    ok = d >= 1
    alpha = 0.001 if gnss.compat == "rtklib" else gnss.chi2_alpha
    table = ok & (d <= len(RTKLIB_CHISQR)) & (gnss.compat == "rtklib")
    out[table] = RTKLIB_CHISQR[d[table] - 1]
    rest = ok & ~table
    if np.any(rest):
        uniq = np.unique(d[rest])
        lut = {int(v): chi2_quantile(alpha, int(v)) for v in uniq}
        out[rest] = [lut[int(v)] for v in d[rest]]
    return out


def clocks_present(used: BoolArray, clock_col: npt.NDArray[np.intp], n_clk: int) -> BoolArray:
    """(E, n_clk): whether each clock has at least one used pseudorange, per epoch."""
    present = np.zeros((used.shape[0], n_clk), dtype=bool)
    for c in range(n_clk):
        present[:, c] = np.any(used & (clock_col == c), axis=1)
    return present


def n_parameters(used: BoolArray, clock_col: npt.NDArray[np.intp], n_clk: int) -> IntArray:
    """3 + the clocks that have at least one used pseudorange, per epoch."""
    present = clocks_present(used, clock_col, n_clk)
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


@dataclasses.dataclass
class EpochRows:
    """What FDE reads of a (re-)solved set of epochs."""

    x: FloatArray  # (n, 3 + K) state at the fix
    status: npt.NDArray[np.str_]
    used: BoolArray  # (n, S)
    chi2: FloatArray  # (n,) test statistic (NaN: not tested)
    chi2_limit: FloatArray


Resolve = Callable[[npt.NDArray[np.intp], BoolArray, FloatArray], EpochRows]


def exclusion_loop(
    candidates: npt.NDArray[np.intp],
    rows: EpochRows,
    exclude: BoolArray,
    clock_col: npt.NDArray[np.intp],
    n_clk: int,
    gnss: GnssConfig,
    resolve: Resolve,
) -> tuple[BoolArray, BoolArray]:
    """Exclude satellites from the failing `candidates` epochs one at a time (no I/O).

    Each round solves every failing epoch once without each of its used satellites (all
    trials in one batched `resolve(epochs, exclude_rows, x0)` call) and keeps, per epoch, the
    exclusion with the smallest statistic / threshold among the trials that still give a fix;
    a trial is allowed only while one redundant pseudorange remains. `rows` is the current
    solution of the candidates; returns the updated exclusion mask (E, S) and FDE's own.
    """
    exclude = exclude.copy()
    fde = np.zeros_like(exclude)
    cur = rows
    active = np.arange(candidates.size)
    for _ in range(gnss.fde_max_exclusions):
        active = active[cur.status[active] == "chi2_fail"]
        if active.size == 0:
            break
        # trials: (active epoch k, satellite s) with s used and one redundancy left without it
        k_idx, s_idx = np.nonzero(cur.used[active])
        after = cur.used[active][k_idx].copy()
        after[np.arange(k_idx.size), s_idx] = False
        eps = candidates[active][k_idx]
        spare = after.sum(axis=1) - n_parameters(after, clock_col[eps], n_clk)
        ok = spare >= 1
        k_idx, s_idx, eps = k_idx[ok], s_idx[ok], eps[ok]
        if k_idx.size == 0:
            break
        trial = exclude[eps].copy()
        trial[np.arange(k_idx.size), s_idx] = True
        new = resolve(eps, trial, cur.x[active][k_idx])
        fixed = np.isin(new.status, ["ok", "chi2_fail"]) & np.isfinite(new.chi2)
        score = np.where(fixed, new.chi2 / new.chi2_limit, np.inf)
        order = np.lexsort((score, k_idx))  # per epoch, its trials by score
        head = np.flatnonzero(np.r_[True, k_idx[order][1:] != k_idx[order][:-1]])
        first = order[head]
        # the runner-up: an epoch where two different exclusions both pass is ambiguous
        nxt = np.minimum(head + 1, order.size - 1)
        second = np.where(
            (head + 1 < order.size) & (k_idx[order][nxt] == k_idx[first]),
            score[order][nxt],
            np.inf,
        )
        ambiguous = (score[first] <= 1.0) & (second <= 1.0)
        best = np.full(active.size, -1)
        good = np.isfinite(score[first]) & ~ambiguous
        best[k_idx[first[good]]] = first[good]
        take = best >= 0
        if not np.any(take):
            break
        tk = best[take]
        e_acc = candidates[active[take]]
        exclude[e_acc] = trial[tk]
        fde[e_acc, s_idx[tk]] = True
        cur = _replace_rows(cur, active[take], new, tk)
        active = active[take]
    return exclude, fde


def _replace_rows(
    cur: EpochRows, where: npt.NDArray[np.intp], new: EpochRows, take: npt.NDArray[np.intp]
) -> EpochRows:
    out = {}
    for f in dataclasses.fields(EpochRows):
        a = getattr(cur, f.name).copy()
        a[where] = getattr(new, f.name)[take]
        out[f.name] = a
    return EpochRows(**out)
