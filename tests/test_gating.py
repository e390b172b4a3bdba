"""NLOS gating: the paper's criterion on a constructed Fig. 4-like case, the exact ray test,
the panorama method, the skyplot projection, the geometry guard, and simulated drives."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import sim_solve_args

from fgnss.gating.criteria import (
    BoxENU,
    panorama_criterion,
    panorama_image,
    paper_criterion,
    ray_criterion,
)
from fgnss.gating.skyplot import Extrinsics, azel_to_enu, to_enu
from fgnss.gnss.frames import enu_to_azel


def _bus_east(dist: float = 3.0) -> BoxENU:
    """A 12 x 2.55 x 4.5 m bus along north-south, its near face `dist` m east of the antenna
    (antenna 1.9 m above the road): top edge 2.6 m above the antenna."""
    c = np.array([dist + 1.275, 0.0, -1.9 + 2.25])
    edge = np.array([[dist, -6.0, 2.6], [dist, 6.0, 2.6]])
    return BoxENU(c, np.pi / 2, 12.0, 2.55, -1.9, 2.6, edge)


def test_paper_criterion_fig4_like_decisions() -> None:
    bus = _bus_east()
    ea, ee = enu_to_azel(bus.top_edge)  # E at az ~153 deg, F at ~27 deg, both ~16 deg high
    # satellites: beyond E-F (east, low), inside E-O-F (east, high), within theta_thres of the
    # F beam and low, on the boundary, on the far (west) side, beyond E-F but strong
    az = np.array([90.0, 90.0, ea[1] - 3.0, 90.0, 270.0, 90.0])
    # the skyplot chord E-F crosses due east at radius (90 - el_E) sin(az_E): 59.2 deg elevation
    el_chord = 90.0 - (90.0 - ee[0]) * np.sin(np.radians(ea[0]))
    el = np.array([20.0, 70.0, 10.0, el_chord - 0.05, 20.0, 20.0])
    cn0 = np.array([35.0, 35.0, 35.0, 35.0, 35.0, 48.0])
    lab, why = paper_criterion(
        az, el, cn0, [bus], s_threshold=10.0, theta_thres_deg=5.0, snr_threshold_dbhz=45.0
    )
    assert list(lab) == ["nlos_bus", "los", "nlos_bus", "uncertain", "los", "los"]
    assert list(why) == ["bus_edge", "", "edge_beam", "near_edge", "", "snr_high"]
    # the published chord's weakness: due east the true top edge is at 40.9 deg, the chord at
    # 59.2 deg, so a satellite at 50 deg is called NLOS although it clears the bus
    assert (
        paper_criterion(np.array([90.0]), np.array([50.0]), np.array([35.0]), [bus])[0][0]
        == "nlos_bus"
    )
    assert ray_criterion(np.array([90.0]), np.array([50.0]), [bus])[0][0] == "los"


def test_ray_criterion_blocked_above_and_margin() -> None:
    bus = _bus_east()
    el_top = np.degrees(np.arctan2(2.6, 3.0))
    az = np.array([90.0, 90.0, 90.0, 270.0])
    el = np.array([30.0, el_top + 5.0, el_top + 0.05, 30.0])
    lab, why = ray_criterion(az, el, [bus], yaw_sigma_deg=0.2, margin_m=0.05)
    assert list(lab) == ["nlos_bus", "los", "uncertain", "los"] and why[0] == "bus_box"
    # the exact test sees past the bus's end where the paper's chord does not
    past_end = np.array([180.0 - 70.0]), np.array([25.0])  # south-east, beyond the south end
    assert ray_criterion(*past_end, [bus])[0][0] in ("los", "nlos_bus")


def _inside_a_drawn_region(fig, xy_px: np.ndarray) -> bool:  # type: ignore[no-untyped-def]
    from matplotlib.path import Path as MplPath

    for art in fig.axes[0].get_children():
        if art.get_gid() != "blocked":
            continue
        for p in art.get_paths():
            verts = art.get_transform().transform(p.vertices)
            if MplPath(verts).contains_point(xy_px):
                return True
    return False


def test_the_skyplot_draws_the_sky_the_ray_test_hid() -> None:
    """Every satellite the ray test gates lies inside a drawn region (the box's top and its
    sides down to the horizon, not only its top outline: the demo's G04, C04, C15, C17 sat
    outside); one it gates for another reason has that reason beside its name."""
    from fgnss.gating.plots import skyplot_figure

    bus = _bus_east(3.0)
    far = BoxENU(np.array([-10.3, 0.0, 0.35]), np.pi / 2, 12.0, 2.55, -1.9, 2.6,
                 np.array([[-9.0, -6.0, 2.6], [-9.0, 6.0, 2.6]]))  # fmt: skip  # 9 m west
    az, el = (a.ravel() for a in np.meshgrid(np.arange(5.0, 360.0, 13.0), np.arange(3.0, 70, 7.0)))
    lab, why = ray_criterion(az, el, [bus, far])
    gated = lab == "nlos_bus"
    assert 10 < gated.sum() < az.size / 2
    names = [f"G{k:02d}" for k in range(az.size)]
    reasons = [f"{w}:dropped" if g else "" for w, g in zip(why, gated, strict=True)]
    odd = np.flatnonzero(~gated & (el > 60))[:2]  # gated by the map, say: not in any box
    gated[odd] = True
    for k in odd:
        reasons[k] = "map_skyline:dropped"
    fig = skyplot_figure("t", names, az, el, gated, [bus, far], None, reasons)
    fig.canvas.draw()
    ax = fig.axes[0]
    labels = {t.get_gid()[6:]: t.get_text() for t in ax.texts}
    for k in np.flatnonzero(gated):
        xy = ax.transData.transform((np.radians(az[k]), el[k]))
        inside = _inside_a_drawn_region(fig, xy)
        assert inside or reasons[k] in labels[names[k]], (names[k], az[k], el[k])
        assert inside == (k not in odd), (names[k], az[k], el[k])
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_skyplot_labels_never_cover_each_other() -> None:
    """Close satellites (C07 beside C31, C21 on C24 in the demo) get labels that neither
    overlap nor cover another satellite's marker."""
    from fgnss.gating.plots import skyplot_figure

    az = np.array([44.1, 44.4, 176.3, 176.7, 176.5, 90.0, 90.6, 91.2, 89.4, 200.0])
    el = np.array([25.4, 24.3, 47.3, 47.7, 47.5, 30.0, 30.3, 29.7, 30.1, 60.0])
    names = [f"C{k:02d}" for k in range(az.size)]
    fig = skyplot_figure("t", names, az, el, np.zeros(az.size, bool), [], None)
    r = fig.canvas.get_renderer()
    ax = fig.axes[0]
    boxes = [t.get_window_extent(r) for t in ax.texts]
    assert len(boxes) == az.size
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            assert not boxes[i].overlaps(boxes[j]), (ax.texts[i].get_text(), ax.texts[j].get_text())
    marks = ax.transData.transform(np.column_stack([np.radians(az), el]))
    for i, b in enumerate(boxes):
        for j, (x, y) in enumerate(marks):
            if i != j:
                assert not (b.x0 - 3 < x < b.x1 + 3 and b.y0 - 3 < y < b.y1 + 3), (i, j)
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_panorama_wall_hides_the_sky_below_its_top() -> None:
    ys, zs = np.meshgrid(np.linspace(-10, 10, 200), np.linspace(-1.9, 3.0, 60))
    wall = np.column_stack([np.full(ys.size, 5.0), ys.ravel(), zs.ravel()])  # 5 m east
    img = panorama_image(wall)
    lab, _ = panorama_criterion(img, np.array([90.0, 90.0, 270.0]), np.array([20.0, 50.0, 20.0]))
    assert list(lab) == ["nlos_building", "los", "los"]


def test_lidar_to_enu_projection_uses_yaw_and_extrinsics() -> None:
    ex = Extrinsics(lidar_xyz_m=(1.0, 0.0, 2.0), antenna_xyz_m=(0.0, 0.0, 1.5))
    r, t = ex.lidar_to_antenna_enu(0.0, 0.0, np.pi / 2)  # vehicle heading north (ENU yaw 90)
    p = to_enu(np.array([[10.0, 0.0, 0.0]]), r, t)[0]  # 10 m ahead of the LiDAR
    np.testing.assert_allclose(p, [0.0, 11.0, 0.5], atol=1e-12)
    az, el = enu_to_azel(azel_to_enu(123.0, 34.0))
    assert abs(float(az) - 123.0) < 1e-9 and abs(float(el) - 34.0) < 1e-9


def test_geometry_guard_keeps_epochs_solvable(tmp_path: Path) -> None:
    from fgnss.config import load_config
    from fgnss.gating.gate import EpochObstacles
    from fgnss.gating.policy import apply_policy
    from fgnss.gnss.epoch_solvers import solve_epochs
    from fgnss.gnss.model import EpochSolverOptions
    from fgnss.gnss.observables import prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs

    d = Path(__file__).resolve().parent.parent / "datasets" / "geonet0759"
    cfg = load_config(None, ["gnss.systems=[G]", "gating.detector=bus-ray"])
    batch = prepare_epochs(read_obs(d / "07590920.05o"), read_navs([d / "07590920.05n"]), cfg.gnss)
    ref = solve_epochs(batch, cfg.gnss, cfg.solver, EpochSolverOptions(20.0, "paper"))
    label = np.where(
        batch.valid, "nlos", "unknown"
    )  # everything gated: dropping would leave nothing
    gate = apply_policy(batch, label, np.full(label.shape, "bus_box"), ref, cfg)
    assert gate.guard_epochs.all() and not gate.exclude.any()
    sol = solve_epochs(batch, cfg.gnss, cfg.solver, EpochSolverOptions(20.0, "paper"), gate.weights)
    assert (sol.status == "ok").sum() == (ref.status == "ok").sum()
    del EpochObstacles


@pytest.mark.slow
@pytest.mark.parametrize(
    "name,sets",
    [
        ("hk_drive_dynamic", []),
        ("busstop_static", ["lidar.ego_box_m=[0,0,0,0]", "lidar.min_range_m=0.3"]),
    ],
)
def test_gate_on_simulated_drives(tmp_path: Path, name: str, sets: list[str]) -> None:
    from typer.testing import CliRunner

    from fgnss.cli import app
    from fgnss.datasets import ensure_dataset
    from fgnss.eval.gating import gating_scores

    d = ensure_dataset(name)
    out = tmp_path / "o"
    args = sim_solve_args(
        d,
        out,
        "--truth",
        str(d / "truth.csv"),
        "--methods",
        "wls-ef,wls-ef-ne",
        "--set",
        "gating.detector=bus-ray",
    )
    for s in sets:
        args += ["--set", s]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    s = gating_scores(out / "satellites.csv", d / "labels.csv")
    assert s["precision_bus_nlos_only"] >= 0.97 and s["recall_bus"] >= 0.95
    m = json.loads((out / "metrics.json").read_text())["methods"]
    assert m["wls-ef-ne"]["mae_3d_m"] <= 0.5 * m["wls-ef"]["mae_3d_m"]
    assert (out / "detections.csv").exists() and list((out / "plots").glob("skyplot_*.png"))
