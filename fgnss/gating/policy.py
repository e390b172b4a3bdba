"""The gating policy (no I/O): labels -> one `ObsWeights` per drive (`drop`, `inflate`,
`robust`) with a geometry guard that never leaves an epoch unsolvable, and the epoch
solvers' robust re-weighting of the gated observations (Huber IRLS). The graph modes take
the same weights: `robust` marks the gated pseudoranges for their kernel."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gating.skyplot import azel_to_enu
from fgnss.gnss.epoch_solvers import EpochSolutions, solve_epochs
from fgnss.gnss.model import EpochSolverOptions, dops, min_satellites
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.weighting import ObsWeights

BoolArray = npt.NDArray[np.bool_]


@dataclass
class GateResult:
    """A drive's gate: per observation (E, S) its label and reason, the weights the solvers
    take, which observations were gated; per epoch (E,) where the geometry guard stepped in."""

    label: npt.NDArray[np.str_]  # los | nlos_bus | nlos_building | uncertain | unknown
    reason: npt.NDArray[np.str_]
    weights: ObsWeights
    gated: BoolArray  # nlos (or uncertain when counted as nlos)
    guard_epochs: BoolArray

    @property
    def exclude(self) -> BoolArray:
        return self.weights.exclude


def apply_policy(
    batch: EpochBatch,
    label: npt.NDArray[np.str_],
    reason: npt.NDArray[np.str_],
    ref: EpochSolutions,
    cfg: Config,
    guard_geometry: bool = True,
) -> GateResult:
    """Turn labels into weights per `gating.policy`. `drop` excludes the gated observations
    of an epoch only if what is left fixes it (`min_satellites`) with PDOP <= `max_pdop`;
    otherwise (the guard) they are inflated instead. A graph does not need the guard (its
    Doppler and motion factors carry an epoch with too few satellites): with
    `guard_geometry` False every gated observation is dropped."""
    g = cfg.gating
    gated = np.char.startswith(label, "nlos") | ((label == "uncertain") & g.uncertain_as_nlos)
    gated &= batch.valid
    exclude = np.zeros_like(gated)
    var_scale = np.ones(gated.shape)
    guard = np.zeros(batch.n_epochs, dtype=bool)
    inflated = np.where(gated, g.inflate_factor, 1.0)
    rows = np.flatnonzero(gated.any(axis=1))
    if g.policy == "drop" and rows.size:
        keep = ref.used[rows] & ~gated[rows]
        n_clk = len(batch.clock_systems)
        need = min_satellites(keep, batch.clock_col[rows], n_clk)
        los = np.nan_to_num(azel_to_enu(ref.az_deg[rows], ref.el_deg[rows]))
        pdop = np.nan_to_num(dops(los, keep, batch.clock_col[rows], n_clk)[:, 1], nan=np.inf)
        ok = ((keep.sum(axis=1) >= need) & (pdop <= g.max_pdop)) | (not guard_geometry)
        exclude[rows[ok]] = gated[rows[ok]]
        guard[rows[~ok]] = True
        var_scale[rows[~ok]] = inflated[rows[~ok]]
    elif g.policy == "inflate":
        var_scale = inflated
    reason = reason.astype("<U32")
    reason[exclude] = np.char.add(reason[exclude], ":dropped")
    guarded = guard[:, None] & gated
    reason[guarded] = np.char.add(reason[guarded], ":guard_inflated")
    robust = gated & ~exclude if g.policy == "robust" else None
    return GateResult(label, reason, ObsWeights(exclude, var_scale, robust), gated, guard)


def solve_weighted(
    batch: EpochBatch, cfg: Config, opts: EpochSolverOptions, gate: GateResult
) -> EpochSolutions:
    """The epoch solvers under the gate's weights; under `robust` the gated observations are
    re-weighted with Huber's kernel (`gating.huber_k`, `gating.irls_iterations` passes)
    instead of dropped."""
    w = gate.weights
    sol = solve_epochs(batch, cfg.gnss, cfg.solver, opts, w)
    if w.robust is None:
        return sol
    k = cfg.gating.huber_k
    for _ in range(cfg.gating.irls_iterations):
        z = np.abs(np.nan_to_num(sol.residual_m)) / np.sqrt(sol.var_m2)
        down = w.robust & (z > k)
        scale = np.where(down, np.maximum(z, 1e-9) / k, w.var_scale)
        sol = solve_epochs(batch, cfg.gnss, cfg.solver, opts, w.with_scale(scale))
    return sol
