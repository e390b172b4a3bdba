"""The method registry: every positioning method as one record (what it solves with, whether
it gates, what it starts from), the status vocabulary and which statuses are fixes. The
pipeline, the live engine, the CLI and the tools read these; nothing reaches into the
pipeline for them."""

from __future__ import annotations

import difflib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.errors import ConfigError
from fgnss.gating.detectors import check_detector
from fgnss.gnss.epoch_solvers import EpochSolutions, EpochSolverOptions, solve_epochs
from fgnss.status import FIX_STATUSES, Status, is_fix

if TYPE_CHECKING:
    from fgnss.gating.detectors import EpochObstacles
    from fgnss.gating.policy import GateResult
    from fgnss.gnss.observables import EpochBatch
    from fgnss.graph.factors import RelativePose
    from fgnss.graph.smoothers import GraphRun


@dataclass(frozen=True)
class Method:
    """One method. `family` "epoch" (numpy single-epoch solvers) or "graph" (GTSAM);
    `graph_mode` the smoother (`epoch`, `batch`, `gnc`, `isam2`, `fixed-lag`); `gated` whether
    the NLOS gate applies; `reference` the ungated method whose fixes give the az/el for the
    gate and the graph's starting points; `mask`/`weighted` the epoch solver's options."""

    name: str
    family: Literal["epoch", "graph"]
    gated: bool = False
    graph_mode: str | None = None
    reference: str | None = None
    mask: bool = True
    weighted: bool = True
    description: str = ""


REFERENCE = "wls-ef"  # the ungated WLS every gated and graph method starts from

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("ls", "epoch", mask=False, weighted=False, description="least squares, no mask"),
        Method("ls-ef", "epoch", weighted=False, description="LS with the elevation filter"),
        Method("wls-ef", "epoch", description="WLS (gnss.weighting) with the elevation filter"),
        Method("wls-ef-ne", "epoch", gated=True, reference=REFERENCE,
               description="WLS-EF with the NLOS gate (the paper's WLS-EF-NE)"),
        Method("fgo-epoch", "graph", graph_mode="epoch", reference=REFERENCE,
               description="the WLS as one GTSAM graph per epoch"),
        Method("fgo", "graph", graph_mode="batch", reference=REFERENCE,
               description="batch smoother over the drive"),
        Method("fgo-ne", "graph", gated=True, graph_mode="batch", reference=REFERENCE,
               description="batch smoother with the NLOS gate"),
        Method("fgo-gnc", "graph", graph_mode="gnc", reference=REFERENCE,
               description="batch smoother, graduated non-convexity instead of the gate"),
        Method("isam2", "graph", graph_mode="isam2", reference=REFERENCE,
               description="online iSAM2 (causal fixes)"),
        Method("isam2-ne", "graph", gated=True, graph_mode="isam2", reference=REFERENCE,
               description="online iSAM2 with the NLOS gate"),
        Method("fixed-lag", "graph", graph_mode="fixed-lag", reference=REFERENCE,
               description="online fixed-lag smoother: its window solved again each epoch"),
        Method("fixed-lag-ne", "graph", gated=True, graph_mode="fixed-lag", reference=REFERENCE,
               description="online fixed-lag smoother with the NLOS gate"),
    )
}  # fmt: skip


def epoch_options(method: str | Method, cfg: Config) -> EpochSolverOptions:
    """The epoch solver's options of a method (graph methods: their reference's)."""
    m = METHODS[method] if isinstance(method, str) else method
    if m.family == "graph":
        m = METHODS[m.reference or REFERENCE]
    mask = cfg.gnss.elevation_mask_deg if m.mask else None
    return EpochSolverOptions(mask, cfg.gnss.weighting if m.weighted else "unit")


def check_methods(
    methods: list[str],
    cfg: Config,
    have_obstacles: bool | None = None,
    have_lidar: bool | None = None,
) -> None:
    """Known method names, and a gated method only with a detector that gates and (when
    `have_obstacles` / `have_lidar` are known) something to gate with: the map detectors
    need the scans (`map` refuses without; `bus+map` warns and gates with the boxes); a
    warning when there are obstacles and no gated method to use them."""
    known = list(METHODS)
    for name in methods:
        if name not in METHODS:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise ConfigError(f"unknown method '{name}'; {hint}available: {', '.join(known)}")
    gated = [m for m in methods if METHODS[m].gated]
    warning = check_detector(cfg, gated, have_obstacles, have_lidar)
    if have_obstacles and not gated:  # a LiDAR or --obstacles given to gate nothing
        warning = (
            f"this drive has obstacles (a LiDAR or --obstacles) but none of the methods "
            f"({','.join(methods)}) is gated: they gate nothing; add the -ne methods, e.g. "
            "--methods wls-ef,wls-ef-ne,fgo-ne"
        )
    if warning:
        logging.getLogger(__name__).warning(warning)


def fixes(sol: EpochSolutions) -> npt.NDArray[np.bool_]:
    """Epochs of a solution with a GNSS fix that carries coordinates (`is_fix`, and not a
    `chi2_fail` dropped under compat)."""
    return np.asarray(is_fix(sol.status) & np.isfinite(sol.x_ecef_m[:, 0]))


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
    obstacles: list[Any] | None = None  # per epoch the gate's EpochObstacles (LiDAR drives)


class _BatchSolver:
    """The methods of one batch (no I/O), sharing what they have in common: the epoch
    references (`ref_of`) and one labelling per reference, a gate policy per family
    (`gate_of`). Each family solves in its own method, dispatched from `solve`."""

    def __init__(
        self,
        batch: EpochBatch,
        cfg: Config,
        obstacles: list[EpochObstacles | None] | None,
        progress: bool,
        odometry: list[RelativePose | None] | None,
        refs: dict[str, EpochSolutions] | None,
    ) -> None:
        self.batch, self.cfg, self.obstacles = batch, cfg, obstacles
        self.progress, self.odometry = progress, odometry
        self.opts = {m: epoch_options(m, cfg) for m in METHODS}
        self.n_excl = np.sum(batch.reason == "user_excluded", axis=1).astype(np.int64)
        self.refs = dict(refs or {})
        self.done: dict[str, MethodResult] = {}
        self.gates: dict[tuple[str, bool], GateResult] = {}
        self.labels: dict[str, Any] = {}

    def ref_of(self, name: str) -> EpochSolutions:
        if name not in self.refs:
            self.refs[name] = (
                self.done[name].sol
                if name in self.done
                else solve_epochs(self.batch, self.cfg.gnss, self.cfg.solver, self.opts[name])
            )
        return self.refs[name]

    def gate_of(self, m: str, ref_name: str, graph: bool = False) -> GateResult:
        from fgnss.gating.gate import gate_drive, label_epochs

        if self.obstacles is None:
            raise ConfigError(
                f"method '{m}' needs obstacles: a LiDAR drive (--bag or --pcd-dir) or --obstacles"
            )
        if (ref_name, graph) not in self.gates:  # one labelling per reference
            ref = self.ref_of(ref_name)
            if ref_name not in self.labels:
                self.labels[ref_name] = label_epochs(self.batch, ref, self.obstacles, self.cfg)
            self.gates[ref_name, graph] = gate_drive(
                self.batch, ref, self.obstacles, self.cfg, graph, labels=self.labels[ref_name]
            )
        return self.gates[ref_name, graph]

    def solve(self, m: str) -> MethodResult:
        """Method `m`, timed; its excluded-satellite count: the user's, the gate's, FDE's."""
        t0 = time.perf_counter()
        spec = METHODS[m]
        gate: GateResult | None = None
        run: GraphRun | None = None
        if spec.family == "graph":
            sol, gate, run = self._graph(spec)
        elif spec.gated:
            sol, gate = self._gated_epoch(spec)
        else:
            sol = solve_epochs(self.batch, self.cfg.gnss, self.cfg.solver, self.opts[m])
        n_ex = self.n_excl if gate is None else self.n_excl + gate.exclude.sum(axis=1)
        res = MethodResult(m, sol, n_ex, time.perf_counter() - t0, gate, run)
        if res.sol.fde_excluded is not None:
            res.n_excluded = res.n_excluded + res.sol.fde_excluded.sum(axis=1)
        self.done[m] = res
        return res

    def _gated_epoch(self, spec: Method) -> tuple[EpochSolutions, GateResult]:
        from fgnss.gating.policy import solve_weighted

        gate = self.gate_of(spec.name, spec.reference or REFERENCE)
        return solve_weighted(self.batch, self.cfg, self.opts[spec.name], gate), gate

    def _graph(self, spec: Method) -> tuple[EpochSolutions, GateResult | None, GraphRun | None]:
        from fgnss.graph.solve import solve_graph

        obstacles, cfg = self.obstacles, self.cfg
        gate = self.gate_of(spec.name, REFERENCE, True) if spec.gated else None
        yaw = None
        if obstacles is not None and cfg.graph.heading_factor:
            yaw = np.array([np.nan if o is None else o.yaw_rad for o in obstacles])
        no_scan = None
        if spec.gated and obstacles is not None:
            no_scan = np.array([o is None or not o.available for o in obstacles])
        sol, run = solve_graph(
            self.batch,
            cfg,
            self.opts[REFERENCE],
            self.ref_of(REFERENCE),
            str(spec.graph_mode),
            None if gate is None else gate.weights,
            yaw,
            no_scan,
            self.progress,
            spec.name,
            self.odometry,
        )
        return sol, gate, run


def solve_batch(
    batch: EpochBatch,
    cfg: Config,
    methods: list[str],
    on_method: Callable[[MethodResult], None] | None = None,
    obstacles: list[EpochObstacles | None] | None = None,
    progress: bool = False,
    odometry: list[RelativePose | None] | None = None,
    refs: dict[str, EpochSolutions] | None = None,
) -> dict[str, MethodResult]:
    """Run the methods on a prepared batch (no I/O). Gated methods (`-ne`) need the
    per-epoch `obstacles`; their ungated reference gives the satellites' az/el. `odometry`
    (per epoch) goes into the drive graphs; `refs` are epoch solutions already computed.
    `on_method` gets each result as it is done (the ungated methods first)."""
    run = _BatchSolver(batch, cfg, obstacles, progress, odometry, refs)
    order = [m for m in methods if not METHODS[m].gated] + [m for m in methods if METHODS[m].gated]
    for m in order:
        res = run.solve(m)
        if on_method is not None:
            on_method(res)
    return {m: run.done[m] for m in methods}


__all__ = [
    "FIX_STATUSES",
    "METHODS",
    "REFERENCE",
    "Method",
    "MethodResult",
    "SolveResult",
    "Status",
    "check_methods",
    "epoch_options",
    "fixes",
    "is_fix",
    "solve_batch",
]
