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


def test_group_delay_and_ionosphere_belong_to_the_signal_used() -> None:
    """ICD mode: each fallback signal gets its own group delay and ionosphere scaling;
    compat: RTKLIB's first-frequency rules (BGD E5b, TGD1 only for B1I code I)."""
    import numpy as np

    from fgnss.gnss import constants as k
    from fgnss.gnss.observables import group_delay_s

    sys = np.array(["G", "G", "E", "E", "E", "E", "C", "C", "C", "C"])
    code = np.array(["C1C", "C2W", "C1C", "C1C", "C5Q", "C7Q", "C2I", "C7I", "C6I", "C2X"])
    l1, l2, l5, e5b = k.FREQ_L1_HZ, k.FREQ_L2_HZ, k.FREQ_L5_HZ, k.FREQ_E5B_HZ
    f = np.array([l1, l2, l1, l1, l5, e5b, k.FREQ_B1I_HZ, e5b, k.FREQ_B3I_HZ, k.FREQ_B1I_HZ])
    nav = np.array(["inav", "inav", "inav", "fnav", "fnav", "inav", "", "", "", ""])
    t1 = np.full(10, 2e-9)  # TGD / BGD(E1,E5a) / TGD1
    t2 = np.full(10, 3e-9)  # IODC / BGD(E1,E5b) / TGD2
    g5 = (k.FREQ_L1_HZ / k.FREQ_L5_HZ) ** 2
    g7 = (k.FREQ_L1_HZ / k.FREQ_E5B_HZ) ** 2
    g2 = (k.FREQ_L1_HZ / k.FREQ_L2_HZ) ** 2
    icd = group_delay_s(sys, code, f, t1, t2, nav, rtklib=False)
    np.testing.assert_allclose(
        icd, [2e-9, g2 * 2e-9, 3e-9, 2e-9, g5 * 2e-9, g7 * 3e-9, 2e-9, 3e-9, 0.0, 2e-9]
    )
    rtk = group_delay_s(sys, code, f, t1, t2, nav, rtklib=True)
    np.testing.assert_allclose(rtk, [2e-9, 2e-9, 3e-9, 3e-9, 3e-9, 3e-9, 2e-9, 0.0, 0.0, 0.0])


def test_ionosphere_scaling_per_signal_and_model(dataset) -> None:  # type: ignore[no-untyped-def]
    """BeiDou B1I: the BeiDou model at its own frequency (ICD) or the GPS model scaled to B1
    (RTKLIB); the variance scale is the delay scale squared (ICD) or (f1/f)^2 once (RTKLIB)."""
    import numpy as np

    from fgnss.config import load_config
    from fgnss.gnss import constants as k
    from fgnss.gnss.observables import IONO_BDS, prepare_epochs
    from fgnss.gnss.rinex import read_obs
    from fgnss.gnss.rinex_nav import read_navs

    d = dataset("tst2019")
    obs = read_obs(d / "COM3_190428_124409.obs")
    nav = read_navs([d / "hksc1180.19n", d / "hksc1180.19b"])
    for preset in (None, "rtklib"):
        cfg = load_config(preset, ["gnss.systems=[G,C]"])
        b = prepare_epochs(obs, nav, cfg.gnss)
        c = b.valid & (b.sys == "C")
        if preset is None:
            assert np.all(b.iono_model[c] == IONO_BDS)
            np.testing.assert_allclose(b.iono_scale[c], 1.0)
            np.testing.assert_allclose(b.iono_var_scale[c], 1.0)
        else:
            s = (k.FREQ_L1_HZ / k.FREQ_B1I_HZ) ** 2
            np.testing.assert_allclose(b.iono_scale[c], s)
            np.testing.assert_allclose(b.iono_var_scale[c], s)


def test_chi_square_quantiles_equal_scipys() -> None:
    import numpy as np
    from scipy.stats import chi2

    from fgnss.gnss.fde import RTKLIB_CHISQR, chi2_quantile

    for alpha in (0.001, 0.01, 0.05):
        d = np.arange(1, 121)
        ours = np.array([chi2_quantile(alpha, int(k)) for k in d])
        np.testing.assert_allclose(ours, chi2.isf(alpha, d), rtol=1e-9)
    # RTKLIB's table: these quantiles to 0.1 up to 30 dof, coarser (within 1.5) above
    q = np.array([chi2_quantile(0.001, k) for k in range(1, 101)])
    assert np.max(np.abs(RTKLIB_CHISQR[:30] - q[:30])) < 0.06  # then it drifts by up to 0.4
    assert np.max(np.abs(RTKLIB_CHISQR - q)) < 1.5
