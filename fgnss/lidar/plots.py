"""Top-down plot of a scan with its clusters and detected vehicles (for reports)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.lidar.detect import ScanResult


def plot_scan(
    path: Path,
    points: npt.NDArray[Any],
    result: ScanResult,
    title: str = "",
    extent_m: float = 40.0,
) -> None:
    """Bird's-eye view: points (grey), cluster centres (dots), vehicle boxes and top edges E-F."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x, y = np.asarray(points["x"]), np.asarray(points["y"])
    keep = np.isfinite(x) & np.isfinite(y) & (np.abs(x) < extent_m) & (np.abs(y) < extent_m)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.scatter(x[keep], y[keep], s=0.2, c="0.6", linewidths=0)
    for c in result.clusters:
        ax.plot(*c["xy"], ".", color="tab:blue" if not c.get("bus") else "tab:red", ms=3)
    for o in result.obstacles:
        poly = np.vstack([o.corners_xy(), o.corners_xy()[:1]])
        ax.plot(poly[:, 0], poly[:, 1], color="tab:orange" if o.predicted else "tab:red", lw=1.5)
        ax.plot(o.top_edge_m[:, 0], o.top_edge_m[:, 1], color="k", lw=2.5)
        ax.annotate(
            f"{o.cls} {o.height_m:.1f} m",
            (float(o.center_m[0]), float(o.center_m[1])),
            fontsize=7,
            ha="center",
        )
    ax.plot(0, 0, "k^", ms=8)
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m, extent_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(title or f"{len(result.obstacles)} tall vehicles, {result.n_clusters} clusters")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
