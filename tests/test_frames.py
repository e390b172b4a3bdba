import numpy as np

from fgnss.gnss import frames


def test_geodetic_known_points() -> None:
    llh = frames.ecef_to_geodetic(
        np.array([[6378137.0, 0, 0], [0, 0, 6356752.314245], [0, 6378137.0, 0]])
    )
    np.testing.assert_allclose(llh[0], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(llh[1, [0, 2]], [90, 0], atol=1e-6)
    np.testing.assert_allclose(llh[2], [0, 90, 0], atol=1e-9)
    # GEONET 0759 marker (RINEX header): 35.1609 N, 139.6138 E
    g = frames.ecef_to_geodetic([-3976219.5082, 3382372.5671, 3652512.9849])
    assert abs(g[0] - 35.16086) < 1e-4 and abs(g[1] - 139.61383) < 1e-4


def test_round_trips() -> None:
    rng = np.random.default_rng(1)
    llh = np.column_stack(
        [rng.uniform(-89, 89, 100), rng.uniform(-180, 180, 100), rng.uniform(-100, 5000, 100)]
    )
    np.testing.assert_allclose(
        frames.ecef_to_geodetic(frames.geodetic_to_ecef(llh)), llh, atol=1e-7
    )
    ref = np.array([22.3, 114.18, 5.0])
    enu = rng.normal(0, 100, (50, 3))
    back = frames.ecef_to_enu(frames.enu_to_ecef(enu, ref), ref)
    np.testing.assert_allclose(back, enu, atol=1e-6)


def test_azel_cardinal_directions() -> None:
    ref = np.array([35.0, 139.0, 0.0])
    rx = frames.geodetic_to_ecef(ref)
    for enu, az, el in [
        ([0, 0, 1e7], None, 90.0),
        ([0, 1e7, 0], 0.0, 0.0),
        ([1e7, 0, 0], 90.0, 0.0),
        ([-1e7, 0, 1e7], 270.0, 45.0),
    ]:
        sv = frames.enu_to_ecef(np.array(enu, dtype=float), ref)
        a, e = frames.azel(rx, sv)
        assert abs(float(e) - el) < 1e-6
        if az is not None:
            assert abs(float(a) - az) < 1e-6
