"""Single-epoch receiver velocity from Doppler (no I/O): the range-rate least squares that
stationary detection uses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.frames import azel
from fgnss.gnss.observables import EpochBatch

FloatArray = npt.NDArray[np.float64]

DOPPLER_MASK_DEG = 10.0


@dataclass
class DopplerVelocity:
    v_ecef_mps: FloatArray  # (E, 3), NaN where not solved
    drift_mps: FloatArray  # (E,) receiver clock drift (m/s)
    n_used: npt.NDArray[np.int64]  # (E,) Doppler measurements used


def doppler_velocity(
    batch: EpochBatch,
    x_ecef_m: FloatArray,
    ok: npt.NDArray[np.bool_],
    reject_mps: float = 1.0,
) -> DopplerVelocity:
    """Velocity and clock drift per epoch from the Doppler of satellites above 10 deg, at
    the fixes `x_ecef_m` (E, 3) where `ok`: range rate -lambda D = u . (v_sv - v) + drift
    (u: unit line of sight receiver -> satellite), solved by least squares; then once more
    without the measurements whose residual exceeds `reject_mps` (NLOS Doppler)."""
    n_ep = batch.n_epochs
    x = np.where(ok[:, None], np.nan_to_num(x_ecef_m), 0.0)
    los = batch.x_sv_ecef_m - x[:, None, :]
    u = los / np.linalg.norm(los, axis=2, keepdims=True)
    _, el = azel(x[:, None, :], batch.x_sv_ecef_m)
    rr = -batch.doppler_hz * CLIGHT_MPS / batch.freq_hz
    w = (
        batch.valid
        & ok[:, None]
        & np.isfinite(rr)
        & np.all(np.isfinite(u), axis=2)
        & (np.nan_to_num(el, nan=-90.0) >= DOPPLER_MASK_DEG)
    )
    h = np.concatenate([-u, np.ones((*u.shape[:2], 1))], axis=2)  # unknowns v, drift
    y = rr - np.einsum("esk,esk->es", u, batch.v_sv_ecef_mps)
    h, y = np.nan_to_num(h), np.nan_to_num(y)
    sol = np.full((n_ep, 4), np.nan)
    for _ in range(2):
        wf = w.astype(float)
        n_mat = np.einsum("es,esi,esj->eij", wf, h, h)
        rhs = np.einsum("es,esi,es->ei", wf, h, y)
        good = w.sum(axis=1) >= 5
        good &= np.linalg.cond(np.where(good[:, None, None], n_mat, np.eye(4))) < 1e8
        sol = np.full((n_ep, 4), np.nan)
        sol[good] = np.linalg.solve(n_mat[good], rhs[good][..., None])[..., 0]
        res = y - np.einsum("esi,ei->es", h, np.nan_to_num(sol))
        w = w & (np.abs(res) <= reject_mps) & good[:, None]
    return DopplerVelocity(sol[:, :3], sol[:, 3], w.sum(axis=1))
