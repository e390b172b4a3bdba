"""The solve pipeline: read -> measurement model -> per-method solvers -> results.

Stages (`fgnss.gnss.*`, `fgnss.gating`, `fgnss.graph`) do no I/O; this module wires them from
the configuration and the method registry (`fgnss.methods`): `solve_batch` runs methods on a
prepared drive, `run_solve` reads the inputs (`fgnss.inputs`), validates them, and writes each
method's files as soon as that method is done (`fgnss.outputs`), so an interrupted run keeps
what it finished.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fgnss.config import Config, dump_config
from fgnss.drive_outputs import (
    plot_gated_skyplots,
    write_frames_and_detections,
    write_local_map,
    write_odometry,
)
from fgnss.errors import ConfigError, FgnssError
from fgnss.gnss.epoch_solvers import EpochSolutions, solve_epochs
from fgnss.gnss.frames import ecef_to_geodetic
from fgnss.gnss.observables import EpochBatch
from fgnss.inputs import read_drive, read_obstacles_file, rtklib_epochs
from fgnss.io.figures import background_figures
from fgnss.io.results import prepare_out_dir, write_json, write_text
from fgnss.methods import (
    METHODS,
    REFERENCE,
    MethodResult,
    SolveResult,
    check_methods,
    epoch_options,
    fixes,
    solve_batch,
)
from fgnss.outputs import (
    export_origin,
    online_consistency,
    pos_header,
    report,
    run_record,
    truth_at_epochs,
    write_method,
    write_metrics,
    write_receiver_outputs,
    write_satellites_csv,
    write_tdcp,
    write_truth_tum,
)

if TYPE_CHECKING:  # imported where used: gtsam, rosbags and scipy.ndimage cost 0.3 s a run
    from fgnss.gating.gate import EpochObstacles
    from fgnss.graph.factors import RelativePose
    from fgnss.sources.drive import Drive

log = logging.getLogger(__name__)


def run_solve(
    drive: Drive,
    cfg: Config,
    methods: list[str],
    out_dir: str | Path,
    *,
    force: bool = False,
    progress: bool = False,
    report_title: str | None = None,
    paper_mae_m: dict[str, float] | None = None,
    inputs: Sequence[Path] = (),
) -> SolveResult:
    """Read the drive, solve every method, write all outputs to `out_dir` (each method's files
    when done, never over `inputs`: a config); figures in a process of their own."""
    lidar = drive.lidar is not None
    check_methods(methods, cfg, lidar or drive.obstacles is not None, lidar)
    drive.validate()
    with background_figures(cfg.output.report):
        return _run(
            drive,
            cfg,
            methods,
            Path(out_dir),
            force,
            progress,
            report_title,
            paper_mae_m,
            [*drive.inputs, *inputs],
        )


def _run(
    drive: Drive,
    cfg: Config,
    methods: list[str],
    out: Path,
    force: bool,
    progress: bool,
    title: str | None,
    paper_mae_m: dict[str, float] | None,
    inputs: list[Path],
) -> SolveResult:
    """read -> LiDAR -> solve -> map -> score -> write -> report, each method's files written
    when it is done."""
    batch, nav, ubx, timings = read_drive(drive.obs, drive.navs, cfg)
    obstacles: list[EpochObstacles | None] | None = None
    if drive.obstacles is not None:
        obstacles = read_obstacles_file(drive.obstacles, batch.n_epochs)
    rtk_subset = None if drive.rtklib_pos is None else rtklib_epochs(drive.rtklib_pos, batch.t_ns)
    with prepare_out_dir(out, force, inputs):  # only once every input has been read
        for w in batch.warnings:
            log.warning(w)
        write_text(out / "config.yaml", dump_config(cfg))
        write_json(out / "run.json", run_record(batch, nav, drive.paths))
        if ubx is not None:
            write_receiver_outputs(out, ubx)
        truth_llh = truth_at_epochs(drive.truth, batch, cfg)
        writer = _MethodWriter(out, batch, cfg, drive, len(methods), progress)
        writer.origin = export_origin(batch, truth_llh)
        write_truth_tum(out, batch, truth_llh, writer.origin, cfg)
        refs: dict[str, EpochSolutions] = {}
        odometry = None
        if drive.lidar is not None:
            obstacles, odometry = _lidar(out, batch, drive, cfg, refs, timings, progress)
        else:
            if cfg.graph.lidar_odometry:
                log.warning(
                    "graph.lidar_odometry: this drive has no LiDAR; solved without odometry"
                )
            if cfg.map.enabled:
                log.warning("map.enabled: this drive has no LiDAR; no map")
        with writer:
            results = solve_batch(batch, cfg, methods, writer, obstacles, progress, odometry, refs)
        if obstacles is not None:
            plot_gated_skyplots(out, batch, results, obstacles)
        if cfg.map.enabled and drive.lidar is not None:
            _map(out, batch, drive, cfg, results, writer.origin, obstacles, progress)
        timings.update({f"{m}_s": r.seconds for m, r in results.items()})
        write_satellites_csv(out / "satellites.csv", batch, results)
        consistency = online_consistency(results)
        if consistency:
            write_json(out / "online_consistency.json", consistency)
        res = SolveResult(batch, results, timings_s=timings, obstacles=obstacles)
        if drive.truth is not None:
            res.metrics, res.metrics_rtklib_subset = write_metrics(
                out, batch, results, drive.truth, cfg, rtk_subset
            )
        if cfg.output.report:
            report(
                out,
                res,
                truth_llh,
                obstacles,
                [str(p) for p in drive.paths],
                consistency,
                title,
                paper_mae_m,
                writer.origin,
            )
    _check_scored(res, drive, out)
    return res


def _lidar(
    out: Path,
    batch: EpochBatch,
    drive: Drive,
    cfg: Config,
    refs: dict[str, EpochSolutions],
    timings: dict[str, float],
    progress: bool,
) -> tuple[list[EpochObstacles | None], list[RelativePose | None] | None]:
    """The LiDAR stages over the drive, written as they go: the obstacles per epoch, and the
    odometry with `graph.lidar_odometry`. The ungated reference (kept in `refs`) seeds the
    map's and the odometry's scan registration."""
    assert drive.lidar is not None
    ref = refs[REFERENCE] = solve_epochs(batch, cfg.gnss, cfg.solver, epoch_options(REFERENCE, cfg))
    timings["frames_with_scan"], obstacles = write_frames_and_detections(
        out, batch, drive.lidar, cfg, drive.pairing_tolerance_s, progress, ref
    )
    odometry = None
    if cfg.graph.lidar_odometry:
        odometry = write_odometry(
            out, batch, drive.lidar, ref, cfg, drive.pairing_tolerance_s, progress
        )
    return obstacles, odometry


def _map(
    out: Path,
    batch: EpochBatch,
    drive: Drive,
    cfg: Config,
    results: dict[str, MethodResult],
    origin: Any,
    obstacles: list[EpochObstacles | None] | None,
    progress: bool,
) -> None:
    """The local map placed with `map.method`'s fixes (map_<tow>.ply, map.json)."""
    assert drive.lidar is not None
    if origin is None:
        log.warning("map.enabled: no fix to place the scans with; no map")
        return
    m = _map_method(results, cfg)
    summary = write_local_map(
        out,
        batch,
        drive.lidar,
        results[m].sol.x_ecef_m,
        cfg,
        origin,
        drive.pairing_tolerance_s,
        m,
        progress,
        obstacles,
    )
    write_json(out / "map.json", summary)


def _map_method(results: dict[str, MethodResult], cfg: Config) -> str:
    """Whose fixes place the map's scans: `map.method`, else the first graph method run."""
    if cfg.map.method:
        if cfg.map.method not in results:
            raise ConfigError(f"map.method {cfg.map.method!r} was not run: add it to --methods")
        return cfg.map.method
    graphs = [m for m in results if METHODS[m].family == "graph"]
    return graphs[0] if graphs else next(iter(results))


class _MethodWriter:
    """Writes each method's files as it finishes (solve_batch's `on_method`), with a progress
    bar over the methods; the export origin is the first fix when there is no truth."""

    def __init__(
        self, out: Path, batch: EpochBatch, cfg: Config, drive: Drive, n: int, progress: bool
    ) -> None:
        self.out, self.batch, self.cfg = out, batch, cfg
        self.origin: Any = None  # geodetic (lat, lon, h) of the exports' local frame
        self.tdcp_written: set[str] = set()
        self.inputs = [str(p) for p in drive.paths]
        self.bar: Any = None
        if progress:  # tqdm costs 60 ms to import
            from tqdm import tqdm

            self.bar = tqdm(total=n, desc=f"{drive.label}: methods", unit="method")

    def __call__(self, r: MethodResult) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(r.name)
            self.bar.update()
        fixed = fixes(r.sol)
        if self.origin is None and np.any(fixed):
            self.origin = ecef_to_geodetic(r.sol.x_ecef_m[fixed][0])
        cfg = self.cfg
        write_method(
            self.out,
            self.batch,
            r,
            self.inputs,
            list(cfg.output.exports),
            self.origin,
            pos_header(cfg, r.name),
            cfg.output.tum_time,
        )
        tdcp = None if r.graph is None else r.graph.tdcp
        # the ungated graph methods have the same pairs (one reference), the gated ones theirs
        # (the gate's weights hold for the phase too): each kind written once
        name = "tdcp.csv" if r.gate is None else "tdcp-ne.csv"
        if tdcp is not None and name not in self.tdcp_written and self.origin is not None:
            write_tdcp(self.out / name, self.batch, tdcp, self.origin)
            self.tdcp_written.add(name)

    def __enter__(self) -> _MethodWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()


def _check_scored(res: SolveResult, drive: Drive, out: Path) -> None:
    """A run with fixes and truth that scored no epoch is an error (the truth covers another
    time or place); a run that solved nothing is the caller's to report: it knows why."""
    solved = any(np.any(fixes(r.sol)) for r in res.methods.values())
    if not solved or drive.truth is None:
        return
    if not any(m.get("n_solved", 0) for m in res.metrics.values()):
        raise FgnssError(
            f"nothing was scored: no fix at an epoch with truth ({drive.truth.source}); "
            f"results in {out}"
        )
