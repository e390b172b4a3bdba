"""The NLOS gate over a drive (no I/O): per-epoch obstacles -> per-observation labels ->
the policy's weights (`fgnss.gating.policy`), as inputs to the solvers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gating.criteria import BoxENU, panorama_criterion, paper_criterion, ray_criterion
from fgnss.gating.policy import GateResult, apply_policy
from fgnss.gnss.epoch_solvers import EpochSolutions
from fgnss.gnss.observables import EpochBatch


@dataclass
class EpochObstacles:
    """What the gate knows at one epoch: boxes (ENU at the antenna) and, for the panorama
    method, the scan points in that frame."""

    boxes: list[BoxENU]
    panorama: npt.NDArray[np.bool_] | None = None  # elevation x azimuth occupancy (1 deg)
    available: bool = True  # False: no scan or no attitude at this epoch
    yaw_rad: float = float("nan")  # INS yaw (ENU, counter-clockwise from East) at the epoch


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


def gate_drive(
    batch: EpochBatch, ref: EpochSolutions, obstacles: list[EpochObstacles | None], cfg: Config
) -> GateResult:
    """The gate of a drive (or of one live epoch): labels, then the policy's weights."""
    label, reason = label_epochs(batch, ref, obstacles, cfg)
    return apply_policy(batch, label, reason, ref, cfg)
