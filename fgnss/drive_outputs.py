"""The run's LiDAR-side outputs: frames.csv (GNSS epoch to scan and attitude pairing),
detections.csv (the tracked tall vehicles per scan), the top-down plot of the busiest scan
and the gated skyplots; written as the drive is read."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.gnss.observables import EpochBatch
from fgnss.io.figures import draw
from fgnss.io.results import atomic_write
from fgnss.methods import MethodResult

if TYPE_CHECKING:  # annotations only (the gate and the drives are imported where used)
    from fgnss.gating.gate import EpochObstacles
    from fgnss.gnss.epoch_solvers import EpochSolutions
    from fgnss.graph.factors import RelativePose
    from fgnss.sources.drive import DriveSource

log = logging.getLogger(__name__)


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
    ref: EpochSolutions | None = None,
) -> tuple[float, list[EpochObstacles | None]]:
    """One pass over the drive: frames.csv (pairing) and detections.csv (tall vehicles per
    paired scan, tracked); a top-down plot of the scan with the most vehicles. Written as it
    goes; returns the fraction of epochs with a scan and the per-epoch obstacles (ENU boxes at
    the antenna, the panorama image or the map's skyline per `gating.detector`).
    The ungated reference `ref` seeds the map detectors (`scan_pass`)."""
    from tqdm import tqdm

    from fgnss.lidar.plots import plot_scan
    from fgnss.sources.drive import PairingStats
    from fgnss.stages.lidar_pass import scan_pass

    per_epoch: list[EpochObstacles | None] = [None] * batch.n_epochs
    stats = PairingStats()
    best: tuple[int, Any, Any, str] | None = None
    with atomic_write(out / "frames.csv") as ff, atomic_write(out / "detections.csv") as fd:
        ff.write(
            "gps_week,tow_s,scan_dt_ms,roll_deg,pitch_deg,yaw_deg,n_vehicles,status,"
            "map_voxels,map_registration,facade_rejected\n"
        )
        fd.write(",".join(DETECTION_COLUMNS) + "\n")
        frames = scan_pass(batch, drive, cfg, tolerance_s, stats, ref)
        for fr, res in tqdm(
            frames,
            total=batch.n_epochs,
            desc=f"{drive.name}: LiDAR scans",
            unit="epoch",
            disable=not progress,
        ):
            week, tow = int(batch.week[fr.epoch]), float(batch.tow_s[fr.epoch])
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
            mv = res.map_view
            dt = "nan" if fr.scan_t_ns is None else f"{(fr.scan_t_ns - fr.t_ns) / 1e6:.3f}"
            ff.write(
                f"{week},{tow:.3f},{dt},{np.degrees(fr.roll_rad):.3f},{np.degrees(fr.pitch_rad):.3f},"
                f"{np.degrees(fr.yaw_rad):.3f},{n_veh},{res.status},"
                f"{'' if mv is None else len(mv.points_lidar)},"
                f"{'' if mv is None else mv.registration},{res.facade_buses}\n"
            )
    if stats.bad_scans:
        log.warning(
            "%d LiDAR scan(s) could not be decoded (status bad_scan; first: %s)",
            stats.bad_scans,
            stats.first_bad,
        )
    if best is not None:
        (out / "plots").mkdir(exist_ok=True)
        title = f"scan at GPS {best[3]}: {best[0]} vehicles"
        draw(plot_scan, out / "plots" / "scan_topdown.png", best[1], best[2], title)
    return stats.with_scan / max(stats.epochs, 1), per_epoch


ODOMETRY_COLUMNS = (
    "gps_week", "tow_s", "dx_m", "dy_m", "dz_m", "droll_deg", "dpitch_deg", "dyaw_deg",
    "quality", "n_scans", "status", "sigma_x_m", "sigma_y_m", "sigma_z_m", "plane_info_min",
    "free_axes",
)  # fmt: skip


def write_odometry(
    out: Path,
    batch: EpochBatch,
    drive: DriveSource,
    ref: EpochSolutions,
    cfg: Config,
    tolerance_s: float,
    progress: bool = False,
) -> list[RelativePose | None] | None:
    """odometry.csv: per GNSS epoch the LiDAR odometry since the previous epoch in the body
    frame of the previous one (dx, dy, dz, droll, dpitch, dyaw), its quality (the lowest
    share of scan points next to the map among the scans it rests on), how many scans and
    its status (`ok`, `no_odometry` at the first epoch or without scans, else the first
    rejection: `poor_fit`, `far_from_prediction`, `few_points`, `disagrees_with_doppler`),
    the factor's translation sigma per body axis (m; NaN without a factor), the smallest
    eigenvalue of the scans' point-to-plane information per point and how many directions
    fall below `odometry.min_plane_information` (unconstrained); returns the graph's
    relative-pose inputs (None without scans)."""
    from fgnss.lidar.odometry import rpy_of, unconstrained_directions
    from fgnss.stages.odometry import drive_odometry

    if progress:
        from tqdm import tqdm

        tqdm.write(f"{drive.name}: LiDAR odometry over every scan")
    odo = drive_odometry(drive, batch, ref, cfg, tolerance_s)
    if odo is None:
        log.warning("graph.lidar_odometry: no LiDAR scan could be read; solved without odometry")
        return None
    factors = odo.factors(cfg)
    min_info = cfg.odometry.min_plane_information
    with atomic_write(out / "odometry.csv") as f:
        f.write(",".join(ODOMETRY_COLUMNS) + "\n")
        for e, (o, rp) in enumerate(zip(odo.epochs, factors, strict=True)):
            week, tow = int(batch.week[e]), float(batch.tow_s[e])
            if o is None:
                f.write(f"{week},{tow:.3f}," + "nan," * 7 + "0,no_odometry" + ",nan" * 4 + ",0\n")
                continue
            t, rpy = o.rel[:3, 3], np.degrees(rpy_of(o.rel))
            sig = np.full(3, np.nan) if rp is None else np.sqrt(np.diag(rp.translation_cov_m2()))
            info = np.full(3, np.nan) if o.info is None else np.linalg.eigvalsh(o.info)
            n_free = 0
            if o.info is not None and min_info > 0:
                n_free = len(unconstrained_directions(o.info, min_info))
            f.write(
                f"{week},{tow:.3f},{t[0]:.4f},{t[1]:.4f},{t[2]:.4f},{rpy[0]:.4f},{rpy[1]:.4f},"
                f"{rpy[2]:.4f},{o.fitness:.3f},{o.n_scans},{o.status},{sig[0]:.4f},{sig[1]:.4f},"
                f"{sig[2]:.4f},{info[0]:.5f},{n_free}\n"
            )
    n_bad = sum(1 for o in odo.epochs if o is not None and o.status != "ok")
    if n_bad:
        log.warning("LiDAR odometry rejected at %d of %d epochs (odometry.csv)", n_bad,
                    len(odo.epochs))  # fmt: skip
    return factors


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
        draw(
            plot_skyplot,
            out / "plots" / f"skyplot_{tow:.0f}.png",
            f"GPS week {int(batch.week[e])} TOW {tow:.1f}: "
            f"{int(gated.gate.gated[e].sum())} gated ({gated.name})",
            names,
            gated.sol.az_deg[e][m],
            gated.sol.el_deg[e][m],
            gated.gate.gated[e][m],
            ob.boxes,
            ob.skyline,
            [str(r) for r in gated.gate.reason[e][m]],
        )


def write_local_map(
    out: Path,
    batch: EpochBatch,
    drive: DriveSource,
    x_ecef_m: npt.NDArray[np.float64],
    cfg: Config,
    origin_llh: npt.ArrayLike,
    tolerance_s: float,
    name: str,
    progress: bool = False,
    obstacles: list[EpochObstacles | None] | None = None,
) -> dict[str, Any]:
    """The local map (`stages.lidar_pass.local_map_pass`) placed with method `name`'s fixes:
    map_<tow>.ply every `map.export_every_s` (else at the last epoch placed) and
    plots/map_topdown.png; returns map.json's summary."""
    from tqdm import tqdm

    from fgnss.eval.plots import plot_map_topdown
    from fgnss.io.pcd import write_ply
    from fgnss.stages.lidar_pass import local_map_pass

    origin = np.asarray(origin_llh, dtype=np.float64)
    every = cfg.map.export_every_s
    exports: list[str] = []
    track: list[npt.NDArray[np.float64]] = []
    last_export, peak, lm = -np.inf, 0, None
    tow = ""
    comment = (
        f"fgnss local map: ENU (m) at lat {origin[0]:.9f} lon {origin[1]:.9f} h {origin[2]:.3f}"
    )

    def export(tow: str) -> None:
        assert lm is not None
        p = out / f"map_{tow}.ply"
        write_ply(p, lm.points, f"{comment}\nmethod {name}, epoch tow {tow} s")
        exports.append(p.name)

    steps = local_map_pass(batch, drive, x_ecef_m, cfg, origin, tolerance_s, obstacles)
    for e, t_s, body, lm in tqdm(steps, total=batch.n_epochs, desc=f"{drive.name}: local map",
                                 unit="epoch", disable=not progress):  # fmt: skip
        peak = max(peak, lm.nbytes())
        track.append(body)
        tow = f"{float(batch.tow_s[e]):.0f}"
        if every > 0 and t_s - last_export >= every:
            export(tow)
            last_export = t_s
    if lm is None:
        log.warning("map.enabled: no scan could be placed (no fix, scan or yaw at any epoch)")
    else:
        if not exports or exports[-1] != f"map_{tow}.ply":
            export(tow)
        title = f"local map ({len(lm)} voxels of {cfg.map.voxel_m} m), {name}"
        draw(plot_map_topdown, out / "plots" / "map_topdown.png", lm.points, np.array(track),
             title)  # fmt: skip
    return {"frame": "ENU", "origin_llh": origin.tolist(), "method": name, "epochs_placed":
            len(track), "voxels": 0 if lm is None else len(lm), "peak_bytes": peak,
            "exports": exports}  # fmt: skip
