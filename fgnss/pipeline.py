"""The solve pipeline: read -> measurement model -> per-method solvers -> results.

Stages (`fgnss.gnss.*`) do no I/O; this module wires them from the configuration and writes
each method's files as soon as that method is done, so an interrupted run keeps what it
finished.
"""

from __future__ import annotations

import logging
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from fgnss import __version__
from fgnss.config import Config, dump_config
from fgnss.errors import ConfigError, FgnssError, InputError, OutputError
from fgnss.eval.metrics import compute_metrics, enu_errors
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.epoch_solvers import EpochSolutions, EpochSolverOptions, solve_epochs
from fgnss.gnss.files import DESCRIPTION, require_text, sniff
from fgnss.gnss.frames import ecef_to_geodetic
from fgnss.gnss.observables import EpochBatch, prepare_epochs
from fgnss.gnss.rinex import ObsData, read_nav, read_navs, read_obs
from fgnss.io.results import (
    PosHeader,
    atomic_write,
    note_written,
    prepare_out_dir,
    write_json,
    write_pos,
    write_solution_csv,
    write_text,
)
from fgnss.io.truth import Truth
from fgnss.io.ubx import UbxLog, is_ubx, read_ubx
from fgnss.methods import METHODS, REFERENCE, check_methods, epoch_options, is_fix

if TYPE_CHECKING:  # imported where used: gtsam, rosbags and scipy.ndimage cost 0.3 s a run
    from fgnss.drive import DriveSource
    from fgnss.gating.gate import EpochObstacles, GateResult
    from fgnss.graph.engine import DriveInputs, GraphRun

log = logging.getLogger(__name__)


@dataclass
class MethodResult:
    name: str
    sol: EpochSolutions
    n_excluded: npt.NDArray[np.int64]
    seconds: float
    gate: GateResult | None = None
    graph: GraphRun | None = None  # graph modes: velocities, latencies, smoothed states


@dataclass
class SolveResult:
    batch: EpochBatch
    methods: dict[str, MethodResult]
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    metrics_rtklib_subset: dict[str, dict[str, Any]] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)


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


def evaluate_methods(
    batch: EpochBatch,
    results: dict[str, MethodResult],
    truth: Truth,
    max_gap_s: float,
    subset: npt.NDArray[np.bool_] | None = None,
) -> dict[str, dict[str, Any]]:
    """Metrics per method over the epochs with truth (optionally only `subset` epochs)."""
    t = truth.resolve_week(batch.t_ns)
    ref = t.at(batch.t_ns, max_gap_s)
    has_truth = np.all(np.isfinite(ref[:, :2]), axis=1)
    if subset is not None:
        has_truth &= subset
    out = {}
    for m, r in results.items():
        solved = is_fix(r.sol.status) & np.isfinite(r.sol.x_ecef_m[:, 0])
        err = np.full((batch.n_epochs, 3), np.nan)
        rows = has_truth & solved
        if np.any(rows):
            err[rows] = enu_errors(r.sol.x_ecef_m[rows], ref[rows])
        out[m] = compute_metrics(
            err[has_truth], has_truth[has_truth], solved[has_truth], r.n_excluded[has_truth]
        )
    return out


def write_satellites_csv(path: Path, batch: EpochBatch, results: dict[str, MethodResult]) -> None:
    """Per epoch and satellite: geometry, C/N0, residuals, label, reason, use per method."""
    names = list(results)
    ref = results["wls-ef"] if "wls-ef" in results else results[names[0]]
    e_idx, s_idx = np.nonzero(batch.obs_row >= 0)
    head = [
        "gps_week",
        "tow_s",
        "sys",
        "prn",
        "az_deg",
        "el_deg",
        "cn0_dbhz",
        "code",
        "pr_m",
        "residual_m",
        "label",
        "reason",
    ]
    head += [f"used_{m}" for m in names] + [f"residual_{m}_m" for m in names]
    with atomic_write(path) as f:
        f.write(",".join(head) + "\n")
        az, el = ref.sol.az_deg, ref.sol.el_deg
        gate = next((r.gate for r in results.values() if r.gate is not None), None)
        fde_any = np.zeros(batch.valid.shape, dtype=bool)
        for r in results.values():
            if r.sol.fde_excluded is not None:
                fde_any |= r.sol.fde_excluded
        for e, s in zip(e_idx.tolist(), s_idx.tolist(), strict=True):
            reason = batch.reason[e, s] or ("fde" if fde_any[e, s] else "ok")
            label = "unknown"
            if gate is not None and gate.label[e, s] != "unknown":
                label = str(gate.label[e, s])
                if gate.reason[e, s]:
                    reason = (
                        str(gate.reason[e, s])
                        if reason == "ok"
                        else f"{reason};{gate.reason[e, s]}"
                    )
            cols = [
                str(int(batch.week[e])),
                f"{batch.tow_s[e]:.3f}",
                str(batch.sys[e, s]),
                str(int(batch.prn[e, s])),
                _fmt(az[e, s], ".2f"),
                _fmt(el[e, s], ".2f"),
                _fmt(batch.cn0_dbhz[e, s], ".1f"),
                str(batch.code[e, s]),
                _fmt(batch.pr_m[e, s], ".3f"),
                _fmt(ref.sol.residual_m[e, s], ".3f"),
                label,
                reason,
            ]
            cols += ["1" if results[m].sol.used[e, s] else "0" for m in names]
            cols += [_fmt(results[m].sol.residual_m[e, s], ".3f") for m in names]
            f.write(",".join(cols) + "\n")


def _fmt(v: float, spec: str) -> str:
    return "nan" if not np.isfinite(v) else format(float(v), spec)


def write_method(
    out_dir: Path,
    batch: EpochBatch,
    r: MethodResult,
    inputs: list[str],
    exports: list[str] | None = None,
    origin_llh: npt.NDArray[np.float64] | None = None,
    pos_header: PosHeader | None = None,
    tum_time: str = "gpst",
) -> None:
    """<method>.csv and .pos, and the configured exports (KML, GeoJSON, TUM about
    `origin_llh`)."""
    from fgnss.io.exports import KML_COLOURS, write_geojson, write_kml, write_tum

    s = r.sol
    name = r.name
    write_solution_csv(
        out_dir / f"{name}.csv",
        batch.week,
        batch.tow_s,
        s.x_ecef_m,
        s.n_sats,
        r.n_excluded,
        s.dop[:, 2],
        s.status,
    )
    write_pos(
        out_dir / f"{name}.pos",
        batch.week,
        batch.tow_s,
        s.x_ecef_m,
        s.cov_ecef_m2,
        s.n_sats,
        name,
        inputs,
        s.status,
        pos_header,
    )
    exports = exports or []
    if "kml" in exports:
        colour = KML_COLOURS[zlib.crc32(name.encode()) % len(KML_COLOURS)]
        write_kml(out_dir / f"{name}.kml", name, batch.week, batch.tow_s, s.x_ecef_m, colour)
    if "geojson" in exports:
        write_geojson(
            out_dir / f"{name}.geojson",
            name,
            batch.week,
            batch.tow_s,
            s.x_ecef_m,
            s.status,
            s.n_sats,
        )
    if "tum" in exports and origin_llh is not None:
        g = r.graph
        write_tum(
            out_dir / f"{name}.tum",
            batch.week,
            batch.tow_s,
            s.x_ecef_m,
            origin_llh,
            None if g is None else g.quat_nav_body,
            None if g is None else g.ecef_r_nav,
            tum_time,
        )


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
        truth_llh = None
        if truth is not None:
            truth_llh = truth.resolve_week(batch.t_ns).at(batch.t_ns, cfg.output.truth_max_gap_s)
            if not np.any(np.isfinite(truth_llh[:, 0])):
                log.warning(
                    "the truth (%s) covers none of the %d epochs (%s): nothing will be scored",
                    truth.source,
                    batch.n_epochs,
                    _span_text(batch.t_ns),
                )
        origin = _export_origin(batch, truth_llh)
        if truth_llh is not None and origin is not None and "tum" in cfg.output.exports:
            from fgnss.gnss.frames import geodetic_to_ecef
            from fgnss.io.exports import write_tum

            t = truth_llh.copy()
            t[~np.isfinite(t[:, 2]), 2] = origin[2]
            t[~np.isfinite(t[:, 0])] = np.nan
            write_tum(
                out / "truth.tum",
                batch.week,
                batch.tow_s,
                geodetic_to_ecef(t),
                origin,
                time_scale=cfg.output.tum_time,
            )

        from tqdm import tqdm

        drive_name = Path(obs_path).name
        bar = tqdm(
            total=len(methods), desc=f"{drive_name}: methods", unit="method", disable=not progress
        )

        def on_method(r: MethodResult) -> None:
            nonlocal origin
            bar.set_postfix_str(r.name)
            bar.update()
            fixed = is_fix(r.sol.status) & np.isfinite(r.sol.x_ecef_m[:, 0])
            if origin is None and np.any(fixed):
                origin = ecef_to_geodetic(r.sol.x_ecef_m[fixed][0])
            write_method(
                out, batch, r, inputs, list(cfg.output.exports), origin, pos_header(cfg, r.name)
            )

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
            res.metrics = evaluate_methods(batch, results, truth, cfg.output.truth_max_gap_s)
            doc: dict[str, Any] = {
                "fgnss_version": __version__,
                "truth": truth.source,
                "methods": res.metrics,
            }
            if rtk_subset is not None:
                res.metrics_rtklib_subset = evaluate_methods(
                    batch, results, truth, cfg.output.truth_max_gap_s, rtk_subset
                )
                doc["methods_on_rtklib_epochs"] = res.metrics_rtklib_subset
            write_json(out / "metrics.json", doc)
        solved = any(np.any(is_fix(r.sol.status) & np.isfinite(r.sol.x_ecef_m[:, 0]))
                     for r in results.values())  # fmt: skip
        # (a run that solved nothing is the caller's to report: it knows why)
        scored = (
            not solved or truth is None or any(m.get("n_solved", 0) for m in res.metrics.values())
        )
        if cfg.output.report:
            try:
                write_run_report(
                    out,
                    res,
                    truth_llh,
                    obstacles,
                    inputs,
                    consistency,
                    report_title,
                    paper_mae_m,
                    origin,
                )
            except OutputError:  # a write that failed (disk full, limits) is fatal
                raise
            except Exception as err:  # the results are written; a figure must not lose them
                log.warning("report not written: %s: %s", type(err).__name__, err)
    if not scored:
        src = truth.source if truth else ""
        raise FgnssError(
            f"nothing was scored: no fix at an epoch with truth ({src}); results in {out}"
        )
    return res


def _span_text(t_ns: npt.NDArray[np.int64]) -> str:
    from fgnss.gnss.time import week_tow

    w, tow = week_tow(np.array([t_ns.min(), t_ns.max()]))
    return f"GPS week {int(w[0])} TOW {tow[0]:.0f} to week {int(w[1])} TOW {tow[1]:.0f}"


def pos_header(cfg: Config, method: str) -> PosHeader:
    """The RTKLIB .pos header of a method: its elevation mask and the model's options."""
    mask = None if method == "ls" else cfg.gnss.elevation_mask_deg
    return PosHeader(
        elevation_mask_deg=mask,
        iono="Broadcast" if cfg.gnss.iono == "klobuchar" else "OFF",
        tropo="Saastamoinen" if cfg.gnss.tropo == "saastamoinen" else "OFF",
        systems=tuple(cfg.gnss.systems),
    )


def run_record(batch: EpochBatch, nav: NavData, inputs: list[str | Path]) -> dict[str, Any]:
    """run.json: the inputs, the ionosphere each system used and where its coefficients came
    from, the ephemerides per system, the epochs and the warnings of the measurement model."""
    eph = {str(s): int(np.sum(nav.kepler.sys == s)) for s in np.unique(nav.kepler.sys)}
    if len(nav.glonass):
        eph["R"] = len(nav.glonass)
    return {
        "fgnss_version": __version__,
        "inputs": [str(p) for p in inputs],
        "epochs": batch.n_epochs,
        "ionosphere": batch.iono_info,
        "ephemerides": eph,
        "warnings": list(batch.warnings),
    }


def iono_notes(batch: EpochBatch) -> list[str]:
    """One report line per ionosphere source."""
    by: dict[str, list[str]] = {}
    for s, v in batch.iono_info.items():
        by.setdefault(f"{v['model']} from {v['source']}", []).append(s)
    return [f"Ionosphere for {', '.join(v)}: {k}." for k, v in by.items()]


def _export_origin(
    batch: EpochBatch, truth_llh: npt.NDArray[np.float64] | None
) -> npt.NDArray[np.float64] | None:
    """The ENU origin of the TUM exports: the first truth point, else the header's
    approximate position (None: the first fix, decided when it comes)."""
    if truth_llh is not None:
        have = np.flatnonzero(np.isfinite(truth_llh[:, 0]))
        if have.size:
            o = truth_llh[have[0]].copy()
            o[2] = 0.0 if not np.isfinite(o[2]) else o[2]
            return o
    a = batch.approx_xyz_m
    if a is not None and np.all(np.isfinite(a)) and np.linalg.norm(a) > 6e6:
        return ecef_to_geodetic(np.asarray(a, dtype=float))
    return None


def write_run_report(
    out: Path,
    res: SolveResult,
    truth_llh: npt.NDArray[np.float64] | None,
    obstacles: list[EpochObstacles | None] | None,
    inputs: list[str],
    online: dict[str, Any],
    title: str | None = None,
    paper_mae_m: dict[str, float] | None = None,
    origin_llh: npt.NDArray[np.float64] | None = None,
) -> list[Path]:
    """report.md, report.html and plots/ for a solved drive (maps about `origin_llh`)."""
    from fgnss.eval.report import ReportInputs, write_report

    b = res.batch
    n_veh = None
    if obstacles is not None:
        n_veh = np.array([0 if o is None else len(o.boxes) for o in obstacles], dtype=np.int64)
    ms = res.methods
    r = ReportInputs(
        title=title or Path(inputs[0]).name,
        t_s=(b.t_ns - b.t_ns[0]) * 1e-9,
        x_ecef_m={
            m: np.where(is_fix(v.sol.status)[:, None], v.sol.x_ecef_m, np.nan)
            for m, v in ms.items()
        },
        status={m: v.sol.status for m, v in ms.items()},
        n_sats={m: v.sol.n_sats for m, v in ms.items()},
        n_excluded={m: v.n_excluded for m, v in ms.items()},
        dop={m: v.sol.dop for m, v in ms.items()},
        seconds={m: v.seconds for m, v in ms.items()},
        metrics=res.metrics,
        truth_llh=truth_llh,
        n_vehicles=n_veh,
        inputs=inputs,
        online=online,
        paper_mae_m=paper_mae_m or {},
        origin_llh=origin_llh,
        notes=iono_notes(b),
    )
    return write_report(out, r)


def _dist_stats(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> dict[str, float]:
    d = np.linalg.norm(a[:, :3] - b[:, :3], axis=1)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"n": 0}
    return {
        "n": int(d.size),
        "median_m": float(np.median(d)),
        "p95_m": float(np.percentile(d, 95)),
        "max_m": float(d.max()),
    }


def online_consistency(results: dict[str, MethodResult]) -> dict[str, Any]:
    """Batch-vs-online check: per online method, its causal fixes against its own smoothed
    end state and against the batch method on the same factors (`fgo` / `fgo-ne`), plus
    the per-epoch update latency."""
    out: dict[str, Any] = {}
    for m, r in results.items():
        if r.graph is None or not np.any(np.isfinite(r.graph.latency_s)):
            continue
        lat = r.graph.latency_s[np.isfinite(r.graph.latency_s)] * 1e3
        doc: dict[str, Any] = {
            "latency_ms": {
                "median": float(np.median(lat)),
                "p99": float(np.percentile(lat, 99)),
                "max": float(lat.max()),
            },
        }
        batch_name = "fgo-ne" if m.endswith("-ne") else "fgo"
        if r.graph.smoothed_x_m is not None:
            doc["causal_vs_smoothed"] = _dist_stats(r.graph.x_m, r.graph.smoothed_x_m)
        b = results.get(batch_name)
        if b is not None and b.graph is not None:
            doc[f"causal_vs_{batch_name}"] = _dist_stats(r.graph.x_m, b.graph.x_m)
            if r.graph.smoothed_x_m is not None:
                doc[f"smoothed_vs_{batch_name}"] = _dist_stats(r.graph.smoothed_x_m, b.graph.x_m)
        out[m] = doc
    return out


def read_inputs(obs_path: Path, nav_paths: list[Path]) -> tuple[ObsData, NavData, UbxLog | None]:
    """Observations from RINEX or a u-blox log (by content), ephemerides from the nav files
    and/or the log's RXM-SFRBX."""
    kind = sniff(obs_path)
    if kind in ("missing", "folder", "empty", "zeros", "nmea", "rinex_nav", "binary"):
        what = "observation file not found" if kind == "missing" else DESCRIPTION[kind]
        hint = "" if kind == "missing" else "; --obs takes RINEX observations or a u-blox log"
        raise InputError(obs_path, what + hint)
    for p in nav_paths:
        k = sniff(p)
        if k in ("missing", "folder", "empty", "zeros", "nmea", "rinex_obs", "ubx", "binary"):
            what = "navigation file not found" if k == "missing" else DESCRIPTION[k]
            raise InputError(p, what + ("" if k == "missing" else "; --nav takes RINEX nav files"))
    if kind == "ubx" and is_ubx(obs_path):
        ubx = read_ubx(obs_path)
        if ubx.obs is None:
            raise InputError(
                obs_path, f"u-blox log holds no RXM-RAWX observations ({ubx.stats.by_type})"
            )
        parts = [ubx.nav] + [read_nav(p) for p in nav_paths]
        nav = NavData.merge(parts)
        if len(nav.kepler) == 0 and len(nav.glonass) == 0:
            raise InputError(
                obs_path, "no ephemeris: the log has no decodable RXM-SFRBX and no --nav was given"
            )
        return ubx.obs, nav, ubx
    if not nav_paths:
        raise FgnssError(f"{obs_path}: no navigation file given (--nav)")
    return read_obs(obs_path), read_navs(list(nav_paths)), None


def write_receiver_outputs(out: Path, ubx: UbxLog) -> None:
    """receiver.csv (the receiver's own NAV-PVT fixes) and receiver.json (MON-VER, log stats)."""
    if ubx.pvt:
        keys = list(ubx.pvt[0])
        with atomic_write(out / "receiver.csv") as f:
            f.write(",".join(keys) + "\n")
            for row in ubx.pvt:
                f.write(",".join(str(row.get(k, "")) for k in keys) + "\n")
    write_json(
        out / "receiver.json",
        {"receiver": ubx.receiver, "ubx": ubx.stats.as_dict(), "clock_resets": ubx.clock_resets},
    )


DETECTION_COLUMNS = (
    "gps_week",
    "tow_s",
    "x_m",
    "y_m",
    "z_m",
    "yaw_deg",
    "length_m",
    "width_m",
    "height_m",
    "class",
    "score",
    "track_id",
)


def write_frames_and_detections(
    out: Path,
    batch: EpochBatch,
    drive: DriveSource,
    cfg: Config,
    tolerance_s: float,
    progress: bool = False,
) -> tuple[float, list[EpochObstacles | None]]:
    """One pass over the drive: frames.csv (pairing) and detections.csv (tall vehicles per
    paired scan, tracked); a top-down plot of the scan with the most vehicles. Written as it
    goes; returns the fraction of epochs with a scan and the per-epoch obstacles (ENU boxes at
    the antenna, and the panorama image when `gating.detector: panorama`)."""
    from tqdm import tqdm

    from fgnss.drive import PairingStats, iter_frames
    from fgnss.gating.frames import FrameObstacles
    from fgnss.lidar.plots import plot_scan

    per_epoch: list[EpochObstacles | None] = [None] * batch.n_epochs
    stats = PairingStats()
    stage = FrameObstacles(cfg)
    best: tuple[int, Any, Any, str] | None = None
    with atomic_write(out / "frames.csv") as ff, atomic_write(out / "detections.csv") as fd:
        ff.write("gps_week,tow_s,scan_dt_ms,roll_deg,pitch_deg,yaw_deg,n_vehicles,status\n")
        fd.write(",".join(DETECTION_COLUMNS) + "\n")
        frames = iter_frames(batch.t_ns, drive.scans(), drive.attitude(), tolerance_s, stats)
        for fr in tqdm(
            frames,
            total=batch.n_epochs,
            desc=f"{drive.name}: LiDAR scans",
            unit="epoch",
            disable=not progress,
        ):
            week, tow = int(batch.week[fr.epoch]), float(batch.tow_s[fr.epoch])
            res = stage.step(fr)
            per_epoch[fr.epoch] = res.obstacles
            n_veh = len(res.tracked)
            for o in res.tracked:
                fd.write(
                    f"{week},{tow:.3f},{o.center_m[0]:.3f},{o.center_m[1]:.3f},{o.center_m[2]:.3f},"
                    f"{np.degrees(o.yaw_rad):.2f},{o.length_m:.3f},{o.width_m:.3f},{o.height_m:.3f},"
                    f"{o.cls}{'*' if o.predicted else ''},{o.score:.3f},{o.track_id}\n"
                )
            if fr.scan is not None and (best is None or n_veh > best[0]):
                best = (n_veh, fr.scan, res.detection, f"{week} {tow:.1f}")
            dt = "nan" if fr.scan_t_ns is None else f"{(fr.scan_t_ns - fr.t_ns) / 1e6:.3f}"
            ff.write(
                f"{week},{tow:.3f},{dt},{np.degrees(fr.roll_rad):.3f},{np.degrees(fr.pitch_rad):.3f},"
                f"{np.degrees(fr.yaw_rad):.3f},{n_veh},{res.status}\n"
            )
    if stats.bad_scans:
        log.warning(
            "%d LiDAR scan(s) could not be decoded (status bad_scan; first: %s)",
            stats.bad_scans,
            stats.first_bad,
        )
    if best is not None:
        (out / "plots").mkdir(exist_ok=True)
        note_written(out / "plots" / "scan_topdown.png")
        plot_scan(
            best[1],
            best[2],
            out / "plots" / "scan_topdown.png",
            f"scan at GPS {best[3]}: {best[0]} vehicles",
        )
    return stats.with_scan / max(stats.epochs, 1), per_epoch


def spread_epochs(count: npt.NDArray[np.int64], n: int) -> npt.NDArray[np.intp]:
    """`n` epochs with gated satellites spread over the drive: the most gated epoch of each
    of `n` equal parts of the epochs that have any (not n neighbours of one stop)."""
    idx = np.flatnonzero(count > 0)
    if idx.size == 0:
        return idx
    parts = np.array_split(idx, min(n, idx.size))
    return np.array([p[np.argmax(count[p])] for p in parts if p.size], dtype=np.intp)


def plot_gated_skyplots(
    out: Path,
    batch: EpochBatch,
    results: dict[str, MethodResult],
    obstacles: list[EpochObstacles | None],
    n: int = 3,
) -> None:
    """plots/skyplot_<tow>.png at `n` gated epochs spread over the drive."""
    from fgnss.gating.plots import plot_skyplot

    gated = next((r for r in results.values() if r.gate is not None), None)
    if gated is None or gated.gate is None:
        return
    count = (gated.gate.exclude | gated.gate.gated).sum(axis=1)
    (out / "plots").mkdir(exist_ok=True)
    for e in spread_epochs(count, n).tolist():
        ob = obstacles[e]
        if count[e] == 0 or ob is None:
            continue
        m = batch.valid[e]
        names = [f"{s}{int(p):02d}" for s, p in zip(batch.sys[e][m], batch.prn[e][m], strict=True)]
        tow = float(batch.tow_s[e])
        note_written(out / "plots" / f"skyplot_{tow:.0f}.png")
        plot_skyplot(
            out / "plots" / f"skyplot_{tow:.0f}.png",
            f"GPS week {int(batch.week[e])} TOW {tow:.1f}: "
            f"{int(gated.gate.gated[e].sum())} gated ({gated.name})",
            names,
            gated.sol.az_deg[e][m],
            gated.sol.el_deg[e][m],
            gated.gate.gated[e][m],
            ob.boxes,
        )


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


OBSTACLE_COLUMNS = ("e_m", "n_m", "u_m", "length_m", "width_m", "height_m", "yaw_deg")


def read_obstacles_file(path: Path, n_epochs: int) -> list[EpochObstacles | None]:
    """Static boxes for every epoch: CSV `e_m,n_m,u_m,length_m,width_m,height_m,yaw_deg` (base
    centre in ENU relative to the antenna, yaw of the long axis counter-clockwise from east)."""
    from fgnss.gating.criteria import BoxENU
    from fgnss.gating.gate import EpochObstacles

    require_text(path, "an obstacles CSV")
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as err:
        raise InputError(path, f"cannot read obstacles: {err.strerror}") from err
    rows = [(i, ln) for i, ln in enumerate(lines, start=1) if ln.strip() and not ln.startswith("#")]
    if rows and not any(_is_number(c) for c in rows[0][1].split(",")):
        rows = rows[1:]  # a header row: no field is a number (later rows must be all numbers)
    boxes = []
    for i, ln in rows:
        try:
            vals = [float(x) for x in ln.split(",")]
        except ValueError as err:
            raise InputError(
                path, f"expected numbers {','.join(OBSTACLE_COLUMNS)}: {ln[:80]!r}", i
            ) from err
        if len(vals) != len(OBSTACLE_COLUMNS) or not all(np.isfinite(vals)):
            raise InputError(
                path, f"expected 7 finite numbers {','.join(OBSTACLE_COLUMNS)}: {ln[:80]!r}", i
            )
        e, n, u, ln_m, w, h, yaw = vals
        if ln_m <= 0 or w <= 0 or h <= 0:
            raise InputError(path, f"length, width and height must be > 0: {ln[:80]!r}", i)
        yr = np.radians(yaw)
        perp = np.array([-np.sin(yr), np.cos(yr)])
        side = 1.0 if float(np.dot([e, n], perp)) >= 0 else -1.0  # the antenna is on the other side
        near = np.array([e, n]) - side * w / 2 * perp
        ax = np.array([np.cos(yr), np.sin(yr)]) * ln_m / 2
        edge = np.array([[*(near - ax), u + h], [*(near + ax), u + h]])
        boxes.append(BoxENU(np.array([e, n, u + h / 2]), float(yr), ln_m, w, u, u + h, edge))
    if not boxes:
        raise InputError(path, "no obstacle rows")
    ob = EpochObstacles(boxes)
    return [ob] * n_epochs


def rtklib_epochs(pos_path: Path, t_ns: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """Epochs (by receiver time, nearest within 0.5 s) that an RTKLIB .pos file holds."""
    from fgnss.io.rtklib import read_rtklib_pos

    ref = read_rtklib_pos(pos_path)
    j = np.clip(np.searchsorted(t_ns, ref.t_ns), 1, len(t_ns) - 1)
    j = np.where(np.abs(t_ns[j - 1] - ref.t_ns) < np.abs(t_ns[j] - ref.t_ns), j - 1, j)
    close = np.abs(t_ns[j] - ref.t_ns) < 500_000_000
    mask = np.zeros(len(t_ns), dtype=bool)
    mask[j[close]] = True
    return mask
