"""The NLOS gate over a drive (no I/O): per-epoch obstacles -> per-observation labels ->
the policy's weights (`fgnss.gating.policy`), as inputs to the solvers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import MAP_DETECTORS, Config
from fgnss.gating.criteria import BoxENU, panorama_criterion, paper_criterion, ray_criterion
from fgnss.gating.policy import GateResult, apply_policy
from fgnss.gating.skyline import Skyline, skyline_criterion
from fgnss.gnss.epoch_solvers import EpochSolutions
from fgnss.gnss.observables import EpochBatch


@dataclass
class EpochObstacles:
    """What the gate knows at one epoch: boxes (ENU at the antenna), the panorama image
    (of the scan, or of the map with `gating.map_test: panorama`) and the map's skyline."""

    boxes: list[BoxENU]
    panorama: npt.NDArray[np.bool_] | None = None  # elevation x azimuth occupancy (1 deg)
    available: bool = True  # False: no scan or no attitude at this epoch
    yaw_rad: float = float("nan")  # INS yaw (ENU, counter-clockwise from East) at the epoch
    skyline: Skyline | None = None  # map detectors: the static scene's top per azimuth
    map_ok: bool = False  # map detectors: the map was there to test against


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
    g = cfg.gating
    if memory is None:
        memory = NlosMemory(g.nlos_hold_s, g.cn0_drop_db)
    n_ep, n_sl = batch.valid.shape
    label = np.full((n_ep, n_sl), "unknown", dtype="<U13")
    reason = np.full((n_ep, n_sl), "", dtype="<U14")
    for e in range(n_ep):
        ob = obstacles[e] if e < len(obstacles) else None
        m = batch.valid[e] & np.isfinite(ref.el_deg[e])
        if ob is None or not ob.available or not np.any(m):
            continue
        az, el, cn0 = ref.az_deg[e, m], ref.el_deg[e, m], batch.cn0_dbhz[e, m]
        if g.detector == "bus":
            lab, why = paper_criterion(
                az, el, cn0, ob.boxes, g.s_threshold, g.theta_thres_deg, cfg.gnss.snr_threshold_dbhz
            )
        elif g.detector == "bus-ray":
            lab, why = ray_criterion(az, el, ob.boxes, g.yaw_sigma_deg, g.margin_m)
        elif g.detector == "panorama":
            if ob.panorama is None:
                continue
            lab, why = panorama_criterion(
                ob.panorama, az, el, g.panorama_window_deg, g.panorama_threshold
            )
        elif g.detector in MAP_DETECTORS:
            lab, why = map_labels(az, el, cn0, ob, cfg)
            if g.detector == "bus+map":
                b_lab, b_why = ray_criterion(az, el, ob.boxes, g.yaw_sigma_deg, g.margin_m)
                bus = (b_lab == "nlos_bus") | ((b_lab == "uncertain") & (lab == "los"))
                bus |= lab == "unknown"  # no map here: the vehicles' labels alone
                lab, why = np.where(bus, b_lab, lab), np.where(bus, b_why, why)
            names = [
                f"{a}{int(b):02d}" for a, b in zip(batch.sys[e, m], batch.prn[e, m], strict=True)
            ]
            memory.apply(names, float(batch.t_ns[e]) * 1e-9, cn0, lab, why)
        else:
            continue
        label[e, m], reason[e, m] = lab, why
    return label, reason


def map_labels(
    az: npt.NDArray[np.float64],
    el: npt.NDArray[np.float64],
    cn0: npt.NDArray[np.float64],
    ob: EpochObstacles,
    cfg: Config,
) -> tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]:
    """The static map's labels at one epoch (`unknown` / `no_map` without a map there)."""
    g = cfg.gating
    if not ob.map_ok:
        return np.full(az.shape, "unknown", dtype="<U13"), np.full(az.shape, "no_map", "<U12")
    if g.map_test == "panorama" and ob.panorama is not None:
        lab, why = panorama_criterion(
            ob.panorama, az, el, g.panorama_window_deg, g.panorama_threshold
        )
        return np.where(lab == "los", lab, "nlos_building"), np.where(
            lab == "los", why, "map_panorama"
        )
    assert ob.skyline is not None
    return skyline_criterion(az, el, cn0, ob.skyline, g.yaw_sigma_deg, g.map_pos_sigma_m,
                             g.map_margin_deg, g.cn0_slope_db, g.cn0_drop_db)  # fmt: skip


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
