"""The run's outputs: per-method files, satellites.csv, run.json, the metrics, the online
consistency check and the report (the writers the pipeline calls; each writes as it goes).
The LiDAR side (frames, detections, skyplots) is `fgnss.drive_outputs`."""

from __future__ import annotations

import logging
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from fgnss import __version__
from fgnss.config import Config
from fgnss.errors import OutputError
from fgnss.eval.metrics import compute_metrics, enu_errors
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.frames import ecef_to_geodetic
from fgnss.gnss.observables import EpochBatch
from fgnss.io.results import (
    PosHeader,
    atomic_write,
    finite_or_nan,
    text_rows,
    write_json,
    write_pos,
    write_solution_csv,
)
from fgnss.io.truth import Truth
from fgnss.io.ubx import UbxLog
from fgnss.methods import (
    MethodResult,
    SolveResult,
    fixes,
    is_fix,
)

if TYPE_CHECKING:  # annotations only (the gate and the drives are imported where used)
    from fgnss.gating.gate import EpochObstacles
    from fgnss.gnss.tdcp import PairResult


log = logging.getLogger(__name__)


def evaluate_methods(
    batch: EpochBatch,
    results: dict[str, MethodResult],
    truth: Truth,
    max_gap_s: float,
    subset: npt.NDArray[np.bool_] | None = None,
) -> dict[str, dict[str, Any]]:
    """Metrics per method over the epochs with truth (optionally only `subset` epochs)."""
    t = truth.resolve_week(batch.t_ns)
    ref = t.at(batch.t_ns, max_gap_s)
    has_truth = np.all(np.isfinite(ref[:, :2]), axis=1)
    if subset is not None:
        has_truth &= subset
    out = {}
    static = _static_point(ref[has_truth])
    for m, r in results.items():
        solved = fixes(r.sol)
        err = np.full((batch.n_epochs, 3), np.nan)
        rows = has_truth & solved
        if np.any(rows):
            err[rows] = enu_errors(r.sol.x_ecef_m[rows], ref[rows])
        out[m] = compute_metrics(
            err[has_truth], has_truth[has_truth], solved[has_truth], r.n_excluded[has_truth]
        )
        if static and np.any(rows):  # Kumar et al.'s Tables 3-4 measure, at a static point
            h = err[rows, :2]
            out[m]["centroid_msd_h_m2"] = float(np.mean(np.sum((h - h.mean(axis=0)) ** 2, axis=1)))
    return out


def _static_point(llh: npt.NDArray[np.float64], tol_m: float = 1.0) -> bool:
    """Does the truth stay within `tol_m` horizontally (a static experiment)?"""
    from fgnss.gnss.frames import geodetic_to_ecef

    if not llh.size:
        return False
    p = np.nan_to_num(llh)
    p[:, 2] = 0.0
    h = enu_errors(geodetic_to_ecef(p), np.repeat(p[:1], len(p), axis=0))[:, :2]
    return bool(np.ptp(h, axis=0).max() < tol_m)


def write_satellites_csv(path: Path, batch: EpochBatch, results: dict[str, MethodResult]) -> None:
    """Per epoch and satellite: geometry, C/N0, residuals, label, reason, use per method."""
    names = list(results)
    ref = results["wls-ef"] if "wls-ef" in results else results[names[0]]
    e_idx, s_idx = np.nonzero(batch.obs_row >= 0)
    head = [
        "gps_week",
        "tow_s",
        "sys",
        "prn",
        "az_deg",
        "el_deg",
        "cn0_dbhz",
        "code",
        "pr_m",
        "residual_m",
        "label",
        "reason",
    ]
    head += [f"used_{m}" for m in names] + [f"residual_{m}_m" for m in names]
    az, el = ref.sol.az_deg[e_idx, s_idx], ref.sol.el_deg[e_idx, s_idx]
    gate = next((r.gate for r in results.values() if r.gate is not None), None)
    fde_any = np.zeros(batch.valid.shape, dtype=bool)
    for r in results.values():
        if r.sol.fde_excluded is not None:
            fde_any |= r.sol.fde_excluded
    reason = batch.reason[e_idx, s_idx].astype(object)
    reason = np.where(reason == "", np.where(fde_any[e_idx, s_idx], "fde", "ok"), reason)
    label = np.full(e_idx.size, "unknown", dtype=object)
    if gate is not None:
        g_label = gate.label[e_idx, s_idx]
        g_reason = gate.reason[e_idx, s_idx].astype(object)
        seen = g_label != "unknown"
        label = np.where(seen, g_label.astype(object), label)
        add = seen & (g_reason != "")
        reason = np.where(add, np.where(reason == "ok", g_reason, reason + ";" + g_reason), reason)
    sel = (e_idx, s_idx)
    cols = [
        batch.week[e_idx].astype(np.int64),
        batch.tow_s[e_idx],
        batch.sys[sel],
        batch.prn[sel].astype(np.int64),
        finite_or_nan(az),
        finite_or_nan(el),
        finite_or_nan(batch.cn0_dbhz[sel]),
        batch.code[sel],
        finite_or_nan(batch.pr_m[sel]),
        finite_or_nan(ref.sol.residual_m[sel]),
        label,
        reason,
    ]
    cols += [results[m].sol.used[sel].astype(np.int64) for m in names]
    cols += [finite_or_nan(results[m].sol.residual_m[sel]) for m in names]
    fmt = ",".join(["%d,%.3f,%s,%d,%.2f,%.2f,%.1f,%s,%.3f,%.3f,%s,%s"] + ["%d"] * len(names)
                   + ["%.3f"] * len(names)) + "\n"  # fmt: skip
    with atomic_write(path) as f:
        f.write(",".join(head) + "\n")
        f.write(text_rows(fmt, *cols))


def write_method(
    out_dir: Path,
    batch: EpochBatch,
    r: MethodResult,
    inputs: list[str],
    exports: list[str] | None = None,
    origin_llh: npt.NDArray[np.float64] | None = None,
    pos_header: PosHeader | None = None,
    tum_time: str = "gpst",
) -> None:
    """<method>.csv and .pos, and the configured exports (KML, GeoJSON, TUM about
    `origin_llh`)."""
    from fgnss.io.exports import KML_COLOURS, write_geojson, write_kml, write_tum

    s = r.sol
    name = r.name
    write_solution_csv(
        out_dir / f"{name}.csv",
        batch.week,
        batch.tow_s,
        s.x_ecef_m,
        s.n_sats,
        r.n_excluded,
        s.dop[:, 2],
        s.status,
    )
    write_pos(
        out_dir / f"{name}.pos",
        batch.week,
        batch.tow_s,
        s.x_ecef_m,
        s.cov_ecef_m2,
        s.n_sats,
        name,
        inputs,
        s.status,
        pos_header,
    )
    exports = exports or []
    if "kml" in exports:
        colour = KML_COLOURS[zlib.crc32(name.encode()) % len(KML_COLOURS)]
        write_kml(out_dir / f"{name}.kml", name, batch.week, batch.tow_s, s.x_ecef_m, colour)
    if "geojson" in exports:
        write_geojson(
            out_dir / f"{name}.geojson",
            name,
            batch.week,
            batch.tow_s,
            s.x_ecef_m,
            s.status,
            s.n_sats,
        )
    if "tum" in exports and origin_llh is not None:
        g = r.graph
        write_tum(
            out_dir / f"{name}.tum",
            batch.week,
            batch.tow_s,
            s.x_ecef_m,
            origin_llh,
            None if g is None else g.quat_nav_body,
            None if g is None else g.ecef_r_nav,
            tum_time,
        )


def pos_header(cfg: Config, method: str) -> PosHeader:
    """The RTKLIB .pos header of a method: its elevation mask and the model's options."""
    mask = None if method == "ls" else cfg.gnss.elevation_mask_deg
    return PosHeader(
        elevation_mask_deg=mask,
        iono="Broadcast" if cfg.gnss.iono == "klobuchar" else "OFF",
        tropo="Saastamoinen" if cfg.gnss.tropo == "saastamoinen" else "OFF",
        systems=tuple(cfg.gnss.systems),
    )


def run_record(batch: EpochBatch, nav: NavData, inputs: Sequence[str | Path]) -> dict[str, Any]:
    """run.json: the inputs, the ionosphere each system used and where its coefficients came
    from, the ephemerides per system, the epochs and the warnings of the measurement model."""
    eph = {str(s): int(np.sum(nav.kepler.sys == s)) for s in np.unique(nav.kepler.sys)}
    if len(nav.glonass):
        eph["R"] = len(nav.glonass)
    return {
        "fgnss_version": __version__,
        "inputs": [str(p) for p in inputs],
        "epochs": batch.n_epochs,
        "ionosphere": batch.iono_info,
        "ephemerides": eph,
        "warnings": list(batch.warnings),
    }


def iono_notes(batch: EpochBatch) -> list[str]:
    """One report line per ionosphere source."""
    by: dict[str, list[str]] = {}
    for s, v in batch.iono_info.items():
        by.setdefault(f"{v['model']} from {v['source']}", []).append(s)
    return [f"Ionosphere for {', '.join(v)}: {k}." for k, v in by.items()]


def export_origin(
    batch: EpochBatch, truth_llh: npt.NDArray[np.float64] | None
) -> npt.NDArray[np.float64] | None:
    """The ENU origin of the TUM exports: the first truth point, else the header's
    approximate position (None: the first fix, decided when it comes)."""
    if truth_llh is not None:
        have = np.flatnonzero(np.isfinite(truth_llh[:, 0]))
        if have.size:
            o = truth_llh[have[0]].copy()
            o[2] = 0.0 if not np.isfinite(o[2]) else o[2]
            return o
    a = batch.approx_xyz_m
    if a is not None and np.all(np.isfinite(a)) and np.linalg.norm(a) > 6e6:
        return ecef_to_geodetic(np.asarray(a, dtype=float))
    return None


def write_run_report(
    out: Path,
    res: SolveResult,
    truth_llh: npt.NDArray[np.float64] | None,
    obstacles: list[EpochObstacles | None] | None,
    inputs: list[str],
    online: dict[str, Any],
    title: str | None = None,
    paper_mae_m: dict[str, float] | None = None,
    origin_llh: npt.NDArray[np.float64] | None = None,
) -> list[Path]:
    """report.md, report.html and plots/ for a solved drive (maps about `origin_llh`)."""
    from fgnss.eval.report import ReportInputs, write_report

    b = res.batch
    n_veh = None
    if obstacles is not None:
        n_veh = np.array([0 if o is None else len(o.boxes) for o in obstacles], dtype=np.int64)
    ms = res.methods
    r = ReportInputs(
        title=title or Path(inputs[0]).name,
        t_s=(b.t_ns - b.t_ns[0]) * 1e-9,
        x_ecef_m={
            m: np.where(is_fix(v.sol.status)[:, None], v.sol.x_ecef_m, np.nan)
            for m, v in ms.items()
        },
        status={m: v.sol.status for m, v in ms.items()},
        n_sats={m: v.sol.n_sats for m, v in ms.items()},
        n_excluded={m: v.n_excluded for m, v in ms.items()},
        dop={m: v.sol.dop for m, v in ms.items()},
        seconds={m: v.seconds for m, v in ms.items()},
        metrics=res.metrics,
        truth_llh=truth_llh,
        n_vehicles=n_veh,
        inputs=inputs,
        online=online,
        paper_mae_m=paper_mae_m or {},
        origin_llh=origin_llh,
        notes=iono_notes(b),
    )
    return write_report(out, r)


def _dist_stats(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> dict[str, float]:
    d = np.linalg.norm(a[:, :3] - b[:, :3], axis=1)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"n": 0}
    return {
        "n": int(d.size),
        "median_m": float(np.median(d)),
        "p95_m": float(np.percentile(d, 95)),
        "max_m": float(d.max()),
    }


def online_consistency(results: dict[str, MethodResult]) -> dict[str, Any]:
    """Batch-vs-online check: per online method, its causal fixes against its own smoothed
    end state and against the batch method on the same factors (`fgo` / `fgo-ne`), plus
    the per-epoch update latency."""
    out: dict[str, Any] = {}
    for m, r in results.items():
        if r.graph is None or not np.any(np.isfinite(r.graph.latency_s)):
            continue
        lat = r.graph.latency_s[np.isfinite(r.graph.latency_s)] * 1e3
        doc: dict[str, Any] = {
            "latency_ms": {
                "median": float(np.median(lat)),
                "p99": float(np.percentile(lat, 99)),
                "max": float(lat.max()),
            },
        }
        batch_name = "fgo-ne" if m.endswith("-ne") else "fgo"
        if r.graph.smoothed_x_m is not None:
            doc["causal_vs_smoothed"] = _dist_stats(r.graph.x_m, r.graph.smoothed_x_m)
        b = results.get(batch_name)
        if b is not None and b.graph is not None:
            doc[f"causal_vs_{batch_name}"] = _dist_stats(r.graph.x_m, b.graph.x_m)
            if r.graph.smoothed_x_m is not None:
                doc[f"smoothed_vs_{batch_name}"] = _dist_stats(r.graph.smoothed_x_m, b.graph.x_m)
        out[m] = doc
    return out


def write_receiver_outputs(out: Path, ubx: UbxLog) -> None:
    """receiver.csv (the receiver's own NAV-PVT fixes) and receiver.json (MON-VER, log stats)."""
    if ubx.pvt:
        keys = list(ubx.pvt[0])
        with atomic_write(out / "receiver.csv") as f:
            f.write(",".join(keys) + "\n")
            for row in ubx.pvt:
                f.write(",".join(str(row.get(k, "")) for k in keys) + "\n")
    write_json(
        out / "receiver.json",
        {"receiver": ubx.receiver, "ubx": ubx.stats.as_dict(), "clock_resets": ubx.clock_resets},
    )


def truth_at_epochs(
    truth: Truth | None, batch: EpochBatch, cfg: Config
) -> npt.NDArray[np.float64] | None:
    """The truth (lat, lon, h) at every epoch (NaN where none); warned when it covers none."""
    if truth is None:
        return None
    llh = truth.resolve_week(batch.t_ns).at(batch.t_ns, cfg.output.truth_max_gap_s)
    if not np.any(np.isfinite(llh[:, 0])):
        log.warning(
            "the truth (%s) covers none of the %d epochs (%s): nothing will be scored",
            truth.source,
            batch.n_epochs,
            _span_text(batch.t_ns),
        )
    return llh


def _span_text(t_ns: npt.NDArray[np.int64]) -> str:
    from fgnss.gnss.time import week_tow

    w, tow = week_tow(np.array([t_ns.min(), t_ns.max()]))
    return f"GPS week {int(w[0])} TOW {tow[0]:.0f} to week {int(w[1])} TOW {tow[1]:.0f}"


def write_truth_tum(
    out: Path,
    batch: EpochBatch,
    truth_llh: npt.NDArray[np.float64] | None,
    origin: npt.NDArray[np.float64] | None,
    cfg: Config,
) -> None:
    """truth.tum about the exports' origin (when TUM is exported and there is truth)."""
    if truth_llh is None or origin is None or "tum" not in cfg.output.exports:
        return
    from fgnss.gnss.frames import geodetic_to_ecef
    from fgnss.io.exports import write_tum

    t = truth_llh.copy()
    t[~np.isfinite(t[:, 2]), 2] = origin[2]
    t[~np.isfinite(t[:, 0])] = np.nan
    write_tum(out / "truth.tum", batch.week, batch.tow_s, geodetic_to_ecef(t), origin,
              time_scale=cfg.output.tum_time)  # fmt: skip


def write_metrics(
    out: Path,
    batch: EpochBatch,
    results: dict[str, MethodResult],
    truth: Truth,
    cfg: Config,
    rtk_subset: npt.NDArray[np.bool_] | None,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """metrics.json: per method over the epochs with truth (and on RTKLIB's epochs)."""
    gap = cfg.output.truth_max_gap_s
    metrics = evaluate_methods(batch, results, truth, gap)
    doc: dict[str, Any] = {"fgnss_version": __version__, "truth": truth.source, "methods": metrics}
    subset: dict[str, dict[str, Any]] = {}
    if rtk_subset is not None:
        subset = evaluate_methods(batch, results, truth, gap, rtk_subset)
        doc["methods_on_rtklib_epochs"] = subset
    write_json(out / "metrics.json", doc)
    return metrics, subset


def report(out: Path, res: SolveResult, *args: Any) -> None:
    """write_run_report, where a failing figure is a warning (the results are written) but
    a failed write is fatal."""
    try:
        write_run_report(out, res, *args)
    except OutputError:
        raise
    except Exception as err:  # a figure must not lose the results
        log.warning("report not written: %s: %s", type(err).__name__, err)


TDCP_COLUMNS = (
    "gps_week", "tow_s", "de_m", "dn_m", "du_m", "sigma_e_m", "sigma_n_m", "sigma_u_m",
    "n_common", "n_used", "n_slips", "rms_m", "status",
)  # fmt: skip


def write_tdcp(
    path: Path, batch: EpochBatch, pairs: list[PairResult], origin_llh: npt.ArrayLike
) -> None:
    """tdcp.csv: per epoch the carrier-phase displacement from the previous epoch (ENU at the
    exports' origin, m) with its sigmas, the satellites both epochs had, those used, those
    left out as slips, the residual RMS and the pair's status (docs/outputs.md)."""
    from fgnss.gnss.frames import enu_rotation

    o = np.asarray(origin_llh, dtype=np.float64)
    rot = enu_rotation(o[0], o[1])
    with atomic_write(path) as f:
        f.write(",".join(TDCP_COLUMNS) + "\n")
        for e, p in enumerate(pairs):
            d = s = np.full(3, np.nan)
            n_used, rms = 0, float("nan")
            if p.disp is not None:
                d = rot @ p.disp.d_ecef_m
                s = np.sqrt(np.diag(rot @ p.disp.cov_ecef_m2 @ rot.T))
                n_used, rms = p.disp.n_used, p.disp.rms_m
            nums = ",".join("" if not np.isfinite(v) else f"{v:.4f}" for v in (*d, *s))
            f.write(
                f"{int(batch.week[e])},{float(batch.tow_s[e]):.3f},{nums},{p.n_common},"
                f"{n_used},{len(p.dropped)},{'' if not np.isfinite(rms) else f'{rms:.4f}'},"
                f"{p.status}\n"
            )
