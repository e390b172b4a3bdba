"""The local map: voxel centroids, the radius / age / count bounds, the PLY export as open3d
reads it, and the map of the embedded simulated drive against its scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.lidar.localmap import LocalMap


def _map(**kw: object) -> LocalMap:
    sets = [f"map.{k}={v}" for k, v in kw.items()]
    return LocalMap(load_config(None, sets).map)


def test_voxels_hold_the_centroid_of_their_points() -> None:
    m = _map(voxel_m=1.0)
    pts = np.array([[0.2, 0.2, 0.2], [0.8, 0.6, 0.4], [5.5, 0.5, 0.5]])
    m.insert(pts, 0.0, np.zeros(3))
    m.insert(np.array([[0.5, 0.1, 0.9]]), 1.0, np.zeros(3))
    assert len(m) == 2
    got = m.points[np.argsort(m.points[:, 0])]
    np.testing.assert_allclose(got[0], [0.5, 0.3, 0.5])
    np.testing.assert_allclose(got[1], [5.5, 0.5, 0.5])
    assert set(m.count.tolist()) == {3, 1}


def test_radius_age_and_count_bound_the_map() -> None:
    """A 2 km drive of 1,000 scans: the map never exceeds what the radius holds, forgets what
    it has not seen for max_age_s, and never holds more than max_voxels."""
    rng = np.random.default_rng(1)
    m = _map(voxel_m=0.5, radius_m=30, max_age_s=10, max_voxels=20000)
    peak = 0
    for k in range(1000):
        centre = np.array([2.0 * k, 0.0, 0.0])
        wall = np.stack([centre[0] + rng.uniform(-40, 40, 3000), np.full(3000, 12.0),
                         rng.uniform(0, 10, 3000)], 1)  # fmt: skip
        m.insert(wall, float(k), centre)
        peak = max(peak, len(m))
        assert np.all(np.abs(m.points[:, 0] - centre[0]) <= 30.5)
        assert np.all(k - m.t_last_s <= 10)
    assert 0 < peak <= 20000
    assert m.nbytes() < 2e6


def test_ply_export_reads_back_in_open3d(tmp_path: Path) -> None:
    import open3d as o3d

    from fgnss.io.pcd import write_ply

    pts = np.random.default_rng(0).uniform(-50, 50, (1000, 3))
    write_ply(tmp_path / "m.ply", pts, "fgnss local map: ENU\nsecond line")
    cloud = o3d.io.read_point_cloud(str(tmp_path / "m.ply"))
    np.testing.assert_allclose(np.asarray(cloud.points), pts, atol=1e-4)


@pytest.mark.slow
def test_map_of_the_embedded_drive_covers_the_facades(tmp_path: Path) -> None:
    """`map.enabled` on hk_drive_dynamic (1 Hz, placed with fgo-ne): map.json, the PLY exports
    and the top-down figure; seen from the estimated antenna, the map covers half or more
    of the true façade surface within 30 m and below 25 m at the median epoch (0.67
    measured), and no epoch's map has 1 % of its points inside true vehicles (0 measured;
    with the road kept, `map.ground`, its points blurred by the fixes' errors between epochs
    reached 10 %: docs/odometry.md)."""
    import json

    from fgnss.datasets import ensure_dataset
    from fgnss.eval.mapping import facade_coverage, load_scene_truth, share_in_vehicles
    from fgnss.gnss.frames import ecef_to_enu, geodetic_to_ecef
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated
    from fgnss.stages.lidar_pass import local_map_pass

    d = ensure_dataset("hk_drive_dynamic")
    drive = simulated(d)
    cfg = load_config(None, ["output.report=false", "map.enabled=true", "map.export_every_s=100"])
    res = run_solve(drive, cfg, ["fgo-ne"], tmp_path / "run")
    summary = json.loads((tmp_path / "run" / "map.json").read_text())
    assert summary["method"] == "fgo-ne" and summary["epochs_placed"] > 250
    assert len(summary["exports"]) >= 3
    assert all((tmp_path / "run" / p).exists() for p in summary["exports"])
    assert (tmp_path / "run" / "plots" / "map_topdown.png").exists()
    assert drive.truth is not None and drive.lidar is not None
    origin = drive.truth.at(res.batch.t_ns[:1])[0]
    truth = load_scene_truth(d / "scene.json", origin)
    x = res.methods["fgo-ne"].sol.x_ecef_m
    true_enu = ecef_to_enu(geodetic_to_ecef(drive.truth.at(res.batch.t_ns)), origin)
    cover, inside = [], []
    for e, t_s, _, lm in local_map_pass(
        res.batch, drive.lidar, x, cfg, origin, 0.05, res.obstacles
    ):
        pts = lm.points + (true_enu[e] - ecef_to_enu(x[e], origin))
        cover.append(facade_coverage(pts, truth, true_enu[e]))
        inside.append(share_in_vehicles(pts, truth, t_s))
    assert np.nanmedian(cover) >= 0.5
    assert max(inside) <= 0.01


def test_carving_drops_what_a_later_beam_passed_through() -> None:
    """A wall at 20 m and a ghost (a bus that has gone) at 10 m in front of it: a scan that
    sees the wall carves the ghost and keeps the wall and what lies outside its beams."""
    m = _map(voxel_m=0.2, carve_margin_m=1.0)
    y, z = np.meshgrid(np.linspace(-3, 3, 121), np.linspace(-1, 2, 31))  # beams 0.14 deg apart
    wall = np.stack([np.full(y.size, 20.0), y.ravel(), z.ravel()], 1)
    ghost = np.stack([np.full(y.size, 10.0), 0.5 * y.ravel(), 0.5 * z.ravel()], 1)
    aside = np.array([[0.0, 15.0, 0.0]])  # no beam of the scan went there
    m.insert(np.vstack([wall, ghost, aside]), 0.0, np.zeros(3))
    n0 = len(m)
    dropped = m.carve(np.zeros(3), np.eye(3), wall)
    assert dropped > 0
    pts = m.points
    assert not np.any(np.abs(pts[:, 0] - 10.0) < 0.5)  # the ghost is gone
    assert np.sum(np.abs(pts[:, 0] - 20.0) < 0.5) == n0 - dropped - 1  # the wall stays
    assert np.any(np.all(np.abs(pts - aside) < 0.2, axis=1))
