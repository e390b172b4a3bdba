"""Bus detection against the simulator's ground truth (objects.csv + the scans of drive.bag)."""

from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgnss.config import LidarConfig
from fgnss.gnss.time import NS_PER_S, unix_to_gpst_ns, week_tow
from fgnss.io.rosbag import iter_messages
from fgnss.lidar.detect import Obstacle, detect
from fgnss.lidar.tracking import Tracker
from fgnss.sources.drive import sim_drive

BUS_CLASSES = {"double_decker", "single_deck_bus", "truck", "tram"}
DIST_BINS = ((0, 5), (5, 10), (10, 15), (15, 20))


@dataclass
class TruthBus:
    id: int
    center: np.ndarray  # LiDAR frame (x, y, z mid-height)
    yaw_rad: float
    length_m: float
    width_m: float
    height_m: float
    n_points: int
    missed: bool
    visible_frac: float = 0.0


def _truth_by_scan(path: Path) -> dict[str, list[TruthBus]]:
    out: dict[str, list[TruthBus]] = defaultdict(list)
    with path.open() as f:
        for r in csv.DictReader(f):
            if r["class"] == "phantom":
                continue
            out[r["tow_s"]].append(
                TruthBus(
                    int(r["box_id"]),
                    np.array([float(r["x_m"]), float(r["y_m"]), float(r["z_m"])]),
                    np.radians(float(r["yaw_deg"])),
                    float(r["length_m"]),
                    float(r["width_m"]),
                    float(r["height_m"]),
                    int(r["n_points"]),
                    r["missed"] == "1",
                )
            )
    return out


def visible_fraction(xyz: np.ndarray, b: TruthBus) -> float:
    """Fraction of the bus length covered by scan points inside its (slightly grown) box."""
    c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
    d = xyz[:, :2] - b.center[:2]
    u = d[:, 0] * c + d[:, 1] * s
    v = -d[:, 0] * s + d[:, 1] * c
    dz = xyz[:, 2] - b.center[2]
    inside = (
        (np.abs(u) <= b.length_m / 2 + 0.15)
        & (np.abs(v) <= b.width_m / 2 + 0.15)
        & (np.abs(dz) <= b.height_m / 2 + 0.15)
    )
    if inside.sum() < 10:
        return 0.0
    bins = np.floor((u[inside] + b.length_m / 2) / 0.25).astype(int)
    return float(np.unique(np.clip(bins, 0, int(b.length_m / 0.25))).size * 0.25 / b.length_m)


@dataclass
class DetectionReport:
    scans: int = 0
    eligible: int = 0
    detected: int = 0
    scans_with_false_bus: int = 0
    false_buses: int = 0
    centre_err_m: list[float] = field(default_factory=list)
    centre_err_full_m: list[float] = field(default_factory=list)
    lateral_err_m: list[float] = field(default_factory=list)
    yaw_err_deg: list[float] = field(default_factory=list)
    height_err_m: list[float] = field(default_factory=list)
    by_dist: dict[str, list[int]] = field(
        default_factory=lambda: {f"{a}-{b}m": [0, 0] for a, b in DIST_BINS}
    )
    by_dir: dict[str, list[int]] = field(
        default_factory=lambda: {"approaching": [0, 0], "leaving": [0, 0], "beside": [0, 0]}
    )
    times_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        def stats(v: list[float]) -> dict[str, float | None]:
            a = np.array(v)
            return {
                "median": float(np.median(a)) if a.size else None,
                "p95": float(np.percentile(a, 95)) if a.size else None,
                "max": float(a.max()) if a.size else None,
            }

        return {
            "scans": self.scans,
            "eligible_bus_scans": self.eligible,
            "detected": self.detected,
            "detection_rate": self.detected / self.eligible if self.eligible else None,
            "false_buses": self.false_buses,
            "scans_with_false_bus": self.scans_with_false_bus,
            "false_bus_scan_rate": self.scans_with_false_bus / self.scans if self.scans else None,
            "centre_err_m": stats(self.centre_err_m),
            "centre_err_fully_visible_m": stats(self.centre_err_full_m),
            "lateral_err_m": stats(self.lateral_err_m),
            "yaw_err_deg": stats(self.yaw_err_deg),
            "height_err_m": stats(self.height_err_m),
            "by_distance": {
                k: {"eligible": v[0], "rate": v[1] / v[0] if v[0] else None}
                for k, v in self.by_dist.items()
            },
            "by_direction": {
                k: {"eligible": v[0], "rate": v[1] / v[0] if v[0] else None}
                for k, v in self.by_dir.items()
            },
            "time_ms": stats(self.times_ms),
        }


def _match(det: list[Obstacle], b: TruthBus) -> Obstacle | None:
    best, best_d = None, np.inf
    c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
    for o in det:
        d = o.center_m[:2] - b.center[:2]
        u, v = d[0] * c + d[1] * s, -d[0] * s + d[1] * c
        if (
            abs(u) <= b.length_m / 2 + 1.0
            and abs(v) <= b.width_m / 2 + 1.0
            and np.hypot(u, v) < best_d
        ):
            best, best_d = o, float(np.hypot(u, v))
    return best


def evaluate_detection(
    folder: Path,
    cfg: LidarConfig,
    use_tracker: bool = True,
    min_visible: float = 0.4,
    max_dist_m: float = 20.0,
) -> DetectionReport:
    """Run detection (and tracking) on every scan of a simulated drive and score it."""
    import time

    drive = sim_drive(folder)
    truth = _truth_by_scan(folder / "objects.csv")
    rep = DetectionReport()
    tracker = Tracker(cfg.track_gate_m, cfg.track_max_missed)
    for m in iter_messages(drive.bag, [drive.lidar_topic]):
        from fgnss.io.rosbag import pointcloud2_to_array

        pts = pointcloud2_to_array(m.msg)
        t_gps = unix_to_gpst_ns(m.t_ns)
        tow = f"{float(week_tow(t_gps)[1]):.3f}"
        t0 = time.perf_counter()
        res = detect(pts, cfg)
        obstacles = (
            tracker.update(t_gps / NS_PER_S, res.obstacles) if use_tracker else res.obstacles
        )
        rep.times_ms.append(1e3 * (time.perf_counter() - t0))
        buses = [o for o in obstacles if o.cls in BUS_CLASSES]
        xyz = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
        rep.scans += 1
        used: set[int] = set()
        for b in truth.get(tow, []):
            dist = float(np.hypot(*b.center[:2]))
            o = _match(buses, b)
            if o is not None:
                used.add(id(o))
            if dist > max_dist_m:
                continue
            b.visible_frac = visible_fraction(xyz, b) if not b.missed else 0.0
            if b.visible_frac < min_visible and not b.missed:
                continue
            if b.missed and b.n_points == 0 and not use_tracker:
                continue
            rep.eligible += 1
            bin_k = next(f"{a}-{c}m" for a, c in DIST_BINS if a <= dist < c)
            direction = (
                "approaching"
                if b.center[0] > b.length_m / 2
                else "leaving"
                if b.center[0] < -b.length_m / 2
                else "beside"
            )
            rep.by_dist[bin_k][0] += 1
            rep.by_dir[direction][0] += 1
            if o is None:
                continue
            rep.detected += 1
            rep.by_dist[bin_k][1] += 1
            rep.by_dir[direction][1] += 1
            d = o.center_m[:2] - b.center[:2]
            rep.centre_err_m.append(float(np.hypot(*d)))
            if b.visible_frac >= 0.95:
                rep.centre_err_full_m.append(float(np.hypot(*d)))
            rep.lateral_err_m.append(
                float(abs(-d[0] * np.sin(b.yaw_rad) + d[1] * np.cos(b.yaw_rad)))
            )
            dy = np.degrees(np.angle(np.exp(2j * (o.yaw_rad - b.yaw_rad))) / 2)
            rep.yaw_err_deg.append(float(abs(dy)))
            rep.height_err_m.append(float(o.height_m - b.height_m))
        false = [o for o in buses if id(o) not in used]
        rep.false_buses += len(false)
        rep.scans_with_false_bus += bool(false)
    return rep


def false_bus_scans(run_dir: Path, objects_csv: Path) -> dict[str, Any]:
    """Of a run's scans (frames.csv rows with a scan), those whose detections.csv holds a
    detected tall vehicle (not a predicted track) that no true vehicle of objects.csv matches
    (`_match`: within the true box grown by 1 m): the false-bus scans."""
    truth = _truth_by_scan(objects_csv)
    det: dict[str, list[np.ndarray]] = defaultdict(list)
    with (run_dir / "detections.csv").open() as f:
        for r in csv.DictReader(f):
            if r["class"] in BUS_CLASSES:  # predicted tracks carry a trailing '*'
                det[r["tow_s"]].append(np.array([float(r["x_m"]), float(r["y_m"])]))
    with (run_dir / "frames.csv").open() as f:
        scans = [r["tow_s"] for r in csv.DictReader(f) if r["scan_dt_ms"] != "nan"]
    bad = 0
    for tow in scans:
        for xy in det.get(tow, []):
            ok = False
            for b in truth.get(tow, []):
                c, s = np.cos(b.yaw_rad), np.sin(b.yaw_rad)
                d = xy - b.center[:2]
                u, v = d[0] * c + d[1] * s, -d[0] * s + d[1] * c
                ok |= abs(u) <= b.length_m / 2 + 1.0 and abs(v) <= b.width_m / 2 + 1.0
            if not ok:
                bad += 1
                break
    return {"scans": len(scans), "false_bus_scans": bad, "rate": bad / max(len(scans), 1)}
