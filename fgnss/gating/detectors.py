"""The NLOS detectors, one record each (no I/O): what a detector needs (LiDAR scans, the
static map, each scan's panorama), how it labels one epoch's satellites, and what stands in
when its inputs are missing. Every place that depends on `gating.detector` reads the record
(`detector_of`); adding a detector is one entry in `DETECTORS`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import get_args

import numpy as np
import numpy.typing as npt

from fgnss.config import Config, GatingConfig
from fgnss.errors import ConfigError
from fgnss.gating.criteria import BoxENU, panorama_criterion, paper_criterion, ray_criterion
from fgnss.gating.skyline import Skyline, skyline_criterion

FloatArray = npt.NDArray[np.float64]
Labels = tuple[npt.NDArray[np.str_], npt.NDArray[np.str_]]
# one epoch's satellites (az_deg, el_deg, cn0_dbhz) and obstacles -> labels and reasons, or
# None where the detector has nothing to say at this epoch
LabelFn = Callable[[FloatArray, FloatArray, FloatArray, "EpochObstacles", Config], Labels | None]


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
    # panorama detectors: per azimuth cell of `panorama` the elevation (deg) up to which the
    # scene is seen where its top there is a surface cut by the scanner's top beam (what is
    # above is unknown, not sky), NaN where the top was seen (`panorama_ceiling`)
    ceiling_deg: npt.NDArray[np.float64] | None = None


def panorama_ceiling(
    img: npt.NDArray[np.bool_], cut_img: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    """Per azimuth cell the top elevation (deg) of the panorama `img` where that top is in
    `cut_img` (the panorama of the points at the scanner's top beam), NaN elsewhere."""
    n_el = img.shape[0]
    cell = 90.0 / n_el
    top = np.where(img.any(axis=0), n_el - 1 - np.argmax(img[::-1], axis=0), -1)
    cut_top = np.where(cut_img.any(axis=0), n_el - 1 - np.argmax(cut_img[::-1], axis=0), -2)
    return np.where((top >= 0) & (cut_top >= top - 1), (top + 1) * cell, np.nan)


def unseen_sky(ob: EpochObstacles, az_deg: FloatArray, el_deg: FloatArray) -> npt.NDArray[np.bool_]:
    """The satellites above the panorama's ceiling in their azimuth (`ceiling_deg`): the
    scans cannot have seen whether the surface there reaches them."""
    if ob.ceiling_deg is None:
        return np.zeros(az_deg.shape, dtype=bool)
    n_az = len(ob.ceiling_deg)
    ia = np.floor(np.asarray(az_deg) / (360.0 / n_az)).astype(int) % n_az
    ceil = ob.ceiling_deg[ia]
    return np.asarray(np.isfinite(ceil) & (np.asarray(el_deg) >= ceil))


@dataclass(frozen=True)
class Detector:
    """One NLOS detector. `label` None: it gates nothing (`none`)."""

    name: str
    summary: str
    label: LabelFn | None
    needs_scans: bool = False  # LiDAR scans required: --obstacles' boxes are not enough
    builds_map: bool = False  # accumulates the causal static map (and its velocity seeds)
    scan_panorama: bool = False  # renders each scan as Kumar's panorama image
    holds_labels: bool = False  # recent `nlos_building` labels held (`NlosMemory`)
    without_scans: str | None = None  # the detector gating in its place with boxes only


def _bus(
    az: FloatArray, el: FloatArray, cn0: FloatArray, ob: EpochObstacles, cfg: Config
) -> Labels:
    g = cfg.gating
    return paper_criterion(
        az, el, cn0, ob.boxes, g.s_threshold, g.theta_thres_deg, cfg.gnss.snr_threshold_dbhz
    )


def _bus_ray(
    az: FloatArray, el: FloatArray, cn0: FloatArray, ob: EpochObstacles, cfg: Config
) -> Labels:
    return ray_criterion(az, el, ob.boxes, cfg.gating.yaw_sigma_deg, cfg.gating.margin_m)


def _panorama(
    az: FloatArray, el: FloatArray, cn0: FloatArray, ob: EpochObstacles, cfg: Config
) -> Labels | None:
    g = cfg.gating
    if ob.panorama is None:
        return None
    return panorama_criterion(ob.panorama, az, el, g.panorama_window_deg, g.panorama_threshold)


def map_labels(
    az: FloatArray, el: FloatArray, cn0: FloatArray, ob: EpochObstacles, cfg: Config
) -> Labels:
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
    return skyline_criterion(
        az,
        el,
        cn0,
        ob.skyline,
        g.yaw_sigma_deg,
        g.map_pos_sigma_m,
        g.map_margin_deg,
        g.cn0_slope_db,
        g.cn0_drop_db,
    )


def _bus_map(
    az: FloatArray, el: FloatArray, cn0: FloatArray, ob: EpochObstacles, cfg: Config
) -> Labels:
    """The map's labels, the tracked vehicles' where they block (or the map has none)."""
    lab, why = map_labels(az, el, cn0, ob, cfg)
    b_lab, b_why = _bus_ray(az, el, cn0, ob, cfg)
    bus = (b_lab == "nlos_bus") | ((b_lab == "uncertain") & (lab == "los"))
    bus |= lab == "unknown"  # no map here: the vehicles' labels alone
    return np.where(bus, b_lab, lab), np.where(bus, b_why, why)


DETECTORS: dict[str, Detector] = {
    d.name: d
    for d in (
        Detector("bus", "the paper's criterion on the tracked tall vehicles", _bus),
        Detector("bus-ray", "an exact ray test against the tracked vehicles' boxes", _bus_ray),
        Detector(
            "panorama",
            "Kumar's panorama of each scan",
            _panorama,
            needs_scans=True,
            scan_panorama=True,
        ),
        Detector(
            "map",
            "the accumulated static map (skyline ray test or panorama)",
            map_labels,
            needs_scans=True,
            builds_map=True,
            holds_labels=True,
        ),
        Detector(
            "bus+map",
            "bus-ray for the vehicles, the static map for the buildings",
            _bus_map,
            builds_map=True,
            holds_labels=True,
            without_scans="bus-ray",
        ),
        Detector("none", "no gate", None),
    )
}
assert set(DETECTORS) == set(get_args(GatingConfig.model_fields["detector"].annotation))


def detector_of(cfg: Config) -> Detector:
    """The record of `gating.detector`."""
    try:
        return DETECTORS[cfg.gating.detector]
    except KeyError:  # the config's Literal keeps this from happening
        raise ConfigError(f"unknown gating.detector {cfg.gating.detector!r}") from None


def check_detector(
    cfg: Config, gated: list[str], have_obstacles: bool | None, have_lidar: bool | None
) -> str | None:
    """Refuse the `gated` methods where the detector cannot serve them (it gates nothing,
    nothing to gate with, scans it needs missing; None: not known yet); a warning where it
    gates in part."""
    det = detector_of(cfg)
    if gated and det.label is None:
        raise ConfigError(
            f"method(s) {', '.join(gated)} gate NLOS satellites but gating.detector is none: "
            "set --set gating.detector=bus-ray (or bus, panorama) or leave them out"
        )
    if gated and have_obstacles is False:
        raise ConfigError(
            f"method '{gated[0]}' needs obstacles: a LiDAR drive (--bag or --pcd-dir) or "
            "--obstacles"
        )
    if not gated or have_lidar is not False:
        return None
    if det.needs_scans:
        raise ConfigError(
            f"gating.detector {det.name} needs LiDAR scans (--bag or --pcd-dir): "
            "--obstacles gives boxes only; use gating.detector=bus-ray"
        )
    if det.without_scans is not None:
        return (
            f"gating.detector {det.name}: the map part needs LiDAR scans; --obstacles gives "
            f"boxes only, so the boxes alone gate (as {det.without_scans})"
        )
    return None
