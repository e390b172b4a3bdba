import datetime as dt

import numpy as np

from fgnss.gnss import time as gt


def test_week_tow_known_values() -> None:
    # UrbanNav TST first epoch: 2019-04-28 12:44:34 GPST is GPS week 2051, TOW 45874 s
    t = gt.calendar_to_gpst_ns(2019, 4, 28, 12, 44, 34.0)
    week, tow = gt.week_tow(t)
    assert int(week) == 2051 and float(tow) == 45874.0
    # the GPS epoch and the 1024-week rollover of 1999-08-22
    assert gt.calendar_to_gpst_ns(1980, 1, 6, 0, 0, 0.0) == 0
    assert int(gt.week_tow(gt.calendar_to_gpst_ns(1999, 8, 22, 0, 0, 0.0))[0]) == 1024


def test_week_tow_round_trip_sub_ns() -> None:
    weeks = np.array([1316, 2051, 2414])
    tows = np.array([518400.0, 45873.997, 604799.999999999])
    w, t = gt.week_tow(gt.from_week_tow(weeks, tows))
    assert np.array_equal(w, weeks)
    assert np.max(np.abs(t - tows)) < 1e-9


def test_leap_seconds() -> None:
    assert gt.leap_seconds_at_utc(dt.datetime(2016, 12, 31, 23, 59, 59)) == 17
    assert gt.leap_seconds_at_utc(dt.datetime(2017, 1, 1)) == 18
    assert gt.leap_seconds_at_utc(dt.datetime(2005, 4, 2)) == 13
    t_utc = gt.datetime_to_ns(dt.datetime(2019, 4, 28, 12, 0, 0))
    assert gt.utc_to_gpst_ns(t_utc) - t_utc == 18 * gt.NS_PER_S
    assert gt.gpst_to_utc_ns(gt.utc_to_gpst_ns(t_utc)) == t_utc


def test_bdt() -> None:
    # BDT epoch 2006-01-01 00:00:00 BDT = GPS week 1356, TOW 14 s
    t = gt.bdt_week_sow_to_gpst_ns(0, 0.0)
    w, tow = gt.week_tow(t)
    assert int(w) == 1356 and float(tow) == 14.0
    assert int(gt.gpst_to_bdt_ns(t)) == gt.from_week_tow(1356, 0.0)


def test_unix_round_trip() -> None:
    # 2019-04-28 12:44:16 UTC (ROS stamp) is 12:44:34 GPST
    unix_ns = int(dt.datetime(2019, 4, 28, 12, 44, 16, tzinfo=dt.UTC).timestamp()) * gt.NS_PER_S
    t = gt.unix_to_gpst_ns(unix_ns)
    assert t == gt.calendar_to_gpst_ns(2019, 4, 28, 12, 44, 34.0)
    assert gt.gpst_to_unix_ns(t) == unix_ns
