"""The method registry: every positioning method as one record (what it solves with, whether
it gates, what it starts from), the status vocabulary and which statuses are fixes. The
pipeline, the live engine, the CLI and the tools read these; nothing reaches into the
pipeline for them."""

from __future__ import annotations

import difflib
import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.errors import ConfigError
from fgnss.gating.detectors import check_detector
from fgnss.gnss.epoch_solvers import EpochSolutions, EpochSolverOptions
from fgnss.status import FIX_STATUSES, Status, is_fix

if TYPE_CHECKING:
    from fgnss.gating.policy import GateResult
    from fgnss.gnss.observables import EpochBatch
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
    need the scans (`map` refuses without; `bus+map` warns and gates with the boxes)."""
    known = list(METHODS)
    for name in methods:
        if name not in METHODS:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise ConfigError(f"unknown method '{name}'; {hint}available: {', '.join(known)}")
    gated = [m for m in methods if METHODS[m].gated]
    warning = check_detector(cfg, gated, have_obstacles, have_lidar)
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
]
