"""Propagation corrections: Sagnac, Klobuchar (GPS and BeiDou forms), Saastamoinen.

All functions are vectorised and return delays in metres on the signal they are asked for.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from fgnss.gnss.constants import CLIGHT_MPS, OMGE_GPS_RADPS

FloatArray = npt.NDArray[np.float64]

# RTKLIB's fallback coefficients (2004/1/1) when a file carries none
KLOBUCHAR_DEFAULT = np.array(
    [0.1118e-07, -0.7451e-08, -0.5961e-07, 0.1192e-06, 0.1167e06, -0.2294e06, -0.1311e06, 0.1049e07]
)


def sagnac_m(x_sv_ecef_m: FloatArray, x_rx_ecef_m: FloatArray) -> FloatArray:
    """Earth-rotation (Sagnac) range correction (m): omega_e (x_s y_r - y_s x_r) / c."""
    return np.asarray(
        OMGE_GPS_RADPS
        * (x_sv_ecef_m[..., 0] * x_rx_ecef_m[..., 1] - x_sv_ecef_m[..., 1] * x_rx_ecef_m[..., 0])
        / CLIGHT_MPS
    )


def klobuchar_gps_m(
    tow_s: npt.ArrayLike,
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    az_deg: npt.ArrayLike,
    el_deg: npt.ArrayLike,
    coeffs: npt.ArrayLike,
) -> FloatArray:
    """GPS L1 ionospheric delay (m) of the broadcast Klobuchar model (IS-GPS-200 20.3.3.5.2.5).

    `coeffs` = alpha0..3, beta0..3 (broadcast units, semicircles). Zero below the horizon.
    """
    c = np.asarray(coeffs, dtype=np.float64)
    if not np.any(c):
        c = KLOBUCHAR_DEFAULT
    el_sc = np.asarray(el_deg, dtype=np.float64) / 180.0
    az = np.radians(np.asarray(az_deg, dtype=np.float64))
    psi = 0.0137 / (el_sc + 0.11) - 0.022
    phi_i = np.clip(np.asarray(lat_deg) / 180.0 + psi * np.cos(az), -0.416, 0.416)
    lam_i = np.asarray(lon_deg) / 180.0 + psi * np.sin(az) / np.cos(phi_i * np.pi)
    phi_m = phi_i + 0.064 * np.cos((lam_i - 1.617) * np.pi)
    t = np.mod(43200.0 * lam_i + np.asarray(tow_s, dtype=np.float64), 86400.0)
    f = 1.0 + 16.0 * (0.53 - el_sc) ** 3
    amp = np.maximum(c[0] + phi_m * (c[1] + phi_m * (c[2] + phi_m * c[3])), 0.0)
    per = np.maximum(c[4] + phi_m * (c[5] + phi_m * (c[6] + phi_m * c[7])), 72000.0)
    x = 2.0 * np.pi * (t - 50400.0) / per
    delay = np.where(np.abs(x) < 1.57, 5e-9 + amp * (1.0 + x * x * (-0.5 + x * x / 24.0)), 5e-9)
    return np.asarray(np.where(el_sc > 0, CLIGHT_MPS * f * delay, 0.0))


def klobuchar_bds_m(
    sow_bdt_s: npt.ArrayLike,
    lat_deg: npt.ArrayLike,
    lon_deg: npt.ArrayLike,
    az_deg: npt.ArrayLike,
    el_deg: npt.ArrayLike,
    coeffs: npt.ArrayLike,
) -> FloatArray:
    """BeiDou B1I ionospheric delay (m) of the BDS broadcast model (BDS-SIS-ICD-B1I 5.2.4.7).

    Differs from the GPS form: ionospheric pierce point on a 375 km shell, geographic latitude
    of the pierce point, period clamped to [72000, 172800] s, and a spherical slant factor.
    """
    c = np.asarray(coeffs, dtype=np.float64)
    r_e, h_ion = 6378.0, 375.0
    el = np.radians(np.asarray(el_deg, dtype=np.float64))
    az = np.radians(np.asarray(az_deg, dtype=np.float64))
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    k = r_e / (r_e + h_ion) * np.cos(el)
    psi = np.pi / 2.0 - el - np.arcsin(k)
    phi_m = np.arcsin(np.sin(lat) * np.cos(psi) + np.cos(lat) * np.sin(psi) * np.cos(az))
    lam_m = lon + np.arcsin(np.sin(psi) * np.sin(az) / np.cos(phi_m))
    t = np.mod(np.asarray(sow_bdt_s, dtype=np.float64) + lam_m * 43200.0 / np.pi, 86400.0)
    p = np.abs(phi_m / np.pi)  # semicircles
    a2 = np.maximum(c[0] + p * (c[1] + p * (c[2] + p * c[3])), 0.0)
    a4 = np.clip(c[4] + p * (c[5] + p * (c[6] + p * c[7])), 72000.0, 172800.0)
    iz = np.where(
        np.abs(t - 50400.0) < a4 / 4.0, 5e-9 + a2 * np.cos(2.0 * np.pi * (t - 50400.0) / a4), 5e-9
    )
    slant = 1.0 / np.sqrt(1.0 - k * k)
    return np.asarray(np.where(el > 0, CLIGHT_MPS * slant * iz, 0.0))


def saastamoinen_m(
    lat_deg: npt.ArrayLike, h_m: npt.ArrayLike, el_deg: npt.ArrayLike, humidity: float = 0.7
) -> FloatArray:
    """Saastamoinen tropospheric delay (m) with the standard atmosphere (RTKLIB's tropmodel).

    Heights outside [-100 m, 10 km] or satellites below the horizon give 0.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    h_raw = np.asarray(h_m, dtype=np.float64)
    el = np.radians(np.asarray(el_deg, dtype=np.float64))
    h = np.clip(h_raw, 0.0, 1e4)
    pres = 1013.25 * (1.0 - 2.2557e-5 * h) ** 5.2568
    temp = 15.0 - 6.5e-3 * h + 273.16
    e = 6.108 * humidity * np.exp((17.15 * temp - 4684.0) / (temp - 38.45))
    z = np.pi / 2.0 - el
    trph = 0.0022768 * pres / (1.0 - 0.00266 * np.cos(2.0 * lat) - 0.00028 * h / 1e3) / np.cos(z)
    trpw = 0.002277 * (1255.0 / temp + 0.05) * e / np.cos(z)
    ok = (h_raw >= -100.0) & (h_raw <= 1e4) & (el > 0)
    return np.asarray(np.where(ok, trph + trpw, 0.0))
