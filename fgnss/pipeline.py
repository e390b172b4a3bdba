"""The solve pipeline: read -> measurement model -> per-method solvers -> results.

Stages (`fgnss.gnss.*`, `fgnss.gating`, `fgnss.graph`) do no I/O; this module wires them from
the configuration and the method registry (`fgnss.methods`): `solve_batch` runs methods on a
prepared drive, `run_solve` reads the inputs (`fgnss.inputs`), validates them, and writes each
method's files as soon as that method is done (`fgnss.outputs`), so an interrupted run keeps
what it finished.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from fgnss.config import Config, dump_config
from fgnss.errors import ConfigError, FgnssError
from fgnss.gnss.epoch_solvers import EpochSolutions, EpochSolverOptions, solve_epochs
from fgnss.gnss.frames import ecef_to_geodetic
from fgnss.gnss.observables import EpochBatch, prepare_epochs
from fgnss.inputs import read_inputs, read_obstacles_file, rtklib_epochs
from fgnss.io.results import (
    prepare_out_dir,
    write_json,
    write_text,
)
from fgnss.io.truth import Truth
from fgnss.methods import (
    METHODS,
    REFERENCE,
    MethodResult,
    SolveResult,
    check_methods,
    epoch_options,
    fixes,
)
from fgnss.outputs import (
    export_origin,
    online_consistency,
    plot_gated_skyplots,
    pos_header,
    report,
    run_record,
    truth_at_epochs,
    write_frames_and_detections,
    write_method,
    write_metrics,
    write_receiver_outputs,
    write_satellites_csv,
    write_truth_tum,
)

if TYPE_CHECKING:  # imported where used: gtsam, rosbags and scipy.ndimage cost 0.3 s a run
    from fgnss.gating.gate import EpochObstacles, GateResult
    from fgnss.graph.engine import DriveInputs, GraphRun
    from fgnss.sources.drive import DriveSource

log = logging.getLogger(__name__)


def solve_batch(
    batch: EpochBatch,
    cfg: Config,
    methods: list[str],
    on_method: Callable[[MethodResult], None] | None = None,
    obstacles: list[EpochObstacles | None] | None = None,
    progress: bool = False,
) -> dict[str, MethodResult]:
    """Run the methods on a prepared batch (no I/O). Gated methods (`-ne`) need the
    per-epoch `obstacles`; their ungated reference gives the satellites' az/el."""
    opts = {m: epoch_options(m, cfg) for m in METHODS}
    n_excl = np.sum(batch.reason == "user_excluded", axis=1).astype(np.int64)
    out: dict[str, MethodResult] = {}
    refs: dict[str, EpochSolutions] = {}
    gates: dict[str, GateResult] = {}

    def ref_of(name: str) -> EpochSolutions:
        if name not in refs:
            refs[name] = (
                out[name].sol
                if name in out
                else solve_epochs(batch, cfg.gnss, cfg.solver, opts[name])
            )
        return refs[name]

    def gate_of(m: str, ref_name: str) -> GateResult:
        from fgnss.gating.gate import apply_policy, label_epochs

        if obstacles is None:
            raise ConfigError(
                f"method '{m}' needs obstacles: a LiDAR drive (--bag or --pcd-dir) or --obstacles"
            )
        if ref_name not in gates:
            ref = ref_of(ref_name)
            label, reason = label_epochs(batch, ref, obstacles, cfg)
            gates[ref_name] = apply_policy(batch, label, reason, ref, cfg)
        return gates[ref_name]

    order = [m for m in methods if not METHODS[m].gated] + [m for m in methods if METHODS[m].gated]
    for m in order:
        t0 = time.perf_counter()
        spec = METHODS[m]
        if spec.family == "graph":
            mode, gated = str(spec.graph_mode), spec.gated
            gate = gate_of(m, REFERENCE) if gated else None
            yaw = None
            if obstacles is not None and cfg.graph.heading_factor:
                yaw = np.array([np.nan if o is None else o.yaw_rad for o in obstacles])
            no_scan = None
            if gated and obstacles is not None:
                no_scan = np.array([o is None or not o.available for o in obstacles])
            sol, run = solve_graph(
                batch, cfg, opts[REFERENCE], ref_of(REFERENCE), mode, gate, yaw, no_scan,
                progress, m,
            )  # fmt: skip
            n_ex = n_excl if gate is None else n_excl + gate.exclude.sum(axis=1)
            res = MethodResult(m, sol, n_ex, time.perf_counter() - t0, gate, run)
        elif spec.gated:
            gate = gate_of(m, spec.reference or REFERENCE)
            sol = solve_gated(batch, cfg, opts[m], gate)
            res = MethodResult(
                m, sol, n_excl + gate.exclude.sum(axis=1), time.perf_counter() - t0, gate
            )
        else:
            sol = solve_epochs(batch, cfg.gnss, cfg.solver, opts[m])
            res = MethodResult(m, sol, n_excl, time.perf_counter() - t0)
        if res.sol.fde_excluded is not None:
            res.n_excluded = res.n_excluded + res.sol.fde_excluded.sum(axis=1)
        out[m] = res
        if on_method is not None:
            on_method(res)
    return {m: out[m] for m in methods}


def solve_graph(
    batch: EpochBatch,
    cfg: Config,
    opts: EpochSolverOptions,
    ref: EpochSolutions,
    mode: str,
    gate: GateResult | None = None,
    yaw_rad: npt.NDArray[np.float64] | None = None,
    no_scan: npt.NDArray[np.bool_] | None = None,
    progress: bool = False,
    name: str = "",
) -> tuple[EpochSolutions, GraphRun | None]:
    """One graph mode (`epoch`, `batch`, `isam2`, `fixed-lag`) on the batch, gated or not.
    Fixes at epochs the gate could not see (`no_scan`) or without a yaw get the statuses
    `ok_no_scan` / `ok_no_yaw`: their pseudoranges went in ungated / without heading."""
    from fgnss.graph.engine import (
        check_yaw_convention,
        drive_inputs,
        solve_batch_graph,
        solve_online,
        to_solutions,
    )
    from fgnss.graph.epoch import solve_epoch_graphs

    exclude = None if gate is None else gate.exclude
    var_scale = None if gate is None else gate.var_scale
    if mode == "epoch":
        return solve_epoch_graphs(batch, cfg, opts, ref, exclude, var_scale), None
    gated = None if gate is None or cfg.gating.policy != "robust" else gate.gated
    inputs = drive_inputs(batch, cfg, opts, ref, exclude, var_scale, gated, yaw_rad)
    n_clk = len(batch.clock_systems)

    name = name or mode

    def run_mode(inp: DriveInputs) -> GraphRun:
        if mode in ("batch", "gnc"):
            return solve_batch_graph(inp, cfg, n_clk, mode == "gnc", progress, name)
        return solve_online(inp, cfg, n_clk, mode, progress, name)

    run = run_mode(inputs)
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
            run = run_mode(drive_inputs(batch, cfg, opts, ref, exclude, var_scale, gated, None))
            run.status = np.where(run.status == "ok", "ok_yaw_rejected", run.status)
        elif np.any(np.isfinite(yaw_rad)):  # a drive with a yaw: flag its gaps
            no_yaw = (run.status == "ok") & ~np.isfinite(yaw_rad)
            run.status = np.where(no_yaw, "ok_no_yaw", run.status)
    if no_scan is not None:
        run.status = np.where(
            np.char.startswith(run.status, "ok") & no_scan, "ok_no_scan", run.status
        )
    n_jump = int(np.sum(run.status == "clock_jump"))
    if n_jump:
        log.warning(
            "%s: %d receiver clock jump(s) detected; the clock link was cut there", name, n_jump
        )
    return to_solutions(run, batch, cfg, opts, exclude, var_scale), run


HUBER_K = 1.345


def solve_gated(
    batch: EpochBatch, cfg: Config, opts: EpochSolverOptions, gate: GateResult
) -> EpochSolutions:
    """Drop / inflate per the gate; `robust` re-weights the gated observations with Huber's
    kernel (IRLS, 3 passes) instead of dropping them."""
    sol = solve_epochs(
        batch, cfg.gnss, cfg.solver, opts, exclude=gate.exclude, var_scale=gate.var_scale
    )
    if cfg.gating.policy != "robust":
        return sol
    scale = gate.var_scale.copy()
    for _ in range(3):
        z = np.abs(np.nan_to_num(sol.residual_m)) / np.sqrt(sol.var_m2)
        w = np.where(gate.gated & (z > HUBER_K), HUBER_K / np.maximum(z, 1e-9), 1.0)
        scale = np.where(gate.gated, 1.0 / w, scale)
        sol = solve_epochs(batch, cfg.gnss, cfg.solver, opts, exclude=gate.exclude, var_scale=scale)
    return sol


def run_solve(
    obs_path: str | Path,
    nav_paths: list[str | Path],
    cfg: Config,
    methods: list[str],
    out_dir: str | Path,
    truth: Truth | None = None,
    rtklib_pos: str | Path | None = None,
    drive: DriveSource | None = None,
    pairing_tolerance_s: float = 0.05,
    obstacles_path: str | Path | None = None,
    report_title: str | None = None,
    paper_mae_m: dict[str, float] | None = None,
    force: bool = False,
    progress: bool = False,
) -> SolveResult:
    """Read the inputs, solve every method, write all outputs to `out_dir`."""
    check_methods(methods, cfg, drive is not None or obstacles_path is not None)
    if drive is not None:
        drive.validate()
    out = Path(out_dir)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    obs, nav, ubx = read_inputs(Path(obs_path), [Path(p) for p in nav_paths])
    timings["read_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    batch = prepare_epochs(obs, nav, cfg.gnss)
    timings["model_s"] = time.perf_counter() - t0
    obstacles: list[EpochObstacles | None] | None = None
    if obstacles_path is not None:
        obstacles = read_obstacles_file(Path(obstacles_path), batch.n_epochs)
    rtk_subset = None if rtklib_pos is None else rtklib_epochs(Path(rtklib_pos), batch.t_ns)
    with prepare_out_dir(out, force):  # only once every input has been read
        for w in batch.warnings:
            log.warning(w)
        write_text(out / "config.yaml", dump_config(cfg))
        write_json(out / "run.json", run_record(batch, nav, [obs_path, *nav_paths]))
        if ubx is not None:
            write_receiver_outputs(out, ubx)
        inputs = [str(obs_path)] + [str(p) for p in nav_paths]
        truth_llh = truth_at_epochs(truth, batch, cfg)
        origin = export_origin(batch, truth_llh)
        write_truth_tum(out, batch, truth_llh, origin, cfg)

        from tqdm import tqdm

        drive_name = Path(obs_path).name
        bar = tqdm(
            total=len(methods), desc=f"{drive_name}: methods", unit="method", disable=not progress
        )

        def on_method(r: MethodResult) -> None:
            nonlocal origin
            bar.set_postfix_str(r.name)
            bar.update()
            fixed = fixes(r.sol)
            if origin is None and np.any(fixed):
                origin = ecef_to_geodetic(r.sol.x_ecef_m[fixed][0])
            write_method(out, batch, r, inputs, list(cfg.output.exports), origin,
                         pos_header(cfg, r.name), cfg.output.tum_time)  # fmt: skip

        if drive is not None:
            timings["frames_with_scan"], obstacles = write_frames_and_detections(
                out, batch, drive, cfg, pairing_tolerance_s, progress
            )
        try:
            results = solve_batch(batch, cfg, methods, on_method, obstacles, progress)
        finally:
            bar.close()
        if obstacles is not None:
            plot_gated_skyplots(out, batch, results, obstacles)
        for m, r in results.items():
            timings[f"{m}_s"] = r.seconds
        write_satellites_csv(out / "satellites.csv", batch, results)
        consistency = online_consistency(results)
        if consistency:
            write_json(out / "online_consistency.json", consistency)
        res = SolveResult(batch, results, timings_s=timings)
        if truth is not None:
            res.metrics, res.metrics_rtklib_subset = write_metrics(
                out, batch, results, truth, cfg, rtk_subset
            )
        solved = any(np.any(fixes(r.sol)) for r in results.values())
        # (a run that solved nothing is the caller's to report: it knows why)
        scored = (
            not solved or truth is None or any(m.get("n_solved", 0) for m in res.metrics.values())
        )
        if cfg.output.report:
            report(out, res, truth_llh, obstacles, inputs, consistency, report_title,
                   paper_mae_m, origin)  # fmt: skip
    if not scored:
        src = truth.source if truth else ""
        raise FgnssError(
            f"nothing was scored: no fix at an epoch with truth ({src}); results in {out}"
        )
    return res
