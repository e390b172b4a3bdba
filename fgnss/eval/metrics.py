"""Accuracy metrics of the paper's Tables II/IV plus availability and RMS per axis."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.gnss.frames import ecef_to_enu, ecef_to_geodetic, enu_rotation

FloatArray = npt.NDArray[np.float64]

METRIC_KEYS = (
    "n_epochs",
    "n_solved",
    "availability",
    "mae_3d_m",
    "std_3d_m",
    "rmse_3d_m",
    "rmse_h_m",
    "rmse_v_m",
    "p50_h_m",
    "p95_h_m",
    "pct_3d_lt_5m",
    "pct_3d_lt_10m",
    "pct_3d_gt_15m",
    "mean_excluded",
)


def enu_errors(x_ecef_m: FloatArray, truth_llh: FloatArray) -> FloatArray:
    """Solution minus truth in the truth point's ENU frame (E, 3); NaN where either is NaN.

    Where the truth has no height, the up error is NaN (horizontal errors use the truth's
    horizontal position at the solution's height).
    """
    ref = truth_llh.copy()
    no_h = ~np.isfinite(ref[:, 2])
    ref[no_h, 2] = 0.0
    enu = ecef_to_enu(x_ecef_m, ref)
    if np.any(no_h):
        # horizontal error at the solution height: re-reference at that height
        llh_sol = ecef_to_geodetic(np.where(np.isfinite(x_ecef_m), x_ecef_m, 0.0))
        ref2 = ref.copy()
        ref2[:, 2] = llh_sol[:, 2]
        enu2 = ecef_to_enu(x_ecef_m, ref2)
        enu[no_h, :2] = enu2[no_h, :2]
        enu[no_h, 2] = np.nan
    return enu


def _f(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def compute_metrics(
    err_enu_m: FloatArray,
    has_truth: npt.NDArray[np.bool_],
    solved: npt.NDArray[np.bool_],
    n_excluded: npt.ArrayLike,
) -> dict[str, Any]:
    """Metrics over the epochs that have truth. `solved` marks epochs with a position.

    MAE is the mean 3D error norm (as in the paper's tables); Std its standard deviation.
    Without truth heights the 3D rows are computed from horizontal errors and flagged by
    `horizontal_only`. `has_truth` marks the epochs counted in `n_epochs`.
    """
    n_ep = int(np.sum(has_truth))
    ok = has_truth & solved & np.all(np.isfinite(err_enu_m[:, :2]), axis=1)
    e = err_enu_m[ok]
    h = np.hypot(e[:, 0], e[:, 1])
    horizontal_only = bool(e.size and not np.all(np.isfinite(e[:, 2])))
    d3 = h if horizontal_only else np.linalg.norm(e, axis=1)
    n = int(ok.sum())
    exc = np.asarray(n_excluded, dtype=np.float64)[ok]

    def pct(mask: npt.NDArray[np.bool_]) -> float | None:
        return _f(100.0 * float(mask.mean())) if n else None

    out: dict[str, Any] = {
        "n_epochs": n_ep,
        "n_solved": n,
        "availability": _f(n / n_ep) if n_ep else None,
        "mae_3d_m": _f(float(d3.mean())) if n else None,
        "std_3d_m": _f(float(d3.std())) if n else None,
        "rmse_3d_m": _f(float(np.sqrt(np.mean(d3**2)))) if n else None,
        "rmse_h_m": _f(float(np.sqrt(np.mean(h**2)))) if n else None,
        "rmse_v_m": None if horizontal_only or not n else _f(float(np.sqrt(np.mean(e[:, 2] ** 2)))),
        "p50_h_m": _f(float(np.percentile(h, 50))) if n else None,
        "p95_h_m": _f(float(np.percentile(h, 95))) if n else None,
        "pct_3d_lt_5m": pct(d3 < 5.0),
        "pct_3d_lt_10m": pct(d3 < 10.0),
        "pct_3d_gt_15m": pct(d3 > 15.0),
        "mean_excluded": _f(float(exc.mean())) if n else None,
        "mae_h_m": _f(float(h.mean())) if n else None,
        "horizontal_only": horizontal_only,
    }
    return out


def sigma_calibration(
    err_enu_m: FloatArray, cov_ecef_m2: FloatArray, truth_llh: FloatArray
) -> dict[str, Any]:
    """How well the reported σ describe the errors, per axis (E, N, U), over the epochs with
    an error and a covariance: the share within 3σ (%; RTKLIB users expect 93-97) and the
    median 3σ over the median |error| (a Gaussian with the right σ: 4.45; far above: σ too
    pessimistic to be of use)."""
    r = enu_rotation(truth_llh[:, 0], truth_llh[:, 1])
    cov = np.einsum("eij,ejk,elk->eil", r, cov_ecef_m2, r)
    s = np.sqrt(np.stack([cov[:, i, i] for i in range(3)], axis=1))
    ok = np.all(np.isfinite(err_enu_m), axis=1) & np.all(np.isfinite(s) & (s > 0), axis=1)
    e, s = np.abs(err_enu_m[ok]), s[ok]
    if not ok.any():
        return {"n": 0}
    return {
        "n": int(ok.sum()),
        "within_3sigma_pct": [round(float(v), 1) for v in 100.0 * (e <= 3.0 * s).mean(axis=0)],
        "median_3sigma_over_median_err": [
            round(float(v), 2) for v in np.median(3.0 * s, axis=0) / np.median(e, axis=0)
        ],
    }
