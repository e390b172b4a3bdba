"""The NLOS gate over a drive (no I/O): per-epoch obstacles -> per-observation labels ->
the policy's weights (`fgnss.gating.policy`), as inputs to the solvers."""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gating.detectors import EpochObstacles, detector_of, unseen_sky
from fgnss.gating.policy import GateResult, apply_policy
from fgnss.gnss.epoch_solvers import EpochSolutions
from fgnss.gnss.observables import EpochBatch

log = logging.getLogger(__name__)


class NlosMemory:
    """When each satellite was last blamed on the static scene (GPST s) and its C/N0 then:
    the map misses the same satellite for an epoch or two where a facade is out of view (a
    bus beside the car, a building's end), so a satellite the map called `nlos_building`
    within `gating.nlos_hold_s` and now calls clear is held `uncertain` (`map_hold`) — unless
    its C/N0 rose by `gating.cn0_drop_db` or more since (it came out into line of sight).
    Batch keeps one per drive, live one per stream: the same labels either way."""

    def __init__(self, hold_s: float, rise_db: float) -> None:
        self.hold_s, self.rise_db = hold_s, rise_db
        self.last: dict[str, tuple[float, float]] = {}

    def apply(
        self,
        names: list[str],
        t_s: float,
        cn0_dbhz: npt.NDArray[np.float64],
        lab: npt.NDArray[np.str_],
        why: npt.NDArray[np.str_],
    ) -> None:
        """Hold (in place) and remember one epoch's labels."""
        if self.hold_s <= 0:
            return
        for i, n in enumerate(names):
            if lab[i] == "nlos_building":
                self.last[n] = (t_s, float(cn0_dbhz[i]))
            elif lab[i] == "los" and why[i] in ("", "facade_cn0_los") and n in self.last:
                t0, cn0 = self.last[n]
                if t_s - t0 <= self.hold_s and not cn0_dbhz[i] >= cn0 + self.rise_db:
                    lab[i], why[i] = "uncertain", "map_hold"


def label_epochs(
    batch: EpochBatch,
    ref: EpochSolutions,
    obstacles: list[EpochObstacles | None],
    cfg: Config,
    memory: NlosMemory | None = None,
) -> tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]:
    """Labels for every observation, with satellite az/el from a reference (ungated) solution;
    map detectors hold recent `nlos_building` labels (`memory`: one per drive or stream)."""
    g, det = cfg.gating, detector_of(cfg)
    if memory is None:
        memory = NlosMemory(g.nlos_hold_s, g.cn0_drop_db)
    label = np.full(batch.valid.shape, "unknown", dtype="<U13")
    reason = np.full(batch.valid.shape, "", dtype="<U14")
    if det.label is None:  # `none`: every observation stays `unknown`
        return label, reason
    n_los = n_unseen = 0  # the panorama's LOS verdicts, and those above its ceiling
    for e in range(batch.n_epochs):
        ob = obstacles[e] if e < len(obstacles) else None
        m = batch.valid[e] & np.isfinite(ref.el_deg[e])
        if ob is None or not ob.available or not np.any(m):
            continue
        az, el, cn0 = ref.az_deg[e, m], ref.el_deg[e, m], batch.cn0_dbhz[e, m]
        out = det.label(az, el, cn0, ob, cfg)
        if out is None:
            continue
        lab, why = out
        if ob.ceiling_deg is not None:
            n_los += int(np.sum(lab == "los"))
            n_unseen += int(np.sum((lab == "los") & unseen_sky(ob, az, el)))
        if det.holds_labels:
            names = [
                f"{a}{int(b):02d}" for a, b in zip(batch.sys[e, m], batch.prn[e, m], strict=True)
            ]
            memory.apply(names, float(batch.t_ns[e]) * 1e-9, cn0, lab, why)
        label[e, m], reason[e, m] = lab, why
    if n_unseen and batch.n_epochs > 1:  # a drive (live epochs one by one: not each time)
        log.warning(
            "gating.detector=%s (panorama): %d of its %d LOS verdicts are of satellites above "
            "what the scans saw (the surface in their azimuth goes on above the scanner's top "
            "beam, lidar.top_beam_deg=%.2f): there the panorama cannot know whether a facade "
            "blocks them. A car's LiDAR does not see the facade tops; the map gate "
            "(gating.detector=bus+map) extends the facades and uses C/N0 where the map has not "
            "seen (docs/gating.md)",
            det.name, n_unseen, n_los, cfg.lidar.top_beam_deg,
        )  # fmt: skip
    return label, reason


def gate_drive(
    batch: EpochBatch,
    ref: EpochSolutions,
    obstacles: list[EpochObstacles | None],
    cfg: Config,
    graph: bool = False,
    memory: NlosMemory | None = None,
    labels: tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]] | None = None,
) -> GateResult:
    """The gate of a drive (or of one live epoch, with the stream's `memory`): labels (or
    `labels` from `label_epochs` already), then the policy's weights (for a graph without
    the geometry guard unless `gating.graph_guard`)."""
    label, reason = (
        labels if labels is not None else label_epochs(batch, ref, obstacles, cfg, memory)
    )
    return apply_policy(batch, label, reason, ref, cfg, not graph or cfg.gating.graph_guard)
