"""The map gate (issue 16): the skyline of a known scene, the facade-bus test, and the gate on
the simulated narrow canyon against the simulator's labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fgnss.gating.skyline import skyline, skyline_criterion
from fgnss.lidar.detect import Obstacle
from fgnss.stages.mapstage import facade_above, facade_in_line


def _wall(x_m: float, top_m: float, y_half_m: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """A facade plane x = x_m (ENU at the antenna, m) seen from -1.9 m up to `top_m`, its
    highest row seen at the top beam (cut)."""
    ys, zs = np.meshgrid(np.arange(-y_half_m, y_half_m, 0.2), np.arange(-1.9, top_m + 1e-9, 0.2))
    p = np.column_stack([np.full(ys.size, x_m), ys.ravel(), zs.ravel()])
    return p, p[:, 2] >= p[:, 2].max() - 1e-6


def test_skyline_of_a_wall_ray_band_and_cn0() -> None:
    p, cut = _wall(10.0, 3.0)
    top = float(p[:, 2].max())  # 2.9 m
    sky = skyline(p, cut, cell_m=0.5, extension_m=20.0, bin_deg=0.5, max_range_m=60.0)
    seen = np.degrees(np.arctan2(top, 10.0))  # 16.2 deg due east
    raised = np.degrees(np.arctan2(top + 20.0, 10.0))  # 66.4 deg
    assert sky.at(np.array([90.0]))[0] == pytest.approx(seen, abs=0.3)
    assert sky.raised_deg[int(90 / 0.5)] == pytest.approx(raised, abs=0.5)
    assert sky.at(np.array([270.0]))[0] == -90.0  # nothing to the west
    # east: under the seen top, at it, in the unknown band (weak / strong C/N0), above it;
    # west: open sky (with the band they set the line-of-sight C/N0 level: 40 + 12 sin(el))
    az = np.array([90.0, 90.0, 90.0, 90.0, 90.0, 270.0, 270.0, 270.0])
    el = np.array([8.0, seen, 40.0, 45.0, 80.0, 30.0, 50.0, 70.0])
    los_level = 40.0 + 12.0 * np.sin(np.radians(el))
    cn0 = los_level + np.array([0.0, 0.0, -8.0, -1.0, 0.0, 0.0, 0.5, -0.5])
    lab, why = skyline_criterion(az, el, cn0, sky, 0.2, 0.3, 1.0, 12.0, 5.0)
    assert list(lab) == [
        "nlos_building", "uncertain", "nlos_building", "los", "los", "los", "los", "los",
    ]  # fmt: skip
    assert list(why[:4]) == ["map_ray", "map_margin", "map_facade", "facade_cn0_los"]
    # fewer than three satellites the map leaves unblocked: no level, the band is uncertain
    lab1, why1 = skyline_criterion(az[:4], el[:4], cn0[:4], sky)
    assert lab1[2] == "uncertain" and why1[2] == "map_facade"


def test_a_cut_pole_is_not_raised_a_facade_is() -> None:
    # a 0.3 m pole 20 m north, seen up to its cut top: narrower than the opening, not raised
    zs = np.arange(-1.9, 3.8, 0.1)
    pole = np.column_stack([np.zeros(zs.size), np.full(zs.size, 20.0), zs])
    sky = skyline(pole, pole[:, 2] >= zs[-1] - 1e-6, extension_m=20.0)
    b = int(0 / 0.5)
    assert sky.raised_deg[b] == pytest.approx(sky.el_deg[b])
    wall, cut = _wall(20.0, 3.8, 5.0)
    assert skyline(wall, cut, extension_m=20.0).raised_deg[int(90 / 0.5)] > 45.0


def _bus(x: float, y: float) -> Obstacle:
    return Obstacle(
        center_m=np.array([x, y, 0.35]), yaw_rad=0.0, length_m=12.0, width_m=2.55,
        height_m=4.4, base_z_m=-1.85, observed_height_m=2.5, n_points=500, spread_m=10.0,
        cls="double_decker", score=1.0,
        top_edge_m=np.zeros((2, 3)),
    )  # fmt: skip


def test_a_facade_top_cut_in_every_other_column_is_raised_whole() -> None:
    """Along a facade at 1 Hz the top beam's returns land in every second or third column and
    the next beam down tops the others: the top still counts as cut along the facade (it
    was raised only in runs narrower than a pole); a low roof seen with sky above it is
    not raised, nor a lower ledge beside a cut top."""
    p, _ = _wall(10.0, 3.0, y_half_m=5.0)
    col = np.floor(p[:, 1] / 0.5).astype(int)
    top = p[:, 2] >= p[:, 2].max() - 1e-6
    keep = ~top | (col % 3 == 0)  # two columns in three: the top row missing...
    p, cut = p[keep], top[keep]  # ...their highest point is the row below, not cut
    sky = skyline(p, cut, extension_m=20.0)
    east = np.arange(int(80 / 0.5), int(100 / 0.5))  # az 80-100: the wall's middle
    assert np.all(sky.raised_deg[east] > 60.0)
    roof, _ = _wall(10.0, 3.0, y_half_m=5.0)
    low = skyline(roof, np.zeros(len(roof), bool), extension_m=20.0)
    assert np.all(low.raised_deg[east] == low.el_deg[east])
    # a cut top 2 m above its neighbours does not lend its cut to them
    hi, hi_cut = _wall(10.0, 5.0, y_half_m=0.4)
    lo, _ = _wall(10.0, 3.0, y_half_m=5.0)
    side = np.abs(lo[:, 1]) > 1.5
    mixed = skyline(np.vstack([hi, lo[side]]), np.r_[hi_cut, np.zeros(side.sum(), bool)],
                    extension_m=20.0)  # fmt: skip
    far = np.arange(int(105 / 0.5), int(112 / 0.5))  # az ~105-112: the low part only
    assert np.all(mixed.raised_deg[far] == mixed.el_deg[far])


def test_the_line_of_sight_level_comes_from_clear_sky_first() -> None:
    """In a canyon most satellites the map does not block sit in the unknown band above
    unseen facade tops, most of them NLOS and weak: the level comes from the satellites
    above even the raised skyline, so a band satellite 6 dB under line of sight is NLOS
    (with the band's upper quartile as the level it would have passed)."""
    p, cut = _wall(10.0, 3.0)
    sky = skyline(p, cut, extension_m=20.0)
    az = np.array([90.0] * 5 + [270.0, 270.0])
    el = np.array([40.0, 42.0, 44.0, 46.0, 48.0, 60.0, 70.0])
    los_level = 40.0 + 12.0 * np.sin(np.radians(el))
    cn0 = los_level + np.array([-6.0, -9.0, -10.0, -11.0, -12.0, 0.0, 0.0])
    lab, why = skyline_criterion(az, el, cn0, sky, 0.2, 0.3, 1.0, 12.0, 5.0)
    assert list(lab[:5]) == ["nlos_building"] * 5 and set(why[:5]) == {"map_facade"}
    assert list(lab[5:]) == ["los", "los"]


def test_facade_above_rejects_a_facade_foot_not_a_bus() -> None:
    # the map (LiDAR frame): a facade at y = 9 m from z = -1.9 to 20 m along x in [-30, 30]
    xs, zs = np.meshgrid(np.arange(-30, 30, 0.2), np.arange(-1.9, 20.0, 0.2))
    facade = np.column_stack([xs.ravel(), np.full(xs.size, 9.0), zs.ravel()])
    assert facade_above(_bus(0.0, 8.5), facade)  # a "bus" whose box is the facade's foot
    assert not facade_above(_bus(0.0, -3.5), facade)  # a bus in the lane: sky above it
    assert not facade_above(_bus(0.0, 8.5), np.zeros((0, 3)))


def _plane(y_m: float, x0_m: float, x1_m: float, z0_m: float, z1_m: float) -> np.ndarray:
    xs, zs = np.meshgrid(np.arange(x0_m, x1_m, 0.2), np.arange(z0_m, z1_m, 0.2))
    return np.column_stack([xs.ravel(), np.full(xs.size, y_m), zs.ravel()])


def test_facade_in_line_rejects_a_stretch_of_the_building_line() -> None:
    """A "bus" whose face towards the sensor is the building line (the map's wall runs on
    past its end, nothing behind it: its box was completed into the building) is a facade's
    foot; a bus in a lane with ghosts of a queue in line with it is not, because the map
    holds the street's facade behind it; an empty map proves nothing."""
    foot = _bus(0.0, 9.0 + 1.275)  # face at y = 9, the box into the building
    wall = np.vstack([_plane(9.0, -30.0, -6.5, -1.9, 2.0), _plane(9.0, 6.5, 30.0, -1.9, 2.0)])
    assert facade_in_line(foot, wall)
    bus = _bus(0.0, -3.5)  # face at y = -2.225; a queue's ghosts in line ahead and behind
    ghosts = np.vstack([_plane(-2.225, -30, -6.5, -1.5, 2.0), _plane(-2.225, 6.5, 30, -1.5, 2.0)])
    facade = _plane(-11.0, -30.0, 30.0, 3.0, 8.0)  # seen above the queue from farther back
    assert not facade_in_line(bus, np.vstack([ghosts, facade]))
    assert facade_in_line(bus, ghosts)  # (what the test cannot tell without the facade)
    assert not facade_in_line(foot, np.zeros((0, 3)))
    assert not facade_in_line(foot, _plane(9.0, -30.0, -6.5, 6.0, 9.0))  # only high: no foot


@pytest.mark.slow
def test_map_gate_on_the_narrow_canyon(tmp_path: Path) -> None:
    """bus+map against the simulator's labels on canyon_drive (building NLOS dominates):
    building-NLOS recall >= 85 % at precision >= 90 %, the bus part as good as bus-ray, and
    facade feet rejected as buses (false-bus scans <= 1 %, 0 measured); bus-ray alone finds no
    building NLOS; wls-ef-ne 40 % below bus-ray's (19.22 vs 32.48 m measured)."""
    import json

    from fgnss.config import load_config
    from fgnss.datasets import ensure_dataset
    from fgnss.eval.detection import false_bus_scans
    from fgnss.eval.gating import gating_scores
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated

    d = ensure_dataset("canyon_drive")
    scores, false_bus, mae = {}, {}, {}
    for det in ("bus-ray", "bus+map"):
        cfg = load_config(None, [f"gating.detector={det}"])
        out = tmp_path / det
        run_solve(simulated(d, "canyon"), cfg, ["wls-ef", "wls-ef-ne"], out)
        scores[det] = gating_scores(out / "satellites.csv", d / "labels.csv", 15.0)
        false_bus[det] = false_bus_scans(out, d / "objects.csv")["rate"]
        metrics = json.loads((out / "metrics.json").read_text())["methods"]
        mae[det] = metrics["wls-ef-ne"]["mae_3d_m"]
        if det == "bus+map":
            frames = (out / "frames.csv").read_text().splitlines()
            head = frames[0].split(",")
            rejected = sum(int(r.split(",")[head.index("facade_rejected")]) for r in frames[1:])
            assert rejected >= 5
    s, b = scores["bus+map"], scores["bus-ray"]
    assert s["recall_building"] >= 0.85 and s["precision_building"] >= 0.90
    assert s["precision_bus_nlos_only"] >= 0.97 and s["recall_bus"] >= 0.95
    assert b["recall_building"] <= 0.05
    # facades at the kerb read as buses in 10 % of the scans without the map; with it 0 %
    # (issue 16: <= 1 %; 4.0 % before facade_in_line and the detector's road plane)
    assert false_bus["bus-ray"] >= 0.05 and false_bus["bus+map"] <= 0.01
    assert mae["bus+map"] <= 0.6 * mae["bus-ray"]


@pytest.mark.slow
def test_kumar_preset_on_the_static_dataset(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """`--config kumar` (map panorama, vehicles at their extended height) at the bus stop:
    the exclusion halves the error; Kumar's centroid measure is in metrics.json. The car's
    HDL-32E (top beam 10.67 deg) does not see the facade tops: the panorama warns once that
    most of its LOS verdicts are of satellites above what the scans saw (measured 2068 of
    2709) and names the map gate."""
    import logging
    import re

    from fgnss.config import load_config
    from fgnss.datasets import DATASETS, ensure_dataset
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated

    d = ensure_dataset("busstop_static")
    cfg = load_config("kumar", list(DATASETS["busstop_static"].solve_sets))
    with caplog.at_level(logging.WARNING, logger="fgnss.gating.gate"):
        run_solve(simulated(d, "busstop"), cfg, list(cfg.output.methods), tmp_path / "k")
    warned = [r.getMessage() for r in caplog.records if "above what the scans saw" in r.message]
    assert len(warned) == 1 and "gating.detector=bus+map" in warned[0], warned
    found = re.search(r"(\d+) of its (\d+) LOS verdicts", warned[0])
    assert found is not None and int(found[1]) >= 0.5 * int(found[2]) > 0
    m = json.loads((tmp_path / "k" / "metrics.json").read_text())["methods"]
    assert m["wls-ef-ne"]["mae_3d_m"] <= 0.5 * m["wls-ef"]["mae_3d_m"]
    assert m["wls-ef"]["centroid_msd_h_m2"] > 0 and m["wls-ef-ne"]["centroid_msd_h_m2"] > 0


def test_nlos_memory_holds_a_facade_label_for_its_hold_time() -> None:
    from fgnss.gating.gate import NlosMemory

    mem = NlosMemory(3.0, 5.0)
    names = ["C06", "G12", "G05"]
    cn0 = np.array([30.0, 30.0, 45.0])
    lab = np.array(["nlos_building", "nlos_bus", "los"], dtype="<U13")
    why = np.array(["map_facade", "bus_box", ""], dtype="<U14")
    mem.apply(names, 100.0, cn0, lab, why)
    # 2-3 s later the map misses C06 (clear sky, or C/N0 said line of sight) at a C/N0 still
    # near the NLOS one: held uncertain; G12 was a bus's (no hold), G05 never the scene's
    for t, c06_why in ((102.0, ""), (103.0, "facade_cn0_los")):
        lab = np.array(["los", "los", "los"], dtype="<U13")
        why = np.array([c06_why, "", ""], dtype="<U14")
        mem.apply(names, t, np.array([32.0, 30.0, 45.0]), lab, why)
        assert list(lab) == ["uncertain", "los", "los"] and why[0] == "map_hold"
    lab, why = np.array(["los"] * 3, dtype="<U13"), np.array([""] * 3, dtype="<U14")
    mem.apply(names, 103.5, cn0, lab, why)  # 3.5 s after the last facade label: released
    assert list(lab) == ["los", "los", "los"]
    # C/N0 up by the drop or more: it came out into line of sight, released at once
    mem.apply(["C06"], 200.0, np.array([30.0]), np.array(["nlos_building"], "<U13"),
              np.array(["map_ray"], "<U14"))  # fmt: skip
    lab1 = np.array(["los"], dtype="<U13")
    mem.apply(["C06"], 201.0, np.array([36.0]), lab1, np.array([""], dtype="<U14"))
    assert lab1[0] == "los"
    off = NlosMemory(0.0, 5.0)
    off.apply(["C06"], 0.0, np.array([30.0]), np.array(["nlos_building"], "<U13"),
              np.array([""], "<U14"))  # fmt: skip
    lab2 = np.array(["los"], dtype="<U13")
    off.apply(["C06"], 1.0, np.array([30.0]), lab2, np.array([""], dtype="<U14"))
    assert lab2[0] == "los"


def test_the_panorama_knows_where_it_saw_the_top() -> None:
    """A panorama whose facade in one azimuth goes on above the scanner's top beam (its top
    cell is a cut point) has its ceiling there; where a roof's top was seen, none. A
    satellite above the ceiling is unseen, one below it or elsewhere is not."""
    from fgnss.gating.detectors import EpochObstacles, panorama_ceiling, unseen_sky

    img = np.zeros((90, 360), dtype=bool)
    cut = np.zeros_like(img)
    img[:12, 100] = True  # a facade seen up to 11-12 deg: the scanner's top beam
    cut[11, 100] = True
    img[:30, 200] = True  # a roof seen whole, up to 29-30 deg
    ceiling = panorama_ceiling(img, cut)
    assert ceiling[100] == 12.0 and np.isnan(ceiling[200]) and np.isnan(ceiling[0])
    ob = EpochObstacles([], img, ceiling_deg=ceiling)
    az = np.array([100.5, 100.5, 200.5, 10.0])
    el = np.array([40.0, 8.0, 40.0, 40.0])
    assert list(unseen_sky(ob, az, el)) == [True, False, False, False]
