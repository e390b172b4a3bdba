"""Tall-vehicle detection: real UrbanNav frames, simulated drives vs ground truth, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.eval.detection import evaluate_detection
from fgnss.io.pcd import read_pcd
from fgnss.io.rosbag import CLOUD_DTYPE
from fgnss.lidar.detect import Obstacle, detect, ground_heights, movable_mask
from fgnss.lidar.plots import plot_scan
from fgnss.lidar.tracking import Tracker

CFG = load_config().lidar
STATIC = load_config(None, ["lidar.ego_box_m=[0,0,0,0]", "lidar.min_range_m=0.3"]).lidar


def _cloud(xyz: np.ndarray) -> np.ndarray:
    c = np.zeros(xyz.shape[0], dtype=CLOUD_DTYPE)
    c["x"], c["y"], c["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return c


def _synthetic_scene(rng: np.random.Generator) -> np.ndarray:
    """Ground plane, a 12 x 2.55 m bus side at y = 4 (top cut at 2.5 m), a car, a pole."""
    g = np.column_stack(
        [rng.uniform(-30, 30, 20000), rng.uniform(-30, 30, 20000), rng.normal(-1.9, 0.01, 20000)]
    )
    bx = rng.uniform(-6, 6, 4000)
    top = np.minimum(2.6, np.hypot(bx, 4.0) * np.tan(np.radians(10.67)))  # the top beam's reach
    bz = -1.6 + rng.uniform(0, 1, 4000) * (top + 1.6)
    bus = np.column_stack([bx, np.full(4000, 4.0) + rng.normal(0, 0.02, 4000), bz])
    car = np.column_stack(
        [rng.uniform(8, 12.5, 800), np.full(800, -4.0), rng.uniform(-1.6, -0.4, 800)]
    )
    pole = np.column_stack([np.full(300, -10.0), np.full(300, -6.0), rng.uniform(-1.9, 4.0, 300)])
    return np.concatenate([g, bus, car, pole])


def test_synthetic_bus_side_is_found_with_its_true_height_and_top_edge() -> None:
    res = detect(_cloud(_synthetic_scene(np.random.default_rng(0))), CFG)
    assert len(res.obstacles) == 1
    o = res.obstacles[0]
    assert o.cls == "double_decker" and o.height_m == 4.5  # top cut by the FOV: height extension
    assert abs(o.center_m[1] - (4.0 + 2.55 / 2)) < 0.1  # completed away from the sensor
    assert abs(np.degrees(o.yaw_rad)) < 1.0 and abs(o.length_m - 12.0) < 0.2
    # E-F: the top edge of the face that looks at the sensor (y = 4), at ground + 4.5 m
    np.testing.assert_allclose(o.top_edge_m[:, 1], 4.0, atol=0.1)
    np.testing.assert_allclose(o.top_edge_m[:, 2], -1.9 + 4.5, atol=0.1)


def test_real_urbannav_frames(dataset, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    d = dataset("lidar")
    frame = read_pcd(d / "urbannav_hk_hdl32e_frame.pcd")
    res = detect(frame, CFG)
    assert (
        res.n_points == 64672 and res.n_ground > 10000 and res.n_clusters > 50 and not res.warnings
    )
    plot_scan(tmp_path / "top.png", frame, res)
    assert (tmp_path / "top.png").stat().st_size > 20_000
    cluster = read_pcd(d / "urbannav_pillar_car_cluster.pcd")
    res_c = detect(cluster, CFG)
    assert res_c.obstacles == [] and res_c.n_clusters >= 1  # a car beside a pillar: not a bus


@pytest.mark.slow
@pytest.mark.parametrize("name,cfg", [("hk_drive_dynamic", CFG), ("busstop_static", STATIC)])
def test_detection_on_the_simulated_datasets(name: str, cfg) -> None:  # type: ignore[no-untyped-def]
    from fgnss.datasets import ensure_dataset

    s = evaluate_detection(ensure_dataset(name), cfg, use_tracker=False).summary()
    assert s["eligible_bus_scans"] >= 300
    assert s["detection_rate"] >= 0.97
    assert s["false_bus_scan_rate"] <= 0.01
    assert s["centre_err_fully_visible_m"]["p95"] <= 0.3 and s["lateral_err_m"]["p95"] <= 0.3
    assert s["yaw_err_deg"]["max"] <= 2.0
    assert abs(s["height_err_m"]["max"]) <= 0.1 + 1e-9  # class height 4.5 vs true 4.4-4.6
    for k, v in s["by_distance"].items():
        if v["eligible"]:
            assert v["rate"] >= 0.95, k


@pytest.mark.slow
def test_detection_with_fault_injection(tmp_path: Path) -> None:
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import Scenario, load_scenario

    sc = load_scenario("dynamic_drive", 20.0).model_dump()
    sc["lidar"]["rate_hz"] = 10.0
    sc["faults"].update(missed_detection_prob=0.2, phantom_prob=0.05)
    out = tmp_path / "faulty"
    simulate(Scenario.model_validate(sc), 4, out, progress=False)
    raw = evaluate_detection(out, CFG, use_tracker=False).summary()
    assert raw["detection_rate"] >= 0.97  # buses whose points are left in the scan
    phantom_scans = len(
        {
            r.split(",")[1]
            for r in (out / "objects.csv").read_text().splitlines()
            if ",phantom," in r
        }
    )
    assert (
        raw["scans_with_false_bus"] <= phantom_scans
    )  # false buses only where a phantom was injected
    trk = evaluate_detection(out, CFG, use_tracker=True).summary()
    assert (
        trk["eligible_bus_scans"] > raw["eligible_bus_scans"]
    )  # missed buses count with the tracker
    assert trk["detection_rate"] >= 0.85


def test_tracker_bridges_a_missed_scan() -> None:
    def bus(x: float) -> Obstacle:
        c = np.array([x, 5.0, 0.35])
        edge = np.array([[x - 6, 3.7, 2.6], [x + 6, 3.7, 2.6]])
        return Obstacle("double_decker", 1.0, c, 0.0, 12.0, 2.55, 4.5, -1.9, 4.5, 2000, 3.4, edge)

    tr = Tracker(gate_m=3.0, max_missed=2, min_hits_to_coast=3)
    ids = [tr.update(0.1 * k, [bus(10.0 - 1.0 * k)])[0].track_id for k in range(5)]
    assert len(set(ids)) == 1
    coasted = tr.update(0.5, [])
    assert len(coasted) == 1 and coasted[0].predicted and abs(coasted[0].center_m[0] - 5.0) < 0.3
    assert tr.update(0.6, [bus(4.0)])[0].track_id == ids[0]


def test_bad_scans_do_not_crash() -> None:
    assert detect(np.zeros(0, dtype=CLOUD_DTYPE), CFG).warnings == ["empty scan"]
    rng = np.random.default_rng(1)
    xyz = _synthetic_scene(rng)
    bad = xyz.copy()
    bad[::50] = np.nan
    bad[1::97, 0] = np.inf
    r = detect(_cloud(bad), CFG)
    assert any("NaN/inf" in w for w in r.warnings) and len(r.obstacles) == 1
    mm = detect(_cloud(xyz * 1000.0), CFG)  # a driver publishing millimetres
    assert any("millimetres" in w for w in mm.warnings) and len(mm.obstacles) == 1
    big = np.repeat(xyz, 100, axis=0)[:2_500_000] + rng.normal(0, 0.01, (2_500_000, 3))
    rb = detect(_cloud(big), CFG)
    assert any("max_points" in w for w in rb.warnings) and len(rb.obstacles) >= 1
    ground_only = detect(_cloud(xyz[:20000]), CFG)
    assert ground_only.obstacles == []


def test_a_car_against_a_pole_is_not_a_partly_seen_bus() -> None:
    """A parked car (4.7 m, 1.5 m tall) with a pole just behind it is one cluster, long enough
    for a partly visible double-decker and tall enough (the pole, cut by the top beam): it is
    tall at one spot only, so no bus (the narrow canyon's two false-bus scans at 45884-5). A
    bus side seen over the same 4.7 m, tall along all of it, still is one."""
    rng = np.random.default_rng(1)
    g = np.column_stack([rng.uniform(-30, 30, (20000, 2)), rng.normal(-1.9, 0.01, 20000)])
    car = np.column_stack([rng.uniform(-7, -2.3, 1500), rng.uniform(-7.0, -5.2, 1500),
                           rng.uniform(-1.6, -0.4, 1500)])  # fmt: skip
    pole = np.column_stack([rng.normal(-4.5, 0.05, 300), rng.normal(-7.1, 0.05, 300),
                            rng.uniform(-1.9, 1.5, 300)])  # fmt: skip
    res = detect(_cloud(np.concatenate([g, car, pole])), CFG)
    assert res.obstacles == [] and any(not c["bus"] and c["h"] > 3.0 for c in res.clusters)
    bx = rng.uniform(-7, -2.3, 3000)
    side = np.column_stack([bx, np.full(3000, -5.2), rng.uniform(-1.6, 1.5, 3000)])
    res = detect(_cloud(np.concatenate([g, side])), CFG)
    assert [o.cls for o in res.obstacles] == ["double_decker"]


def test_a_facade_seen_over_a_bus_stands_on_the_road() -> None:
    """The lowest point near a facade whose foot a bus hides is no ground: the road plane
    (z = -1.9 m, 1.5 % slope) is. Before, the facade's lowest visible point (4.6 m up) was
    its ground, so its upper floors came out 0-1 m high and were cut as a movable object."""
    rng = np.random.default_rng(3)
    road = rng.uniform([-30, -15], [30, 15], (6000, 2))
    wall_x = rng.uniform(-6, 6, 800)  # 20 m away, seen from 4.6 m up to the top beam (5.6)
    wall_z = rng.uniform(4.6, 5.6, 800)
    xyz = np.vstack([
        np.column_stack([road, -1.9 + 0.015 * road[:, 0]]),
        np.column_stack([wall_x, np.full(800, 20.0), wall_z - 1.9 + 0.015 * wall_x]),
    ])  # fmt: skip
    hag = xyz[:, 2] - ground_heights(xyz, CFG, road_plane=True)
    assert np.abs(hag[:6000]).max() < 0.05
    np.testing.assert_allclose(hag[6000:], wall_z, atol=0.1)
    assert not movable_mask(xyz, CFG, 15.0, 4.8, hag)[6000:].any()
