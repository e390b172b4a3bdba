"""A graph method on a drive (no I/O): its inputs under the gate's weights, the smoother
of its mode, the yaw-convention check (a wrong convention: solved again without heading
factors), the statuses of fixes with a note, and the per-satellite outputs."""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.epoch_solvers import EpochSolutions, finalize
from fgnss.gnss.model import EpochSolverOptions
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.sigma import SIGMA_WINDOW_S
from fgnss.gnss.weighting import ObsWeights
from fgnss.graph.factors import RelativePose
from fgnss.graph.guards import yaw_verdict
from fgnss.graph.inputs import drive_inputs
from fgnss.graph.smoothers import GraphRun, solve_batch_graph, solve_online
from fgnss.status import Status, flag_fixes, is_fix, yaw_dropouts

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
log = logging.getLogger(__name__)


def solve_graph(
    batch: EpochBatch,
    cfg: Config,
    opts: EpochSolverOptions,
    ref: EpochSolutions,
    mode: str,
    weights: ObsWeights | None = None,
    yaw_rad: FloatArray | None = None,
    no_scan: BoolArray | None = None,
    progress: bool = False,
    name: str = "",
    odometry: list[RelativePose | None] | None = None,
) -> tuple[EpochSolutions, GraphRun | None]:
    """One graph mode (`epoch`, `batch`, `gnc`, `isam2`, `fixed-lag`) on the batch under
    the gate's `weights` (None: ungated). Fixes at epochs the gate could not see (`no_scan`)
    or without a yaw get the statuses `ok_no_scan` / `ok_no_yaw`: their pseudoranges went in
    ungated / without heading. `odometry` (per epoch, from the previous one) adds the LiDAR
    odometry's relative-pose factors; `graph.tdcp` the carrier-phase displacements (kept in
    the run's `tdcp`)."""
    if mode == "epoch":
        from fgnss.graph.epoch import solve_epoch_graphs

        return solve_epoch_graphs(batch, cfg, opts, ref, weights), None
    n_clk = len(batch.clock_systems)
    name = name or mode
    causal = mode in ("isam2", "fixed-lag")  # their fixes, stops and σ from the past only

    def run_mode(yaw: FloatArray | None) -> GraphRun:
        inp = drive_inputs(batch, cfg, opts, ref, weights, yaw, odometry=odometry, causal=causal)
        if mode in ("batch", "gnc"):
            r = solve_batch_graph(inp, cfg, n_clk, mode == "gnc", progress, name)
        else:
            r = solve_online(inp, cfg, n_clk, mode, progress, name)
        r.tdcp = inp.tdcp
        return r

    run = run_mode(yaw_rad)
    if yaw_rad is not None:
        verdict = check_yaw_convention(run, yaw_rad)
        if verdict != "ok":
            log.warning(
                "%s: the INS yaw disagrees with the GNSS velocity (%s); solved again without "
                "heading factors. Yaw must be ENU (counter-clockwise from East); heading from "
                "north is 90 deg - yaw",
                name,
                verdict,
            )
            run = run_mode(None)
            run.status = flag_fixes(run.status, yaw_rejected=True, no_scan=no_scan)
        else:
            run.status = flag_fixes(run.status, no_yaw=yaw_dropouts(yaw_rad), no_scan=no_scan)
    else:
        run.status = flag_fixes(run.status, no_scan=no_scan)
    if run.tdcp is not None and not any(p.disp is not None for p in run.tdcp):
        from collections import Counter

        why = ", ".join(f"{k} {v}" for k, v in Counter(p.status for p in run.tdcp).most_common(3))
        log.warning(
            "%s: graph.tdcp is on but no carrier-phase pair passed (%s): solved without TDCP",
            name, why,
        )  # fmt: skip
    n_jump = int(np.sum(run.status == "clock_jump"))
    if n_jump:
        log.warning(
            "%s: %d receiver clock jump(s) detected; the clock link was cut there", name, n_jump
        )
    return to_solutions(run, batch, cfg, opts, weights, ref.status, causal), run


def check_yaw_convention(run: GraphRun, yaw_rad: FloatArray) -> str:
    """`ok`, or why the yaw disagrees with the solution's course over ground (median over
    epochs faster than 2 m/s): e.g. a heading from north given where ENU yaw is expected."""
    return yaw_verdict(run.x_m[:, :3], run.v_ecef_mps, yaw_rad)


def to_solutions(
    run: GraphRun,
    batch: EpochBatch,
    cfg: Config,
    opts: EpochSolverOptions,
    weights: ObsWeights | None = None,
    ref_status: npt.NDArray[np.str_] | None = None,
    causal: bool = False,
) -> EpochSolutions:
    """Residuals, DOPs and per-satellite outputs at the graph's states (no GDOP gate: the
    motion model carries weak geometry), the marginals scaled by the drive's variance factor
    (`drive_variance_factor`; `causal` for the online modes). Epochs the graph had not
    reached (waiting for a WLS fix) say why: the reference's status (`ref_status`), else
    the epoch's own."""
    status = run.status.copy()
    waiting = status == Status.NO_FIX_YET
    if ref_status is not None:
        status[waiting] = ref_status[waiting]
    else:
        for e, why in enumerate(batch.epoch_status):  # unreadable or misdated epochs say so
            if why and waiting[e]:
                status[e] = why.split(":")[0]
    # fixes with a note (clock_jump, gap_restart, ok_yaw_rejected, ok_no_scan, ok_no_yaw)
    flagged = is_fix(run.status) & (run.status != Status.OK)
    status[flagged] = "ok"
    n_iter = np.zeros(batch.n_epochs, dtype=np.int64)
    sol = finalize(
        batch,
        run.x_m,
        status,
        n_iter,
        cfg.gnss,
        cfg.solver,
        opts,
        weights,
        cov_ecef_m2=run.cov_ecef_m2,
        gdop_gate=False,
        validate=False,
        factor_window_s=SIGMA_WINDOW_S,
        causal=causal,
    )
    sol.status = np.where(flagged & (sol.status == "ok"), run.status, sol.status)
    return sol
