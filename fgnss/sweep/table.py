"""The sweep's table (one row per drive × setting × method) and its report page: each metric
against each swept setting per drive, the best setting per drive and overall."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fgnss.sweep.manifest import Manifest, direction


@dataclass
class SweepResult:
    records: list[dict[str, Any]]
    table: Any  # pandas DataFrame: one row per drive x setting x method
    out: Path
    skipped: int
    wall_s: float


LEAD = ["drive", "setting_id"]
TAIL = ["method", "status", "error", "wall_s", "n_epochs", "n_fixes"]


def _cell(v: Any) -> Any:
    """A swept value as a table cell: scalars as they are, lists and maps as JSON."""
    return v if isinstance(v, str | int | float | bool) or v is None else json.dumps(v)


def build_table(records: list[dict[str, Any]], swept_keys: list[str]) -> Any:
    """A pandas DataFrame: drive, setting_id, one column per swept key (named as the key),
    method, status (ok / no_fix / failed), error, wall_s (the whole run), n_epochs, n_fixes
    and every metric of metrics.json under its own name."""
    import pandas as pd

    rows: list[dict[str, Any]] = []
    for r in records:
        for m in r["methods"]:
            row: dict[str, Any] = {"drive": r["drive"], "setting_id": r["setting_id"]}
            row.update({k: _cell(r["swept"].get(k)) for k in swept_keys})
            n_fix = r["n_fixes"].get(m, 0)
            status = r["status"] if r["status"] != "ok" or n_fix else "no_fix"
            row.update(
                method=m, status=status, error=r["error"], wall_s=r["wall_s"],
                n_epochs=r["n_epochs"], n_fixes=n_fix,
            )  # fmt: skip
            row.update(r["metrics"].get(m, {}))
            rows.append(row)
    cols = LEAD + swept_keys + TAIL
    df = pd.DataFrame(rows)
    if df.empty:
        return pd.DataFrame(columns=cols)
    extra = [c for c in df.columns if c not in cols]
    df = df[cols + extra]
    for k in swept_keys:  # one type per column (Parquet): mixed ones as text
        kinds = {type(v) for v in df[k] if v is not None}
        if len(kinds) > 1 and not kinds <= {int, float}:
            df[k] = df[k].map(lambda v: None if v is None else str(v))
    return df


def best_settings(df: Any, metric: str) -> tuple[Any, Any]:
    """(per drive and method: the setting with the best `metric`; per method: the setting
    with the best mean rank over the drives, with the metric's mean there). Runs without
    the metric rank last."""
    import pandas as pd

    if df.empty or metric not in df:
        return pd.DataFrame(), pd.DataFrame()
    asc = direction(metric) == "min"
    d = df[["drive", "setting_id", "method", metric]].copy()
    d[metric] = pd.to_numeric(d[metric], errors="coerce")
    per_drive = (
        d.dropna(subset=[metric])
        .sort_values(metric, ascending=asc, kind="stable")
        .groupby(["drive", "method"], sort=True)
        .head(1)
        .sort_values(["drive", "method"])
    )
    rows = []
    for meth, g in d.groupby("method", sort=True):
        grid = g.pivot_table(index="setting_id", columns="drive", values=metric, dropna=False)
        grid = grid.reindex(g["setting_id"].unique())  # every setting, run or not, on each drive
        ranks = grid.rank(ascending=asc, na_option="bottom")  # failed or missing: last
        for sid in grid.index:
            vals = grid.loc[sid]
            rows.append({
                "method": meth, "setting_id": sid, "mean_rank": float(ranks.loc[sid].mean()),
                "mean_metric": float(vals.mean()), "drives": int(vals.notna().sum()),
            })  # fmt: skip
    overall = pd.DataFrame(rows).sort_values(  # ties: the manifest's order
        ["method", "mean_rank", "mean_metric"], ascending=[True, True, asc], kind="stable"
    )
    overall = overall.groupby("method", sort=True).head(1)
    return per_drive.reset_index(drop=True), overall.reset_index(drop=True)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if not np.isfinite(v) else f"{v:.3f}"
    return str(v)


def _plot_key(path: Path, df: Any, drive: str, key: str, metrics: list[str]) -> bool:
    """Each metric against the values of `key` on one drive: a line per method, the median
    over the other swept keys with their min-max as a band. False if nothing to draw."""
    import pandas as pd

    from fgnss.eval.plots import _colour, _plt
    from fgnss.io.results import save_figure

    sub = df[(df["drive"] == drive) & (df["status"] == "ok")]
    metrics = [
        m for m in metrics if m in sub and pd.to_numeric(sub[m], errors="coerce").notna().any()
    ]
    if sub.empty or not metrics:
        return False
    values = list(dict.fromkeys(sub[key].tolist()))
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    xs = sorted(values) if numeric else values
    plt = _plt()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        for i, (meth, g) in enumerate(sub.groupby("method", sort=False)):
            y = pd.to_numeric(g[metric], errors="coerce")
            stats = [y[g[key] == x].agg(["median", "min", "max"]) for x in xs]
            pos = xs if numeric else list(range(len(xs)))
            med = [s["median"] for s in stats]
            ax.plot(pos, med, "o-", color=_colour(i), label=meth)
            ax.fill_between(pos, [s["min"] for s in stats], [s["max"] for s in stats],
                            color=_colour(i), alpha=0.15)  # fmt: skip
        if not numeric:
            ax.set_xticks(range(len(xs)), [str(x) for x in xs], rotation=30, ha="right")
        ax.set_xlabel(key)
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{drive}: against {key}")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True


def write_sweep_report(out: Path, res: SweepResult, m: Manifest) -> None:
    """report.md and report.html (figures embedded) and plots/ in the sweep folder."""
    from fgnss.eval.report import render_html, render_md
    from fgnss.io.results import write_text

    df = res.table
    n_runs = len(res.records)
    failed = [r for r in res.records if r["status"] != "ok"]
    blocks: list[tuple[str, Any]] = [("h1", "fgnss sweep")]
    blocks.append((
        "p",
        f"{n_runs} runs ({len(m.drives)} drives × {n_runs // max(len(m.drives), 1)} settings), "
        f"{len(failed)} failed, {res.skipped} finished before; {res.wall_s:.1f} s wall. "
        f"Table: results.csv / results.parquet. Best = {direction(m.metric)} {m.metric}.",
    ))  # fmt: skip
    per_drive, overall = best_settings(df, m.metric)
    if not per_drive.empty:
        blocks += [("h2", f"Best setting per drive ({m.metric})")]
        head = ["drive", "method", "setting", m.metric]
        rows = [[r.drive, r.method, r.setting_id, _fmt(getattr(r, m.metric))]
                for r in per_drive.itertuples()]  # fmt: skip
        blocks.append(("table", (head, rows)))
    if not overall.empty:
        blocks += [("h2", "Best setting overall (mean rank over the drives)")]
        head = ["method", "setting", "mean rank", f"mean {m.metric}", "drives"]
        rows = [[r.method, r.setting_id, f"{r.mean_rank:.2f}", _fmt(r.mean_metric),
                 str(r.drives)] for r in overall.itertuples()]  # fmt: skip
        blocks.append(("table", (head, rows)))
    if failed:
        blocks += [("h2", "Failed runs")]
        rows = [[r["drive"], r["setting_id"], r["error"][:200]] for r in failed]
        blocks.append(("table", (["drive", "setting", "error"], rows)))
    shown = [k for k in df.columns if k in m.grid or any(k in s for s in m.settings)]
    figs: list[tuple[str, Path]] = []
    for drive in dict.fromkeys(df["drive"].tolist() if not df.empty else []):
        for key in shown:
            p = out / "plots" / f"{drive}_{key.replace('.', '_')}.png"
            if _plot_key(p, df, drive, key, m.report_metrics):
                figs.append((f"{drive}: {', '.join(m.report_metrics)} against {key}", p))
    if figs:
        blocks.append(("h2", "Metrics against each swept setting"))
        blocks += [("img", (cap, p.relative_to(out))) for cap, p in figs]
    write_text(out / "report.md", render_md(blocks))
    write_text(out / "report.html", render_html(blocks, out))
