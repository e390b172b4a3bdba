"""Skyplot of one epoch (as the paper's Figs. 4/6/9): satellites used / gated with PRNs, and
what the gate saw: the vehicles' boxes as the ray test sees them, the map's skyline, the top
edges E-F."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.gating.criteria import BoxENU, ray_hits
from fgnss.gating.skyline import Skyline
from fgnss.gating.skyplot import azel_to_enu
from fgnss.gnss.frames import enu_to_azel

FloatArray = npt.NDArray[np.float64]


AZ_STEP_DEG = 0.5  # the drawn ray-test region: azimuth columns
EL_STEP_DEG = 0.25  # and elevation samples per column


def ray_region(
    b: BoxENU, az_step_deg: float = AZ_STEP_DEG, el_step_deg: float = EL_STEP_DEG
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The sky a box hides as the ray test (`ray_hits`) sees it: per azimuth column (deg) the
    lowest and highest elevation (deg, from the horizon) whose ray from the antenna hits the
    box (its top and its sides), NaN where no ray does. A box seen from outside hides one
    elevation interval per azimuth."""
    az = np.arange(0.0, 360.0 + 1e-9, az_step_deg)
    el = np.arange(0.0, 90.0 + 1e-9, el_step_deg)
    aa, ee = np.meshgrid(az, el)  # (n_el, n_az)
    hit = ray_hits(azel_to_enu(aa.ravel(), ee.ravel()), [b])[:, 0].reshape(aa.shape)
    any_hit = hit.any(axis=0)
    lo = np.where(any_hit, el[np.argmax(hit, axis=0)], np.nan)
    hi = np.where(any_hit, el[el.size - 1 - np.argmax(hit[::-1], axis=0)], np.nan)
    return az, lo, hi


def _inside_drawn(
    az_deg: float, el_deg: float, regions: list[tuple[FloatArray, FloatArray, FloatArray]],
    skyline: Skyline | None,
) -> bool:  # fmt: skip
    """Whether (az, el) lies in a drawn box region or under the drawn skyline (its top where
    raised), to within the drawing's sampling."""
    for az, lo, hi in regions:
        k = round(az_deg / AZ_STEP_DEG) % (az.size - 1)
        if np.isfinite(lo[k]) and lo[k] - EL_STEP_DEG <= el_deg <= hi[k] + EL_STEP_DEG:
            return True
    if skyline is not None:
        k = int(np.floor(az_deg / skyline.bin_deg)) % skyline.el_deg.size
        return bool(el_deg <= max(skyline.el_deg[k], skyline.raised_deg[k]))
    return False


def place_labels(
    xy_px: FloatArray, size_px: FloatArray, gap_px: float = 5.0, marker_px: float = 5.0
) -> FloatArray:
    """Lower-left corners (px, relative to each point) for labels of sizes `size_px` (n, 2)
    at points `xy_px` (n, 2) so that no label covers another or another point's marker:
    each, in turn, takes the first free place of 8 directions at growing distances (the
    least covered one when none is free)."""
    n = xy_px.shape[0]
    placed: list[FloatArray] = []  # boxes (x0, y0, x1, y1)
    marks = np.column_stack([xy_px - marker_px, xy_px + marker_px])
    out = np.zeros((n, 2))
    dirs = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)]
    for i in range(n):
        w, h = size_px[i]
        best, best_cover = np.zeros(2), np.inf
        for r in (gap_px, 2.5 * gap_px, 4.5 * gap_px, 7.0 * gap_px):
            for dx, dy in dirs:
                ox = r * dx if dx > 0 else -r * -dx - w if dx < 0 else -w / 2
                oy = r * dy if dy > 0 else -r * -dy - h if dy < 0 else -h / 2
                x0, y0 = xy_px[i, 0] + ox, xy_px[i, 1] + oy
                box = np.array([x0, y0, x0 + w, y0 + h])
                others = np.concatenate([np.array(placed).reshape(-1, 4), marks])
                ix = np.clip(
                    np.minimum(box[2], others[:, 2]) - np.maximum(box[0], others[:, 0]), 0, None
                )
                iy = np.clip(
                    np.minimum(box[3], others[:, 3]) - np.maximum(box[1], others[:, 1]), 0, None
                )
                cover = float((ix * iy).sum())
                if cover < best_cover:
                    best, best_cover = np.array([ox, oy]), cover
                if cover == 0.0:
                    break
            if best_cover == 0.0:
                break
        out[i] = best
        placed.append(np.r_[xy_px[i] + best, xy_px[i] + best + size_px[i]])
    return out


def plot_skyplot(
    path: Path,
    title: str,
    names: list[str],
    az_deg: FloatArray,
    el_deg: FloatArray,
    excluded: npt.NDArray[np.bool_],
    boxes: list[BoxENU],
    skyline: Skyline | None = None,
    reasons: list[str] | None = None,
) -> None:
    """One epoch's skyplot (`skyplot_figure`) written to `path`."""
    import matplotlib.pyplot as plt

    fig = skyplot_figure(title, names, az_deg, el_deg, excluded, boxes, skyline, reasons)
    fig.savefig(path)
    plt.close(fig)


def skyplot_figure(
    title: str,
    names: list[str],
    az_deg: FloatArray,
    el_deg: FloatArray,
    excluded: npt.NDArray[np.bool_],
    boxes: list[BoxENU],
    skyline: Skyline | None = None,
    reasons: list[str] | None = None,
) -> Any:
    """One epoch's skyplot: what the gate used, drawn as it used it: each box's sky as the
    ray test sees it (its top and its sides, down to the horizon), the map's skyline per
    azimuth bin (grey; light blue up to a facade's raised top, where C/N0 decides), the top
    edges E-F (the paper's criterion). A gated satellite outside all of these has its
    `reasons` entry written beside its name; labels are placed so that none covers another.
    Artists: regions gid `blocked`, satellites `sat:<name>`, labels `label:<name>`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6, 6), dpi=110)
    ax: Any = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)
    ax.set_rlim(90, 0)
    if skyline is not None:  # a step per bin, as Skyline.at reads it
        n = skyline.el_deg.size
        edges = np.arange(n + 1) * skyline.bin_deg
        th = np.radians(np.repeat(edges, 2)[1:-1])
        seen = np.clip(np.repeat(skyline.el_deg, 2), 0.0, 90.0)
        up = np.clip(np.repeat(np.maximum(skyline.raised_deg, skyline.el_deg), 2), 0.0, 90.0)
        ax.fill_between(th, 0.0, seen, color="0.55", alpha=0.35, lw=0).set_gid("blocked")
        ax.fill_between(th, seen, up, where=up > seen, color="tab:blue", alpha=0.12,
                        lw=0).set_gid("blocked")  # fmt: skip
    regions = [ray_region(b) for b in boxes]
    for b, (az, lo, hi) in zip(boxes, regions, strict=True):
        has = np.isfinite(lo)
        ax.fill_between(np.radians(az), np.where(has, lo, 0.0), np.where(has, hi, 0.0), where=has,
                        color="tab:orange", alpha=0.3, lw=0).set_gid("blocked")  # fmt: skip
        t = np.linspace(0.0, 1.0, 40)[:, None]
        ea, ee = enu_to_azel(b.top_edge[0] + t * (b.top_edge[1] - b.top_edge[0]))  # the true curve
        ax.plot(np.radians(ea), ee, color="k", lw=2)
    shown = [i for i in range(len(names)) if np.isfinite(el_deg[i])]
    texts = []
    for i in shown:
        x = bool(excluded[i])
        ax.plot(np.radians(az_deg[i]), el_deg[i], "o", color="tab:red" if x else "tab:green",
                ms=7, gid=f"sat:{names[i]}")  # fmt: skip
        text = names[i]
        why = reasons[i] if reasons is not None else ""
        if x and why and not _inside_drawn(az_deg[i], el_deg[i], regions, skyline):
            text += f" ({why})"
        texts.append(ax.annotate(text, (np.radians(az_deg[i]), el_deg[i]), fontsize=7,
                                 xytext=(0, 0), textcoords="offset points",
                                 color="tab:red" if text != names[i] else "k",
                                 gid=f"label:{names[i]}"))  # fmt: skip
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
            Patch(color="tab:orange", alpha=0.3, label="vehicle (3D box, as the ray test sees it)"),
            Line2D([], [], color="k", lw=2, label="top edge E-F"),
        ]
    ax.legend(handles=handles, loc="lower left", bbox_to_anchor=(-0.12, -0.12), fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    if texts:
        r = fig.canvas.get_renderer()  # type: ignore[attr-defined]  # Agg's
        xy = np.array([ax.transData.transform((np.radians(az_deg[i]), el_deg[i])) for i in shown])
        size = np.array([[(e := t.get_window_extent(r)).width, e.height] for t in texts])
        pt = 72.0 / fig.dpi
        for t, off in zip(texts, place_labels(xy, size), strict=True):
            t.xyann = (off[0] * pt, off[1] * pt)
    return fig
