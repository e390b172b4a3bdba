"""GNSS time scales.

Inside fgnss time is GPS time as integer nanoseconds since the GPS epoch
(1980-01-06 00:00:00 GPST); week/second-of-week pairs are derived from it.
BDT = GPST - 14 s; UTC = GPST - leap seconds; Galileo GST is aligned with GPST.
"""

from __future__ import annotations

import datetime as dt

import numpy as np
import numpy.typing as npt

NS_PER_S = 1_000_000_000
SECONDS_PER_WEEK = 604_800
GPS_EPOCH = dt.datetime(1980, 1, 6)
BDT_MINUS_GPST_S = -14
BDT_WEEK_OFFSET = 1356  # GPS week of the BDT epoch, 2006-01-01
GAL_WEEK_OFFSET = 1024  # GST week 0 started at GPS week 1024 (broadcast GST weeks roll over 4096)

# (UTC instant the offset took effect, GPST - UTC in seconds)
_LEAP_TABLE: tuple[tuple[dt.datetime, int], ...] = (
    (dt.datetime(1981, 7, 1), 1),
    (dt.datetime(1982, 7, 1), 2),
    (dt.datetime(1983, 7, 1), 3),
    (dt.datetime(1985, 7, 1), 4),
    (dt.datetime(1988, 1, 1), 5),
    (dt.datetime(1990, 1, 1), 6),
    (dt.datetime(1991, 1, 1), 7),
    (dt.datetime(1992, 7, 1), 8),
    (dt.datetime(1993, 7, 1), 9),
    (dt.datetime(1994, 7, 1), 10),
    (dt.datetime(1996, 1, 1), 11),
    (dt.datetime(1997, 7, 1), 12),
    (dt.datetime(1999, 1, 1), 13),
    (dt.datetime(2006, 1, 1), 14),
    (dt.datetime(2009, 1, 1), 15),
    (dt.datetime(2012, 7, 1), 16),
    (dt.datetime(2015, 7, 1), 17),
    (dt.datetime(2017, 1, 1), 18),
)


def calendar_to_gpst_ns(
    year: int, month: int, day: int, hour: int, minute: int, second: float
) -> int:
    """Calendar date in a GPS-aligned scale to integer ns since the GPS epoch."""
    days = (dt.date(year, month, day) - GPS_EPOCH.date()).days
    whole = int(second)
    frac_ns = round((second - whole) * NS_PER_S)
    return ((days * 86400 + hour * 3600 + minute * 60 + whole) * NS_PER_S) + frac_ns


def datetime_to_ns(t: dt.datetime) -> int:
    """Naive datetime (same scale as the result) to ns since 1980-01-06."""
    return calendar_to_gpst_ns(
        t.year, t.month, t.day, t.hour, t.minute, t.second + t.microsecond * 1e-6
    )


def ns_to_datetime(t_ns: int) -> dt.datetime:
    """ns since 1980-01-06 to a naive datetime in the same scale (microsecond resolution)."""
    return GPS_EPOCH + dt.timedelta(microseconds=int(t_ns) // 1000)


def week_tow(t_ns: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """GPS week and seconds of week of GPST ns."""
    t = np.asarray(t_ns, dtype=np.int64)
    week = t // (SECONDS_PER_WEEK * NS_PER_S)
    tow = (t - week * SECONDS_PER_WEEK * NS_PER_S) / NS_PER_S
    return week, tow


def from_week_tow(week: npt.ArrayLike, tow_s: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """GPST ns from GPS week and seconds of week (rounded to the ns)."""
    w = np.asarray(week, dtype=np.int64)
    tow = np.asarray(tow_s, dtype=np.float64)
    whole = np.floor(tow).astype(np.int64)
    frac = np.round((tow - whole) * NS_PER_S).astype(np.int64)
    return (w * SECONDS_PER_WEEK + whole) * NS_PER_S + frac


def leap_seconds_at_utc(t_utc: dt.datetime) -> int:
    """GPST - UTC (s) in force at a UTC instant (0 before 1981-07-01)."""
    n = 0
    for start, leap in _LEAP_TABLE:
        if t_utc >= start:
            n = leap
    return n


def leap_seconds_at_gpst_ns(t_ns: int) -> int:
    """GPST - UTC (s) in force at a GPST instant."""
    t_gps = ns_to_datetime(t_ns)
    n = 0
    for start, leap in _LEAP_TABLE:
        if t_gps >= start + dt.timedelta(seconds=leap):
            n = leap
    return n


def utc_to_gpst_ns(t_utc_ns: int) -> int:
    """UTC (ns since 1980-01-06 UTC) to GPST ns."""
    return t_utc_ns + leap_seconds_at_utc(ns_to_datetime(t_utc_ns)) * NS_PER_S


def gpst_to_utc_ns(t_gpst_ns: int) -> int:
    """GPST ns to UTC ns since 1980-01-06 UTC."""
    return t_gpst_ns - leap_seconds_at_gpst_ns(t_gpst_ns) * NS_PER_S


def bdt_to_gpst_ns(t_bdt_ns: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """BDT (ns since 1980-01-06 on the BDT scale) to GPST ns: GPST = BDT + 14 s."""
    return np.asarray(t_bdt_ns, dtype=np.int64) - BDT_MINUS_GPST_S * NS_PER_S


def gpst_to_bdt_ns(t_gpst_ns: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """GPST ns to BDT ns: BDT = GPST - 14 s."""
    return np.asarray(t_gpst_ns, dtype=np.int64) + BDT_MINUS_GPST_S * NS_PER_S


def bdt_week_sow_to_gpst_ns(
    week_bdt: npt.ArrayLike, sow_bdt: npt.ArrayLike
) -> npt.NDArray[np.int64]:
    """BDT week/second-of-week to GPST ns."""
    w = np.asarray(week_bdt, dtype=np.int64) + BDT_WEEK_OFFSET
    return bdt_to_gpst_ns(from_week_tow(w, sow_bdt))


def unix_to_gpst_ns(t_unix_ns: int) -> int:
    """UTC Unix-epoch ns (ROS stamps) to GPST ns."""
    offset_ns = datetime_to_ns(dt.datetime(1970, 1, 1))  # negative: 1970 precedes 1980
    return utc_to_gpst_ns(t_unix_ns + offset_ns)


def gpst_to_unix_ns(t_gpst_ns: int) -> int:
    """GPST ns to UTC Unix-epoch ns."""
    offset_ns = datetime_to_ns(dt.datetime(1970, 1, 1))
    return gpst_to_utc_ns(t_gpst_ns) - offset_ns
