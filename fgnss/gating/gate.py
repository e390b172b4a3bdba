"""The NLOS gate over a drive (no I/O): per-epoch obstacles -> per-observation labels -> the
policy (`drop`, `robust`, `inflate`) with a geometry guard, as inputs to the solvers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gating.criteria import BoxENU, panorama_criterion, paper_criterion, ray_criterion
from fgnss.gating.skyplot import azel_to_enu
from fgnss.gnss.epoch_solvers import EpochSolutions, dops
from fgnss.gnss.observables import EpochBatch

FloatArray = npt.NDArray[np.float64]
INFLATE_FACTOR = 100.0  # variance factor of gated observations under `inflate` (sigma x 10)


@dataclass
class EpochObstacles:
    """What the gate knows at one epoch: boxes (ENU at the antenna) and, for the panorama
    method, the scan points in that frame."""

    boxes: list[BoxENU]
    panorama: npt.NDArray[np.bool_] | None = None  # elevation x azimuth occupancy (1 deg)
    available: bool = True  # False: no scan or no attitude at this epoch
    yaw_rad: float = float("nan")  # INS yaw (ENU, counter-clockwise from East) at the epoch


@dataclass
class GateResult:
    label: npt.NDArray[np.str_]  # (E, S) los | nlos | uncertain | unknown
    reason: npt.NDArray[np.str_]
    exclude: npt.NDArray[np.bool_]  # (E, S) dropped
    var_scale: FloatArray  # (E, S) variance factors (inflate / robust start)
    gated: npt.NDArray[np.bool_]  # (E, S) nlos (or uncertain when counted as nlos)
    guard_epochs: npt.NDArray[np.bool_]  # (E,) the geometry guard changed the policy


def label_epochs(
    batch: EpochBatch, ref: EpochSolutions, obstacles: list[EpochObstacles | None], cfg: Config
) -> tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]:
    """Labels for every observation, with satellite az/el from a reference (ungated) solution."""
    g = cfg.gating
    n_ep, n_sl = batch.valid.shape
    label = np.full((n_ep, n_sl), "unknown", dtype="<U9")
    reason = np.full((n_ep, n_sl), "", dtype="<U12")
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
        else:
            continue
        label[e, m], reason[e, m] = lab, why
    return label, reason


def apply_policy(
    batch: EpochBatch,
    label: npt.NDArray[np.str_],
    reason: npt.NDArray[np.str_],
    ref: EpochSolutions,
    cfg: Config,
) -> GateResult:
    """Turn labels into exclusions / variance factors, never leaving an epoch unsolvable."""
    g = cfg.gating
    gated = (label == "nlos") | ((label == "uncertain") & g.uncertain_as_nlos)
    gated &= batch.valid
    n_ep = batch.n_epochs
    exclude = np.zeros_like(gated)
    var_scale = np.ones(gated.shape)
    guard = np.zeros(n_ep, dtype=bool)
    n_clk_present = np.array(
        [len({str(s) for s in batch.sys[e][ref.used[e]]}) for e in range(n_ep)]
    )
    need = 3 + np.maximum(n_clk_present, 1) + 0  # 4 + (systems - 1)
    for e in np.flatnonzero(gated.any(axis=1)).tolist():
        if g.policy == "drop":
            keep = ref.used[e] & ~gated[e]
            ok = int(keep.sum()) >= need[e] and _pdop(ref, e, keep, batch) <= g.max_pdop
            if ok:
                exclude[e] = gated[e]
            else:
                guard[e] = True
                var_scale[e] = np.where(gated[e], INFLATE_FACTOR, 1.0)
        elif g.policy in ("inflate", "robust"):
            var_scale[e] = np.where(gated[e], INFLATE_FACTOR if g.policy == "inflate" else 1.0, 1.0)
    reason = reason.copy()
    reason[exclude] = np.char.add(reason[exclude], ":dropped")
    reason[guard[:, None] & gated] = np.char.add(reason[guard[:, None] & gated], ":guard_inflated")
    return GateResult(label, reason, exclude, var_scale, gated, guard)


def _pdop(ref: EpochSolutions, e: int, keep: npt.NDArray[np.bool_], batch: EpochBatch) -> float:
    """PDOP of epoch `e` with the `keep` satellites (one clock per system, as the solvers)."""
    los = azel_to_enu(ref.az_deg[e], ref.el_deg[e])[None]
    d = dops(np.nan_to_num(los), keep[None], batch.clock_col[e][None], len(batch.clock_systems))
    return float(d[0, 1]) if np.isfinite(d[0, 1]) else np.inf
