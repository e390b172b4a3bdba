"""Trajectory exports users already have tools for: KML (Google Earth), GeoJSON (QGIS,
geojson.io) and TUM (the `evo` trajectory evaluation tool). Written atomically."""

from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import numpy.typing as npt

from fgnss.gnss.frames import (
    ecef_to_enu,
    ecef_to_geodetic,
    enu_rotation,
    quat_xyzw_to_rotation,
    rotation_to_quat_xyzw,
)
from fgnss.gnss.time import from_week_tow, gpst_to_utc_ns, ns_to_datetime
from fgnss.io.results import atomic_write, printable

FloatArray = npt.NDArray[np.float64]

UNIX_MINUS_GPS_EPOCH_NS = 315_964_800 * 10**9  # 1980-01-06 - 1970-01-01
KML_COLOURS = ("ff0000ff", "ff00ff00", "ffff0000", "ff00ffff", "ffff00ff", "ffffff00")


def _good(x_ecef_m: FloatArray) -> npt.NDArray[np.bool_]:
    return np.all(np.isfinite(x_ecef_m), axis=1)


def _llh(x_ecef_m: FloatArray) -> FloatArray:
    return ecef_to_geodetic(np.where(np.isfinite(x_ecef_m), x_ecef_m, 0.0))


def _lonlath(p: FloatArray) -> list[float]:
    return [round(float(p[1]), 9), round(float(p[0]), 9), round(float(p[2]), 3)]


def _utc_iso(week: int, tow_s: float) -> str:
    t = int(from_week_tow(np.array([week]), np.array([tow_s]))[0])
    return ns_to_datetime(gpst_to_utc_ns(t)).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def write_kml(
    path: Path,
    name: str,
    week: npt.ArrayLike,
    tow_s: npt.ArrayLike,
    x_ecef_m: FloatArray,
    colour: str = KML_COLOURS[0],
) -> None:
    """The solved epochs as a track line plus time-stamped points (Google Earth's time
    slider plays the drive); `colour` is KML aabbggrr."""
    good = _good(x_ecef_m)
    llh = _llh(x_ecef_m)
    wk, tw = np.asarray(week), np.asarray(tow_s)
    coords = " ".join(f"{p[1]:.9f},{p[0]:.9f},{p[2]:.3f}" for p in llh[good])
    nm = escape(printable(name))
    with atomic_write(path) as f:
        f.write('<?xml version="1.0" encoding="UTF-8"?>\n')
        f.write('<kml xmlns="http://www.opengis.net/kml/2.2"><Document>\n')
        f.write(f"<name>{nm}</name>\n")
        f.write(
            f'<Style id="track"><LineStyle><color>{colour}</color><width>3</width></LineStyle>'
            f"</Style>\n"
            f'<Style id="fix"><IconStyle><color>{colour}</color><scale>0.4</scale><Icon><href>'
            "http://maps.google.com/mapfiles/kml/shapes/shaded_dot.png</href></Icon></IconStyle>"
            "<LabelStyle><scale>0</scale></LabelStyle></Style>\n"
        )
        if good.sum() >= 2:  # a LineString needs two positions
            f.write(
                f"<Placemark><name>{nm} track</name><styleUrl>#track</styleUrl><LineString>"
                f"<tessellate>1</tessellate><altitudeMode>clampToGround</altitudeMode>"
                f"<coordinates>{coords}</coordinates></LineString></Placemark>\n"
            )
        f.write(f"<Folder><name>{nm} fixes</name>\n")
        for i in np.flatnonzero(good):
            p = llh[i]
            f.write(
                # OGC KML 2.2 order: name, TimeStamp, styleUrl, geometry
                f"<Placemark><name>{tw[i]:.1f}</name><TimeStamp><when>"
                f"{_utc_iso(int(wk[i]), float(tw[i]))}</when></TimeStamp><styleUrl>#fix</styleUrl>"
                f"<Point><coordinates>{p[1]:.9f},{p[0]:.9f},{p[2]:.3f}</coordinates></Point>"
                "</Placemark>\n"
            )
        f.write("</Folder></Document></kml>\n")


def write_geojson(
    path: Path,
    name: str,
    week: npt.ArrayLike,
    tow_s: npt.ArrayLike,
    x_ecef_m: FloatArray,
    status: npt.ArrayLike,
    n_sats: npt.ArrayLike,
    error_3d_m: FloatArray | None = None,
) -> None:
    """A FeatureCollection: the track as a LineString and one Point per solved epoch with
    gps_week, tow_s, status, n_sats (and error_3d_m against truth when known)."""
    good = _good(x_ecef_m)
    llh = _llh(x_ecef_m)
    wk, tw, st, ns = (np.asarray(a) for a in (week, tow_s, status, n_sats))
    feats: list[dict[str, object]] = []
    if good.sum() >= 2:  # RFC 7946: a LineString has two or more positions
        feats.append(
            {
                "type": "Feature",
                "properties": {"name": name, "kind": "track"},
                "geometry": {"type": "LineString", "coordinates": [_lonlath(p) for p in llh[good]]},
            }
        )
    for i in np.flatnonzero(good):
        props: dict[str, object] = {
            "gps_week": int(wk[i]),
            "tow_s": round(float(tw[i]), 3),
            "status": str(st[i]),
            "n_sats": int(ns[i]),
        }
        if error_3d_m is not None and np.isfinite(error_3d_m[i]):
            props["error_3d_m"] = round(float(error_3d_m[i]), 3)
        p = llh[i]
        feats.append(
            {
                "type": "Feature",
                "properties": props,
                "geometry": {
                    "type": "Point",
                    "coordinates": _lonlath(p),
                },
            }
        )
    with atomic_write(path) as f:
        json.dump({"type": "FeatureCollection", "name": name, "features": feats}, f)
        f.write("\n")


def write_tum(
    path: Path,
    week: npt.ArrayLike,
    tow_s: npt.ArrayLike,
    x_ecef_m: FloatArray,
    origin_llh: FloatArray,
    quat_nav_body: FloatArray | None = None,
    ecef_r_nav: FloatArray | None = None,
    time_scale: str = "gpst",
) -> None:
    """TUM trajectory (`timestamp tx ty tz qx qy qz qw`, one line per solved epoch): ENU
    metres about `origin_llh` (the same origin for every method and the truth, so `evo_ape tum
    truth.tum fgo-ne.tum` compares them directly); the timestamp in GPST seconds since
    1980-01-06 (`time_scale` "gpst") or Unix UTC seconds ("unix"); the orientation the
    estimated body attitude (`quat_nav_body` in the nav frame whose axes in ECEF are
    `ecef_r_nav`, turned into the ENU frame at the origin), else the identity."""
    good = _good(x_ecef_m)
    enu = ecef_to_enu(np.where(good[:, None], x_ecef_m, 0.0), origin_llh)
    t_ns = from_week_tow(np.asarray(week), np.asarray(tow_s))
    if time_scale == "unix":
        t_ns = np.array([gpst_to_utc_ns(int(t)) for t in t_ns]) + UNIX_MINUS_GPS_EPOCH_NS
    t_s = np.asarray(t_ns, dtype=np.float64) * 1e-9
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (len(good), 1))
    if quat_nav_body is not None and ecef_r_nav is not None:
        r_enu_ecef = enu_rotation(np.array([origin_llh[0]]), np.array([origin_llh[1]]))[0]
        r_enu_nav = r_enu_ecef @ np.asarray(ecef_r_nav)
        have = np.all(np.isfinite(quat_nav_body), axis=1)
        for i in np.flatnonzero(have & good):
            quat[i] = rotation_to_quat_xyzw(r_enu_nav @ quat_xyzw_to_rotation(quat_nav_body[i]))
    with atomic_write(path) as f:
        for i in np.flatnonzero(good):
            e = enu[i]
            q = quat[i]
            f.write(
                f"{t_s[i]:.3f} {e[0]:.4f} {e[1]:.4f} {e[2]:.4f} "
                f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )
