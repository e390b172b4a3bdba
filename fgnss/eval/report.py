"""The report folder: report.md and a self-contained report.html (figures embedded) from
one list of blocks, plus the figures in plots/. No solving here: it takes the results."""

from __future__ import annotations

import base64
import html
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss import __version__
from fgnss.eval import plots
from fgnss.gnss.frames import ecef_to_enu
from fgnss.io.figures import draw, wait_figures
from fgnss.io.results import write_text

FloatArray = npt.NDArray[np.float64]

# The paper's figures quoted in the design brief (MAE 3D, m): Table II (static bus stop) and
# Table IV (the Hong Kong drive).
PAPER_MAE_M = {
    "busstop_static": {"wls-ef": 47.16, "wls-ef-ne": 22.76},
    "hk_drive_dynamic": {"wls-ef": 13.19, "wls-ef-ne": 5.04},
}

METRIC_COLUMNS = (
    ("MAE (m)", "mae_3d_m", ".2f"),
    ("Std (m)", "std_3d_m", ".2f"),
    ("RMSE (m)", "rmse_3d_m", ".2f"),
    ("RMS H (m)", "rmse_h_m", ".2f"),
    ("RMS V (m)", "rmse_v_m", ".2f"),
    ("< 5 m (%)", "pct_3d_lt_5m", ".1f"),
    ("< 10 m (%)", "pct_3d_lt_10m", ".1f"),
    ("> 15 m (%)", "pct_3d_gt_15m", ".1f"),
    ("avail.", "availability", ".3f"),
    ("excl. sats", "mean_excluded", ".2f"),
)


@dataclass
class ReportInputs:
    """What a report shows, all per batch epoch."""

    title: str
    t_s: FloatArray  # time since the first epoch
    x_ecef_m: dict[str, FloatArray]  # per method, NaN where not solved
    status: dict[str, npt.NDArray[np.str_]]
    n_sats: dict[str, npt.NDArray[np.int64]]
    n_excluded: dict[str, npt.NDArray[np.int64]]
    dop: dict[str, FloatArray]
    seconds: dict[str, float]
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    truth_llh: FloatArray | None = None  # (E, 3), NaN where no truth
    n_vehicles: npt.NDArray[np.int64] | None = None  # tall vehicles detected per epoch
    inputs: list[str] = field(default_factory=list)
    online: dict[str, Any] = field(default_factory=dict)
    paper_mae_m: dict[str, float] = field(default_factory=dict)
    origin_llh: FloatArray | None = None  # ENU origin of the maps (the exports' origin)
    notes: list[str] = field(default_factory=list)  # lines under the inputs (e.g. ionosphere)


Block = tuple[str, Any]  # ("h1" | "h2" | "p" | "table" | "img", content)


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def metrics_rows(metrics: dict[str, dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    head = ["method"] + [c for c, _, _ in METRIC_COLUMNS]
    rows = [[m] + [_fmt(d.get(k), s) for _, k, s in METRIC_COLUMNS] for m, d in metrics.items()]
    return head, rows


def _errors(r: ReportInputs) -> dict[str, FloatArray]:
    """3D error per method and epoch (horizontal where the truth has no height)."""
    if r.truth_llh is None:
        return {}
    out = {}
    has = np.all(np.isfinite(r.truth_llh[:, :2]), axis=1)
    for m, x in r.x_ecef_m.items():
        e = np.full(len(x), np.nan)
        ok = has & np.all(np.isfinite(x), axis=1)
        if np.any(ok):
            ref = r.truth_llh[ok].copy()
            no_h = ~np.isfinite(ref[:, 2])
            ref[no_h, 2] = 0.0
            enu = ecef_to_enu(x[ok], ref)
            enu[no_h, 2] = 0.0
            e[ok] = np.linalg.norm(enu, axis=1)
        out[m] = e
    return out


def make_figures(r: ReportInputs, plot_dir: Path) -> list[tuple[str, Path]]:
    """The report's figures (caption, path)."""
    plot_dir.mkdir(parents=True, exist_ok=True)
    figs: list[tuple[str, Path]] = []
    err = _errors(r)
    if err:
        p = plot_dir / "error_time.png"
        draw(plots.plot_error_time, p, r.t_s, err, r.n_sats, r.n_vehicles, r.title)
        panels = "tall vehicles detected, " if r.n_vehicles is not None else ""
        figs.append((f"3D error over time, {panels}satellites used", p))
        p = plot_dir / "error_cdf.png"
        draw(plots.plot_error_cdf, p, err, r.title)
        figs.append(("Cumulative distribution of the 3D error", p))
    # trajectories in ENU about the run's origin (that of the TUM exports), else the first fix
    origin = r.origin_llh
    enu: dict[str, FloatArray] = {}
    for m, x in r.x_ecef_m.items():
        ok = np.all(np.isfinite(x), axis=1)
        if not np.any(ok):
            continue
        if origin is None:
            from fgnss.gnss.frames import ecef_to_geodetic

            origin = ecef_to_geodetic(x[ok][0])
        enu[m] = ecef_to_enu(x[ok], origin)
    if enu:
        truth_enu = None
        if r.truth_llh is not None and origin is not None:
            from fgnss.gnss.frames import geodetic_to_ecef

            t = r.truth_llh[np.all(np.isfinite(r.truth_llh[:, :2]), axis=1)].copy()
            t[~np.isfinite(t[:, 2]), 2] = origin[2]
            truth_enu = ecef_to_enu(geodetic_to_ecef(t), origin) if len(t) else None
        errs = None
        if err:
            errs = {m: err[m][np.all(np.isfinite(r.x_ecef_m[m]), axis=1)] for m in enu}
        p = plot_dir / "trajectory.png"
        draw(plots.plot_trajectory, p, enu, errs, truth_enu, r.title)
        figs.append(("Trajectories (ENU), fixes coloured by 3D error", p))
    dops = {m: d for m, d in r.dop.items() if m in ("wls-ef", "wls-ef-ne")} or dict(
        list(r.dop.items())[:3]
    )
    if dops:
        p = plot_dir / "dop.png"
        draw(plots.plot_dop, p, r.t_s, dops, r.title)
        cap = (
            "DOP before (wls-ef) and after (wls-ef-ne) the NLOS exclusion"
            if set(dops) == {"wls-ef", "wls-ef-ne"}
            else f"DOP of {', '.join(dops)}"
        )
        figs.append((cap, p))
    return figs


def build_blocks(r: ReportInputs, figs: list[tuple[str, Path]], out: Path) -> list[Block]:
    blocks: list[Block] = [
        ("h1", r.title),
        ("p", f"fgnss {__version__}; inputs: " + ", ".join(r.inputs)),
        *[("p", n) for n in r.notes],
    ]
    if r.metrics:
        n_truth = max(int(m.get("n_epochs", 0)) for m in r.metrics.values())
        blocks.append(("h2", f"Accuracy against the truth ({n_truth} epochs with truth)"))
        head, rows = metrics_rows(r.metrics)
        blocks.append(("table", (head, rows)))
        if r.paper_mae_m:
            cmp_rows = [
                [m, _fmt(r.metrics.get(m, {}).get("mae_3d_m"), ".2f"), f"{v:.2f}"]
                for m, v in r.paper_mae_m.items()
            ]
            blocks.append(("p", "Next to the paper (Wen, Zhang, Hsu, IEEE T-ITS 2019), MAE 3D:"))
            blocks.append(("table", (["method", "fgnss (m)", "paper (m)"], cmp_rows)))
    else:
        blocks.append(("p", "No truth given: no error figures."))
    blocks.append(("h2", "Epochs and statuses"))
    srows = []
    for m, st in r.status.items():
        c = Counter(str(s) for s in st)
        counts = ", ".join(f"{k} {v}" for k, v in c.most_common())
        srows.append([m, str(len(st)), f"{r.seconds.get(m, float('nan')):.2f}", counts])
    blocks.append(("table", (["method", "epochs", "time (s)", "statuses"], srows)))
    if r.online:
        blocks.append(("h2", "Online modes: latency and batch consistency"))
        orows = []
        for m, d in r.online.items():
            lat = d.get("latency_ms", {})
            b = "fgo-ne" if m.endswith("-ne") else "fgo"
            cb = d.get(f"causal_vs_{b}") or {}
            sb = d.get(f"smoothed_vs_{b}") or {}
            orows.append(
                [
                    m,
                    _fmt(lat.get("median"), ".2f"),
                    _fmt(lat.get("p99"), ".1f"),
                    _fmt(cb.get("median_m"), ".3f"),
                    _fmt(cb.get("p95_m"), ".3f"),
                    _fmt(sb.get("max_m"), ".4f"),
                ]
            )
        head = [
            "method",
            "update median (ms)",
            "p99 (ms)",
            "causal-batch median (m)",
            "p95 (m)",
            "smoothed-batch max (m)",
        ]
        blocks.append(("table", (head, orows)))
    blocks.append(("h2", "Figures"))
    for cap, p in figs:
        blocks.append(("img", (cap, p.relative_to(out))))
    return blocks


def render_md(blocks: list[Block]) -> str:
    lines: list[str] = []
    for kind, c in blocks:
        if kind == "h1":
            lines += [f"# {c}", ""]
        elif kind == "h2":
            lines += [f"## {c}", ""]
        elif kind == "p":
            lines += [str(c), ""]
        elif kind == "table":
            head, rows = c
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "---|" * len(head))
            lines += ["| " + " | ".join(row) + " |" for row in rows]
            lines.append("")
        elif kind == "img":
            cap, rel = c
            lines += [f"![{cap}]({rel.as_posix()})", "", f"*{cap}*", ""]
    return "\n".join(lines)


def render_html(blocks: list[Block], out: Path) -> str:
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>fgnss report</title><style>"
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
        "td:first-child,th:first-child{text-align:left}img{max-width:100%}"
        "figure{margin:1.5em 0}figcaption{color:#555;font-style:italic}</style></head><body>"
    ]
    for kind, c in blocks:
        if kind in ("h1", "h2"):
            parts.append(f"<{kind}>{html.escape(str(c))}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{html.escape(str(c))}</p>")
        elif kind == "table":
            head, rows = c
            parts.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head))
            for row in rows:
                parts.append("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in row))
            parts.append("</table>")
        elif kind == "img":
            cap, rel = c
            data = base64.b64encode((out / rel).read_bytes()).decode("ascii")
            parts.append(
                f"<figure><img src='data:image/png;base64,{data}' alt='{html.escape(cap)}'>"
                f"<figcaption>{html.escape(cap)}</figcaption></figure>"
            )
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_report(out: Path, r: ReportInputs) -> list[Path]:
    """plots/*.png, report.md and report.html in `out`; the skyplot and scan figures the
    pipeline already wrote to plots/ are included. Returns the figure paths."""
    try:
        figs = make_figures(r, out / "plots")
    finally:  # the figures drawn in the background (fgnss.io.figures), these and earlier
        wait_figures()
    for p in sorted((out / "plots").glob("skyplot_*.png")):
        figs.append(("Skyplot with the bus outlines; red: gated satellites", p))
    for p in sorted((out / "plots").glob("scan_*.png")):
        figs.append(("LiDAR scan with the detected tall vehicles", p))
    if (out / "plots" / "map_topdown.png").exists():  # map.enabled: written before the report
        figs.append(("The local map from above (height-coloured) with the trajectory",
                     out / "plots" / "map_topdown.png"))  # fmt: skip
    blocks = build_blocks(r, figs, out)
    write_text(out / "report.md", render_md(blocks))
    write_text(out / "report.html", render_html(blocks, out))
    return [p for _, p in figs]
