import numpy as np

from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.corrections import klobuchar_bds_m, klobuchar_gps_m, saastamoinen_m, sagnac_m


def test_saastamoinen_zenith_sea_level_known_value() -> None:
    # hydrostatic part at h = 0, lat 45 deg: 0.0022768 * 1013.25 = 2.30697 m; wet part with
    # 70 % humidity at 15 C (e = 11.93 hPa): 0.002277 * (1255/288.16 + 0.05) * e
    e = 6.108 * 0.7 * np.exp((17.15 * 288.16 - 4684.0) / (288.16 - 38.45))
    expect = 0.0022768 * 1013.25 + 0.002277 * (1255.0 / 288.16 + 0.05) * e
    got = float(saastamoinen_m(45.0, 0.0, 90.0))
    assert abs(got - expect) < 1e-9
    assert 2.3 < got < 2.5
    # 1/sin(el) mapping, zero below the horizon and above 10 km
    assert abs(float(saastamoinen_m(45.0, 0.0, 30.0)) - 2 * got) < 1e-9
    assert float(saastamoinen_m(45.0, 0.0, -1.0)) == 0.0
    assert float(saastamoinen_m(45.0, 2e4, 45.0)) == 0.0


def test_klobuchar_night_floor_and_day_peak() -> None:
    coeffs = [1.118e-08, 1.49e-08, -5.96e-08, -5.96e-08, 8.806e04, 1.638e04, -1.966e05, -1.311e05]
    # zenith at local midnight (lon 0, tow 0): the 5 ns floor times the slant factor
    f = 1.0 + 16.0 * (0.53 - 0.5) ** 3
    night = float(klobuchar_gps_m(0.0, 0.0, 0.0, 0.0, 90.0, coeffs))
    assert abs(night - CLIGHT_MPS * 5e-9 * f) < 1e-9
    day = float(klobuchar_gps_m(50400.0, 0.0, 0.0, 0.0, 90.0, coeffs))
    assert day > night
    low = float(klobuchar_gps_m(50400.0, 0.0, 0.0, 0.0, 10.0, coeffs))
    assert 2.5 < low / day < 3.5  # obliquity factor near 10 deg elevation
    assert float(klobuchar_gps_m(0.0, 0.0, 0.0, 0.0, -5.0, coeffs)) == 0.0


def test_klobuchar_bds_floor() -> None:
    c = [
        1.0245e-08,
        -7.4506e-09,
        -3.5763e-07,
        1.0729e-06,
        1.1264e05,
        -3.7683e05,
        3.8011e06,
        -4.1288e06,
    ]
    # at zenith and local night the BDS model gives 5 ns with slant factor 1
    assert abs(float(klobuchar_bds_m(0.0, 0.0, 0.0, 0.0, 90.0, c)) - CLIGHT_MPS * 5e-9) < 1e-6


def test_sagnac_magnitude() -> None:
    # satellite 90 deg east on the equator: -omega R_rx R_sv / c, about -41 m (RTKLIB sign)
    rx = np.array([6378137.0, 0.0, 0.0])
    sv = np.array([0.0, 26560e3, 0.0])
    assert abs(float(sagnac_m(sv, rx)) + 7.2921151467e-5 * 6378137.0 * 26560e3 / CLIGHT_MPS) < 1e-9
