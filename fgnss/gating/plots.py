"""Skyplot of one epoch (as the paper's Figs. 4/6/9): satellites used / excluded with PRNs and
the obstacles' outlines and top edges E-F."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.gating.criteria import BoxENU, box_corners
from fgnss.gating.skyline import Skyline
from fgnss.gnss.frames import enu_to_azel


def _box_outline_azel(
    b: BoxENU, n: int = 24
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Azimuth/elevation along the top outline of the box (sampled edges)."""
    corners = box_corners(b)
    t = np.linspace(0, 1, n)[:, None]
    pts = [p0 + t * (p1 - p0) for p0, p1 in itertools.pairwise([*corners, corners[0]])]
    return enu_to_azel(np.concatenate(pts))


def plot_skyplot(
    path: Path,
    title: str,
    names: list[str],
    az_deg: npt.NDArray[np.float64],
    el_deg: npt.NDArray[np.float64],
    excluded: npt.NDArray[np.bool_],
    boxes: list[BoxENU],
    skyline: Skyline | None = None,
) -> None:
    """One epoch's skyplot; with the map gate's `skyline`, the static scene's top as seen
    (grey) and the sky up to a facade's raised top, or behind a near vehicle (light blue),
    where C/N0 decides."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6, 6), dpi=110)
    ax: Any = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)
    ax.set_rlim(90, 0)
    if skyline is not None:
        th = np.radians(
            (np.arange(skyline.el_deg.size + 1) % skyline.el_deg.size) * skyline.bin_deg
        )
        seen = np.clip(np.r_[skyline.el_deg, skyline.el_deg[:1]], 0.0, 90.0)
        up = np.clip(np.r_[skyline.raised_deg, skyline.raised_deg[:1]], 0.0, 90.0)
        ax.fill_between(th, 0.0, seen, color="0.55", alpha=0.35, lw=0)
        ax.fill_between(th, seen, up, where=up > seen, color="tab:blue", alpha=0.12, lw=0)
    for b in boxes:
        a, e = _box_outline_azel(b)
        ax.fill(np.radians(a), e, color="tab:orange", alpha=0.25)
        t = np.linspace(0.0, 1.0, 40)[:, None]
        ea, ee = enu_to_azel(b.top_edge[0] + t * (b.top_edge[1] - b.top_edge[0]))  # the true curve
        ax.plot(np.radians(ea), ee, color="k", lw=2)
    for nm, a, e, x in zip(names, az_deg, el_deg, excluded, strict=True):
        if not np.isfinite(e):
            continue
        ax.plot(np.radians(a), e, "o", color="tab:red" if x else "tab:green", ms=7)
        ax.annotate(nm, (np.radians(a), e), fontsize=7, xytext=(4, 4), textcoords="offset points")
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles: list[Any] = [
        Line2D([], [], marker="o", ls="", color="tab:green", label="used"),
        Line2D([], [], marker="o", ls="", color="tab:red", label="gated (NLOS)"),
    ]
    if skyline is not None:
        handles += [
            Patch(color="0.55", alpha=0.35, label="map skyline (seen)"),
            Patch(color="tab:blue", alpha=0.12, label="unseen facade top (C/N0 decides)"),
        ]
    if boxes:
        handles += [
            Patch(color="tab:orange", alpha=0.25, label="vehicle (bus) outline"),
            Line2D([], [], color="k", lw=2, label="top edge E-F"),
        ]
    ax.legend(handles=handles, loc="lower left", bbox_to_anchor=(-0.12, -0.12), fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
