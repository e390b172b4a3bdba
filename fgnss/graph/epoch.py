"""`fgo-epoch`: the single-epoch WLS posed as one GTSAM graph per epoch.

Each epoch is solved on its own: PseudorangeFactors (position in ECEF, one receiver clock
per system in s) with the numpy model's weights, elevation mask and iono/tropo delays
re-evaluated at every outer iteration, exactly as the Gauss-Newton WLS re-evaluates them.
The graph therefore has the WLS solution as its minimum; the equivalence test checks it.
"""

from __future__ import annotations

import gtsam
import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.epoch_solvers import EpochSolutions, finalize, ref_fixes
from fgnss.gnss.model import EpochSolverOptions
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.weighting import ObsWeights
from fgnss.graph.factors import key_clk, key_pos, pseudorange_factors
from fgnss.graph.inputs import epoch_measurements

FloatArray = npt.NDArray[np.float64]

OUTER_MAX_ITER = 10
OUTER_TOL_M = 1e-5


def solve_epoch_graphs(
    batch: EpochBatch,
    cfg: Config,
    opts: EpochSolverOptions,
    ref: EpochSolutions,
    weights: ObsWeights | None = None,
) -> EpochSolutions:
    """Solve each epoch that `ref` (the numpy WLS of the same options) solved, starting from
    the previous epoch's graph fix (the first from 100 m off `ref`'s); other epochs keep
    `ref`'s status."""
    n_ep, n_clk = batch.n_epochs, len(batch.clock_systems)
    x = np.full((n_ep, 3 + n_clk), np.nan)
    status = ref.status.copy()
    n_iter = np.zeros(n_ep, dtype=np.int64)
    gn = gtsam.GaussNewtonParams()  # the WLS is Gauss-Newton; LM's damping biases the
    gn.setRelativeErrorTol(1e-14)  # tiny position steps against the 1e8-scaled clock column
    gn.setAbsoluteErrorTol(1e-14)
    prev: FloatArray | None = None
    for e in np.flatnonzero(ref_fixes(ref)).tolist():
        status[e] = "ok"  # finalize validates the graph's fix again
        if prev is None:
            x0 = np.concatenate([ref.x_ecef_m[e] + 100.0, np.nan_to_num(ref.clock_m[e])])
        else:
            x0 = prev.copy()
        xe = x0
        for it in range(OUTER_MAX_ITER):
            m = epoch_measurements(batch, cfg.gnss, opts, xe, e, weights)
            if m is None:
                break
            graph = gtsam.NonlinearFactorGraph()
            pseudorange_factors(graph, m, 0, None)
            values = gtsam.Values()
            values.insert(key_pos(0), gtsam.Point3(*xe[:3]))
            for c in range(n_clk):
                values.insert(key_clk(c, 0), float(xe[3 + c]) / CLIGHT_MPS)
                if not np.any(m.sys_index == c):  # a system without satellites: hold its clock
                    graph.add(
                        gtsam.PriorFactorDouble(
                            key_clk(c, 0),
                            float(xe[3 + c]) / CLIGHT_MPS,
                            gtsam.noiseModel.Isotropic.Sigma(1, 1.0),
                        )
                    )
            res = gtsam.GaussNewtonOptimizer(graph, values, gn).optimize()
            xn = np.concatenate(
                [
                    res.atPoint3(key_pos(0)),
                    [res.atDouble(key_clk(c, 0)) * CLIGHT_MPS for c in range(n_clk)],
                ]
            )
            step = float(np.linalg.norm(xn[:3] - xe[:3]))
            xe = xn
            n_iter[e] = it + 1
            if step < OUTER_TOL_M:
                break
        else:
            status[e] = "no_convergence"
        for c in range(n_clk):  # the WLS reports 0 for a system without satellites
            if not np.any(ref.used[e] & (batch.clock_col[e] == c)):
                xe[3 + c] = 0.0
        x[e] = xe
        prev = xe
    return finalize(batch, x, status, n_iter, cfg.gnss, cfg.solver, opts, weights)
