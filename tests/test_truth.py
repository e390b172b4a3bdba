from pathlib import Path

import numpy as np
import pytest

from fgnss.errors import TruthError
from fgnss.gnss.time import from_week_tow
from fgnss.io.truth import parse_triplet, read_truth, static_truth_llh


def test_urbannav_layout_and_interpolation(tmp_path: Path) -> None:
    p = tmp_path / "gt.csv"
    p.write_text(
        "2051,46701,22.30115538,114.17900033,6.59589290\n2051,46702,22.30115530,114.17900034,6.58528151\n"
        "2051,46705,22.3,114.1,6.0\n"
    )
    t = read_truth(p)
    assert t.has_height and t.t_ns is not None and len(t.t_ns) == 3
    q = from_week_tow(
        np.array([2051, 2051, 2051, 2051]), np.array([46701.0, 46701.5, 46703.0, 46710.0])
    )
    v = t.at(q, max_gap_s=1.5)
    np.testing.assert_allclose(v[0], [22.30115538, 114.17900033, 6.59589290])
    np.testing.assert_allclose(v[1, 2], (6.59589290 + 6.58528151) / 2)
    assert np.all(np.isnan(v[2])) and np.all(np.isnan(v[3]))  # across a 3 s gap; outside


def test_static_sow_layout_takes_the_drive_week(tmp_path: Path) -> None:
    p = tmp_path / "gt.csv"
    p.write_text("129780,22.303953,114.181925\n129781,22.303953,114.181925\n")
    t = read_truth(p)
    assert not t.has_height and t.week_from_drive
    drive = from_week_tow(np.array([1979]), np.array([129780.003]))
    t2 = t.resolve_week(drive)
    assert t2.t_ns is not None and int(t2.t_ns[0]) == int(from_week_tow(1979, 129780.0))


def test_labelled_layout_and_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text("gps_week,tow_s,lat_deg,lon_deg,h_m\n2051,1.0,22.3,114.1,5.0\n")
    assert read_truth(p).has_height
    p.write_text("time,x,y\n1,2,3\n")
    with pytest.raises(TruthError, match="not a known truth layout"):
        read_truth(p)
    p.write_text("2051,46701,22.3,114.1,6.5\n2051,46702,22.3,abc,6.5\n")
    with pytest.raises(TruthError, match=r"t\.csv:2: not a number"):
        read_truth(p)
    p.write_text("2051,46701,114.1,22.3,6.5,1,2\n")
    with pytest.raises(TruthError, match="do not match a known truth layout"):
        read_truth(p)
    with pytest.raises(TruthError, match="--truth-ecef"):
        parse_triplet("1,2", "--truth-ecef")
    assert not static_truth_llh(parse_triplet("22.3,114.1", "--truth-llh")).has_height
