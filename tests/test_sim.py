"""The urban simulator: round trips through the real readers, geometry, physics, faults."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.errors import ConfigError
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.orbits import kepler_orbit
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_nav
from fgnss.gnss.time import NS_PER_S, gpst_to_unix_ns
from fgnss.io.rosbag import iter_messages, pointcloud2_to_array, quat_to_rpy
from fgnss.io.truth import read_truth
from fgnss.outputs import evaluate_methods
from fgnss.pipeline import solve_batch
from fgnss.sim.constellation import synthetic_constellation
from fgnss.sim.gnss import GnssSimulator
from fgnss.sim.lidar import LidarSimulator
from fgnss.sim.run import IMU_TOPIC, LIDAR_TOPIC, _start_ns, simulate
from fgnss.sim.scenario import Scenario, load_scenario
from fgnss.sim.scene import Box, EgoTrajectory, Facade, Scene, build_scene

SEED = 4


def _short(preset: str, duration: float, **over: Any) -> Scenario:
    sc = load_scenario(preset, duration)
    data = sc.model_dump()
    for dotted, v in over.items():
        node = data
        *head, last = dotted.split("__")
        for h in head:
            node = node[h]
        node[last] = v
    return Scenario.model_validate(data)


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Scenario, Path]:
    sc = _short("dynamic_drive", 20.0, lidar__rate_hz=2.0)
    out = tmp_path_factory.mktemp("sim") / "drive"
    simulate(sc, SEED, out, progress=False)
    return sc, out


def test_round_trip_through_the_readers(small: tuple[Scenario, Path]) -> None:
    sc, out = small
    obs = read_obs(out / "rover.obs")
    assert obs.n_epochs == 21 and not obs.warnings
    assert obs.header.obs_types == {
        "G": ["C1C", "L1C", "D1C", "S1C"],
        "C": ["C2I", "L2I", "D2I", "S2I"],
    }
    nav = read_nav(out / "rover.nav")
    assert {"GPS", "BDS"} <= set(nav.iono) and nav.leap_seconds == 18
    labels = list(csv.DictReader((out / "labels.csv").open()))
    assert len(labels) == obs.values.shape[0]  # one label per observation
    assert {r["label"] for r in labels} <= {"los", "nlos_bus", "nlos_building"}
    truth = read_truth(out / "truth.csv")
    assert truth.t_ns is not None and len(truth.t_ns) == 21 and truth.has_height
    # point clouds in the bag equal the ones generated (same seed, same scan sequence)
    lsim = LidarSimulator(build_scene(sc, SEED), SEED)
    start = _start_ns(sc)
    msgs = list(iter_messages(out / "drive.bag", [LIDAR_TOPIC]))
    assert len(msgs) == 41
    for k, m in enumerate(msgs[:6]):
        ref = lsim.scan(k * 0.5).points
        got = pointcloud2_to_array(m.msg)
        assert m.t_ns == gpst_to_unix_ns(start + round(k * 0.5 * NS_PER_S))  # UTC stamps
        for f in ("x", "y", "z", "intensity", "ring"):
            assert np.array_equal(got[f], ref[f])
    # IMU orientation body->ENU: yaw is the street direction (ENU, counter-clockwise from east)
    imu = [m.msg.orientation for m in iter_messages(out / "drive.bag", [IMU_TOPIC])]
    _, _, yaw = quat_to_rpy(*(np.array([getattr(q, a) for q in imu]) for a in "xyzw"))
    assert len(imu) == 1001
    np.testing.assert_allclose(np.degrees(yaw), 90.0 - sc.street.azimuth_deg, atol=1e-9)


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    sc = _short("static_busstop", 3.0, lidar__rate_hz=1.0)
    digests = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        simulate(sc, 2, out, progress=False)
        digests.append(
            {
                f: hashlib.sha256((out / f).read_bytes()).hexdigest()
                for f in ("rover.obs", "rover.nav", "labels.csv", "truth.csv", "drive.bag")
            }
        )
    assert digests[0] == digests[1]


def test_written_nav_reproduces_the_simulator_orbits(small: tuple[Scenario, Path]) -> None:
    sc, out = small
    mine = synthetic_constellation(_start_ns(sc), SEED, list(sc.gnss.systems))
    read = read_nav(out / "rover.nav").kepler
    assert len(read) == len(mine)
    order = np.lexsort((read.prn, read.sys))
    ref = np.lexsort((mine.prn, mine.sys))
    for tk in (-3000.0, 0.0, 1800.0):
        p_read, _ = kepler_orbit(read, order, np.full(len(read), tk))
        p_mine, _ = kepler_orbit(mine, ref, np.full(len(mine), tk))
        assert np.max(np.linalg.norm(p_read - p_mine, axis=1)) <= 1e-3


def _toy_scene(boxes: list[Box], facades: list[Facade]) -> Scene:
    sc = load_scenario("static_busstop", 1.0)
    ego = EgoTrajectory(np.array([0.0, 10.0]), np.zeros(2), np.zeros(2), 0.0, 0.0)
    return Scene(sc, boxes, [], facades, ego)


def test_bus_blocks_a_satellite_behind_it_not_one_above() -> None:
    bus = Box(0, "bus", 12.0, 2.55, 4.5, 0.0, 3.0, 0.0)  # 1.7 m to the left of the antenna
    scene = _toy_scene([bus], [])
    g = GnssSimulator(scene, synthetic_constellation(0, 0, ["G"]), {"GPS": np.zeros(8)}, 0)
    r = np.array([0.0, 0.0, 2.0])
    behind = np.array([0.0, np.cos(np.radians(30.0)), np.sin(np.radians(30.0))])  # 30 deg, left
    above = np.array([0.0, np.cos(np.radians(70.0)), np.sin(np.radians(70.0))])  # 70 deg, left
    blocked, who = g._blocked(r, np.stack([behind, above]), None, [])
    assert list(blocked) == [True, False]
    assert who[0] is bus and who[1] is None


def test_image_method_delay_equals_hand_computation() -> None:
    # facade at y = +10 facing -y, 40 m high; a 10 m wall at y = -5..-7 blocks the direct ray
    # (4.9 m high there) but not the reflected one, which passes it 16.4 m up
    facade_bldg = Box(0, "building", 100.0, 20.0, 40.0, 0.0, 20.0, 0.0)
    wall = Box(1, "building", 100.0, 2.0, 10.0, 0.0, -6.0, 0.0)
    scene = _toy_scene([facade_bldg, wall], [Facade(0, 10.0, -1.0, -50.0, 50.0, 40.0)])
    g = GnssSimulator(scene, synthetic_constellation(0, 0, ["G"]), {"GPS": np.zeros(8)}, 0)
    r = np.array([0.0, 0.0, 2.0])
    el = np.radians(30.0)
    u = np.array([0.0, -np.cos(el), np.sin(el)])  # satellite towards -y, behind the wall
    assert g._blocked(r, u[None], None, [])[0][0]
    ref = g.reflection(r, u, None, [])
    assert ref is not None
    # extra path = 2 d (u . n) = 2 * 10 m * cos(30 deg)
    assert abs(ref.delay_m - 2 * 10.0 * np.cos(el)) < 1e-9
    # the reflection point (0, 10, 2 + 10 tan 30) would be above a 7 m facade: no reflection
    low = _toy_scene([facade_bldg, wall], [Facade(0, 10.0, -1.0, -50.0, 50.0, 7.0)])
    g2 = GnssSimulator(low, synthetic_constellation(0, 0, ["G"]), {"GPS": np.zeros(8)}, 0)
    assert g2.reflection(r, u, None, []) is None


def _wls_ef_metrics(out: Path) -> dict[str, Any]:
    cfg = load_config(None, [])
    batch = prepare_epochs(read_obs(out / "rover.obs"), read_nav(out / "rover.nav"), cfg.gnss)
    res = solve_batch(batch, cfg, ["wls-ef"])
    return evaluate_methods(batch, res, read_truth(out / "truth.csv"), 1.5)["wls-ef"]


def test_physics_without_nlos_is_within_3m(tmp_path: Path) -> None:
    sc = _short("dynamic_drive", 120.0, lidar__rate_hz=0.05, gnss__nlos=False)
    simulate(sc, SEED, tmp_path / "open", progress=False)
    m = _wls_ef_metrics(tmp_path / "open")
    assert m["availability"] == 1.0 and m["rmse_3d_m"] <= 3.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["busstop_static", "hk_drive_dynamic"])
def test_embedded_datasets(name: str) -> None:
    from fgnss.datasets import ensure_dataset

    d = ensure_dataset(name)
    scene = json.loads((d / "scene.json").read_text())
    assert scene["scenario"]["duration_s"] >= 300.0
    m = _wls_ef_metrics(d)
    assert 10.0 <= m["mae_3d_m"] <= 50.0  # the paper's regime (WLS-EF MAE 13.19 / 47.16 m)
    objects = list(csv.DictReader((d / "objects.csv").open()))
    near = [
        o
        for o in objects
        if np.hypot(float(o["x_m"]), float(o["y_m"])) < 20 and int(o["n_points"]) > 50
    ]
    if name == "hk_drive_dynamic":
        assert len({o["box_id"] for o in near}) >= 10  # bus encounters
    else:  # a bus within 3 m of the antenna in every scan
        tows = {o["tow_s"] for o in objects}
        beside = {o["tow_s"] for o in near if abs(float(o["y_m"])) < 3.0}
        assert beside == tows and len(tows) >= 300


def test_fault_injection(tmp_path: Path) -> None:
    sc = _short(
        "dynamic_drive",
        10.0,
        lidar__rate_hz=1.0,
        faults__missed_detection_prob=1.0,
        faults__yaw_bias_deg=3.0,
        faults__lidar_time_offset_s=0.05,
        faults__drop_epoch_prob=0.5,
        faults__phantom_prob=1.0,
    )
    out = tmp_path / "faulty"
    simulate(sc, SEED, out, progress=False)
    objects = list(csv.DictReader((out / "objects.csv").open()))
    buses = [o for o in objects if o["class"] == "double_decker"]
    moving_ids = {b.id for b in build_scene(sc, SEED).moving}
    assert all(
        o["missed"] == "1" and o["n_points"] == "0" for o in buses if int(o["box_id"]) in moving_ids
    )
    assert sum(o["class"] == "phantom" for o in objects) == 11
    assert read_obs(out / "rover.obs").n_epochs < 11
    imu = next(iter_messages(out / "drive.bag", [IMU_TOPIC])).msg.orientation
    yaw = np.degrees(quat_to_rpy(imu.x, imu.y, imu.z, imu.w)[2])
    assert abs(yaw - (90.0 - sc.street.azimuth_deg + 3.0)) < 1e-9
    first = next(iter_messages(out / "drive.bag", [LIDAR_TOPIC]))
    assert first.t_ns == gpst_to_unix_ns(_start_ns(sc)) + 50_000_000


def test_bad_scenario_files_name_key_and_type(tmp_path: Path) -> None:
    p = tmp_path / "s.yaml"
    p.write_text("preset: dynamic_drive\nstreet:\n  width_m: wide\n")
    with pytest.raises(
        ConfigError,
        match=r"s\.yaml: scenario key 'street\.width_m': Input should be a valid number",
    ):
        load_scenario(p)
    p.write_text("streets:\n  width_m: 20\n")
    with pytest.raises(ConfigError, match=r"unknown scenario key 'streets'"):
        load_scenario(p)
    p.write_text("buses:\n  lanes_same_y_m: 3\n")
    with pytest.raises(ConfigError, match=r"'buses\.lanes_same_y_m': Input should be a valid list"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="presets: static_busstop, dynamic_drive"):
        load_scenario(tmp_path / "missing.yaml")
