"""Report figures (matplotlib, Agg): error vs time with the bus-detection and satellite
panels (the paper's Figs. 7 and 10), error CDFs, the trajectory on an ENU map coloured by
error, and DOP before and after exclusion. Inputs are arrays; each function writes one PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.io.results import save_figure

FloatArray = npt.NDArray[np.float64]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fixed_margins(
    fig: Any,
    left_in: float = 0.8,
    right_in: float = 0.25,
    bottom_in: float = 0.55,
    top_in: float = 0.4,
    hspace: float = 0.12,
    wspace: float = 0.2,
) -> None:
    """Margins in inches around the axes, room for the labels these figures carry: what
    `fig.tight_layout()` would find, without the extra draw it costs (~0.1 s a figure,
    half of drawing one; the report's figures are on the run's critical path)."""
    w_in, h_in = fig.get_size_inches()
    fig.subplots_adjust(left=left_in / w_in, right=1 - right_in / w_in, bottom=bottom_in / h_in,
                        top=1 - top_in / h_in, hspace=hspace, wspace=wspace)  # fmt: skip


def _colour(i: int) -> Any:
    return _plt().get_cmap("tab10")(i % 10)


def plot_error_time(
    path: Path,
    t_s: FloatArray,
    err_3d_m: dict[str, FloatArray],
    n_sats: dict[str, npt.NDArray[np.int64]],
    n_vehicles: npt.NDArray[np.int64] | None,
    title: str,
) -> None:
    """3D error per method over time; below it the tall vehicles detected per epoch (when a
    LiDAR was used) and the satellites each method used."""
    plt = _plt()
    n_panels = 3 if n_vehicles is not None else 2
    ratios = [3, 1, 1.4] if n_vehicles is not None else [3, 1.4]
    fig, axes = plt.subplots(
        n_panels, 1, sharex=True, figsize=(10, 7), dpi=100, gridspec_kw={"height_ratios": ratios}
    )
    ax = axes[0]
    for i, (m, e) in enumerate(err_3d_m.items()):
        ax.plot(t_s, e, lw=0.9, color=_colour(i), label=m)
    ax.set_ylabel("3D error (m)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=min(4, max(1, len(err_3d_m))))
    ax.set_title(title, fontsize=10)
    k = 1
    if n_vehicles is not None:
        axes[1].fill_between(t_s, n_vehicles, step="mid", color="tab:orange", alpha=0.6)
        axes[1].set_ylabel("buses\ndetected")
        axes[1].grid(alpha=0.3)
        k = 2
    for i, (m, n) in enumerate(n_sats.items()):
        axes[k].step(t_s, n, where="mid", lw=0.9, color=_colour(i), label=m)
    axes[k].set_ylabel("satellites\nused")
    axes[k].set_xlabel("time since start (s)")
    axes[k].grid(alpha=0.3)
    fixed_margins(fig, left_in=0.9, hspace=0.08)
    save_figure(fig, path)
    plt.close(fig)


def plot_error_cdf(path: Path, err_3d_m: dict[str, FloatArray], title: str) -> None:
    """Empirical CDF of the 3D error per method (solved epochs with truth)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    for i, (m, e) in enumerate(err_3d_m.items()):
        v = np.sort(e[np.isfinite(e)])
        if v.size:
            ax.plot(v, np.arange(1, v.size + 1) / v.size * 100, color=_colour(i), label=m)
    for x in (5, 10, 15):
        ax.axvline(x, color="0.6", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("3D error (m)")
    ax.set_ylabel("epochs (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fixed_margins(fig, left_in=0.75)
    save_figure(fig, path)
    plt.close(fig)


def plot_trajectory(
    path: Path,
    enu_m: dict[str, FloatArray],
    err_3d_m: dict[str, FloatArray] | None,
    truth_enu_m: FloatArray | None,
    title: str,
) -> None:
    """East-north map per method (one panel each), fixes coloured by their 3D error on one
    shared scale, the truth as a grey line."""
    plt = _plt()
    n = len(enu_m)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), dpi=100, squeeze=False)
    fixed_margins(fig, left_in=0.85, right_in=0.1, top_in=0.7, hspace=0.35, wspace=0.45)
    norm = LogNorm(vmin=0.3, vmax=100.0)  # errors from decimetres to 100 m on one scale
    sc = None
    for ax, (m, p) in zip(axes.ravel(), enu_m.items(), strict=False):
        if truth_enu_m is not None:
            ax.plot(truth_enu_m[:, 0], truth_enu_m[:, 1], color="0.5", lw=1.2, label="truth")
        c = None if not err_3d_m else err_3d_m.get(m)
        if c is None:
            ax.plot(p[:, 0], p[:, 1], ".", ms=2)
        else:
            c = np.clip(c, 0.3, 100.0)
            sc = ax.scatter(p[:, 0], p[:, 1], c=c, s=5, cmap="turbo", norm=norm)
        ax.set_title(m, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    if sc is not None:
        fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.8, label="3D error (m)")
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)
    plt.close(fig)


def plot_dop(path: Path, t_s: FloatArray, dops: dict[str, FloatArray], title: str) -> None:
    """HDOP and PDOP over time per method: with `wls-ef` and `wls-ef-ne`, the geometry
    before and after the NLOS exclusion."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(10, 5), dpi=100)
    for i, (m, d) in enumerate(dops.items()):
        axes[0].plot(t_s, d[:, 2], lw=0.9, color=_colour(i), label=m)
        axes[1].plot(t_s, d[:, 1], lw=0.9, color=_colour(i), label=m)
    axes[0].set_ylabel("HDOP")
    axes[1].set_ylabel("PDOP")
    axes[1].set_xlabel("time since start (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_title(title, fontsize=10)
    fixed_margins(fig, hspace=0.08)
    save_figure(fig, path)
    plt.close(fig)


def plot_map_topdown(
    path: Path, xyz_m: npt.NDArray[Any], track_m: npt.NDArray[Any], title: str = ""
) -> None:
    """The local map from above (ENU, points coloured by height) with the trajectory."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 7), dpi=110)
    if len(xyz_m):
        z = xyz_m[:, 2]
        lo, hi = np.percentile(z, [2, 98])
        sc = ax.scatter(xyz_m[:, 0], xyz_m[:, 1], s=0.3, c=z, cmap="viridis", vmin=lo, vmax=hi,
                        linewidths=0)  # fmt: skip
        fig.colorbar(sc, ax=ax, shrink=0.8, label="height (m, ENU up)")
    if len(track_m):
        ax.plot(track_m[:, 0], track_m[:, 1], "r-", lw=1.2, label="trajectory")
        ax.plot(track_m[-1, 0], track_m[-1, 1], "r^", ms=7)
        ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
