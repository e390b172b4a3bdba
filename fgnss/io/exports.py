"""Trajectory exports users already have tools for: KML (Google Earth), GeoJSON (QGIS,
geojson.io) and TUM (the `evo` trajectory evaluation tool). Written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fgnss.gnss.frames import (
    ecef_to_enu,
    ecef_to_geodetic,
    enu_rotation,
    quat_xyzw_to_rotation,
    rotation_to_quat_xyzw,
)
from fgnss.gnss.time import from_week_tow, gpst_to_utc_ns
from fgnss.io.results import atomic_write, printable, text_rows

FloatArray = npt.NDArray[np.float64]

UNIX_MINUS_GPS_EPOCH_NS = 315_964_800 * 10**9  # 1980-01-06 - 1970-01-01
GPS_EPOCH_UTC = np.datetime64("1980-01-06T00:00:00", "ns")
KML_COLOURS = ("ff0000ff", "ff00ff00", "ffff0000", "ff00ffff", "ffff00ff", "ffffff00")


def _xml_text(text: str) -> str:
    """`text` as XML character data (&, <, > escaped)."""
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _good(x_ecef_m: FloatArray) -> npt.NDArray[np.bool_]:
    return np.all(np.isfinite(x_ecef_m), axis=1)


def _llh(x_ecef_m: FloatArray) -> FloatArray:
    return ecef_to_geodetic(np.where(np.isfinite(x_ecef_m), x_ecef_m, 0.0))


def _lonlath(llh: FloatArray) -> list[list[float]]:
    """[lon_deg, lat_deg, h_m] per row, rounded to 1e-9 deg and 1 mm (GeoJSON order)."""
    out = np.stack([np.round(llh[:, 1], 9), np.round(llh[:, 0], 9), np.round(llh[:, 2], 3)], 1)
    return [list(map(float, row)) for row in out.tolist()]


def _utc_iso(week: npt.ArrayLike, tow_s: npt.ArrayLike) -> list[str]:
    """ISO 8601 UTC times (microseconds, `Z`) of GPS weeks and seconds of week."""
    t = from_week_tow(week, tow_s)
    if t.size == 0:
        return []
    lo, hi = int(t.min()), int(t.max())
    if gpst_to_utc_ns(lo) - lo == gpst_to_utc_ns(hi) - hi:  # one leap second count
        utc = t + (gpst_to_utc_ns(lo) - lo)
    else:
        utc = np.array([gpst_to_utc_ns(int(x)) for x in t], dtype=np.int64)
    stamps = GPS_EPOCH_UTC + utc.astype("timedelta64[ns]")
    return [f"{s}Z" for s in np.datetime_as_string(stamps, unit="us")]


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
    points = [f"{p[1]:.9f},{p[0]:.9f},{p[2]:.3f}" for p in llh[good].tolist()]
    coords = " ".join(points)
    when = _utc_iso(wk[good], tw[good])
    nm = _xml_text(printable(name))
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
        f.write(  # OGC KML 2.2 order: name, TimeStamp, styleUrl, geometry
            text_rows(
                "<Placemark><name>%.1f</name><TimeStamp><when>%s</when></TimeStamp>"
                "<styleUrl>#fix</styleUrl><Point><coordinates>%s</coordinates></Point>"
                "</Placemark>\n",
                tw[good].astype(np.float64),
                when,
                points,
            )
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
    coords = _lonlath(llh[good])
    if good.sum() >= 2:  # RFC 7946: a LineString has two or more positions
        feats.append(
            {
                "type": "Feature",
                "properties": {"name": name, "kind": "track"},
                "geometry": {"type": "LineString", "coordinates": coords},
            }
        )
    idx = np.flatnonzero(good)
    err = None if error_3d_m is None else np.round(np.asarray(error_3d_m, float)[idx], 3)
    rows = zip(
        wk[idx].tolist(), np.round(tw[idx].astype(float), 3).tolist(), st[idx].astype(str).tolist(),
        ns[idx].tolist(), coords, strict=True,
    )  # fmt: skip
    for j, (week_j, tow_j, st_j, ns_j, xyz) in enumerate(rows):
        props: dict[str, object] = {
            "gps_week": int(week_j),
            "tow_s": tow_j,
            "status": st_j,
            "n_sats": int(ns_j),
        }
        if err is not None and np.isfinite(err[j]):
            props["error_3d_m"] = float(err[j])
        point = {"type": "Point", "coordinates": xyz}
        feats.append({"type": "Feature", "properties": props, "geometry": point})
    text = json.dumps({"type": "FeatureCollection", "name": name, "features": feats})
    with atomic_write(path) as f:
        f.write(text + "\n")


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
    rows = np.flatnonzero(good)
    with atomic_write(path) as f:
        f.write(
            text_rows(
                "%.3f %.4f %.4f %.4f %.9f %.9f %.9f %.9f\n",
                t_s[rows],
                *enu[rows].T,
                *quat[rows].T,
            )
        )
