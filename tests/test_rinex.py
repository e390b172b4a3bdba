from pathlib import Path

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.errors import NavigationError, RinexError
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_nav, read_navs

REPO = Path(__file__).resolve().parent.parent
GEONET = REPO / "datasets" / "geonet0759"

RNX3 = """\
     3.04           OBSERVATION DATA    M                   RINEX VERSION / TYPE
 -2419215.8865  5385498.5603  2405403.6314                  APPROX POSITION XYZ
G    2 C1C S1C                                              SYS / # / OBS TYPES
C    2 C2I S2I                                              SYS / # / OBS TYPES
  2019     4    28    12    44   33.9970000     GPS         TIME OF FIRST OBS
                                                            END OF HEADER
> 2019 04 28 12 44 33.9970000  0  2
G02  21600712.022          27.000
C11  22238239.302          20.000
> 2019 04 28 12 44 34.9970000  0  2
G02  21600627.834          26.000
C11  22238471.749          19.000
"""


def write(tmp_path: Path, text: str, name: str = "x.obs") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_rinex3_small_file_values(tmp_path: Path) -> None:
    obs = read_obs(write(tmp_path, RNX3))
    assert obs.n_epochs == 2 and obs.types == ["C1C", "S1C", "C2I", "S2I"]
    assert list(obs.sat_sys) == ["G", "C", "G", "C"] and list(obs.sat_prn) == [2, 11, 2, 11]
    assert obs.column("C1C")[0] == 21600712.022 and np.isnan(obs.column("C1C")[1])
    assert obs.column("S2I")[3] == 19.0
    np.testing.assert_allclose(obs.header.approx_xyz_m, [-2419215.8865, 5385498.5603, 2405403.6314])


def test_rinex2_geonet_header_events_and_counts() -> None:
    obs = read_obs(GEONET / "07590920.05o")
    assert obs.n_epochs == 120  # 1 h at 30 s; the file's event records (flag 4) are skipped
    assert obs.types == ["L1", "C1", "L2", "P2"] and not obs.warnings
    assert obs.column("C1")[0] == 24767686.375
    nav = read_nav(GEONET / "07590920.05n")
    np.testing.assert_allclose(nav.iono["GPS"][:2], [1.1180e-08, 1.4900e-08])
    assert nav.leap_seconds == 13 and set(nav.kepler.sys) == {"G"}


def test_rinex3_real_files(dataset) -> None:  # type: ignore[no-untyped-def]
    d = dataset("tst2019")
    obs = read_obs(d / "COM3_190428_124409.obs")
    assert obs.n_epochs == 1760 and obs.values.shape == (26146, 8)
    nav = read_navs([d / "hksc1180.19n", d / "hksc1180.19b"])
    assert {"GPS", "BDS"} <= set(nav.iono) and nav.leap_seconds == 18
    np.testing.assert_allclose(nav.iono["BDS"][4], 1.2493e05)
    # merging a file with itself adds nothing
    assert len(read_navs([d / "hksc1180.19n", d / "hksc1180.19n"]).kepler) == len(
        read_nav(d / "hksc1180.19n").kepler
    )


def test_observation_code_is_configurable(dataset) -> None:  # type: ignore[no-untyped-def]
    d = dataset("ionplans2018_exper1")  # RINEX 3.02 with BeiDou B1I written as C1I
    obs = read_obs(d / "COM3_171211_115413.obs")
    nav = read_navs([d / "hksc345m.17n", d / "hksc345m.17b"])
    b = prepare_epochs(obs, nav, load_config(None, []).gnss)
    assert set(b.code[b.sys == "C"]) == {"C1I"}
    cfg = load_config(None, ["gnss.codes.C=[C2I]"]).gnss
    b2 = prepare_epochs(obs, nav, cfg)
    assert np.all(b2.reason[b2.sys == "C"] == "no_signal")


# ------------------------------------------------------------------ bad input
def test_empty_file(tmp_path: Path) -> None:
    with pytest.raises(RinexError, match=r"x\.obs: file is empty"):
        read_obs(write(tmp_path, ""))


def test_wrong_version_line(tmp_path: Path) -> None:
    with pytest.raises(RinexError, match=r"x\.obs:1: .*RINEX VERSION"):
        read_obs(write(tmp_path, "hello world\n" + RNX3))
    with pytest.raises(RinexError, match=r"x\.obs:1: RINEX version 5\.0 is not supported"):
        read_obs(write(tmp_path, RNX3.replace("     3.04", "     5.00", 1)))


def test_truncated_file_keeps_complete_epochs(tmp_path: Path) -> None:
    text = RNX3.rsplit("\n", 2)[0] + "\n"  # drop the last satellite line
    obs = read_obs(write(tmp_path, text))
    assert obs.epoch_status[0] == ""
    assert obs.epoch_status[1].startswith("corrupt_record: x.obs:10")
    assert any("truncated" in w and "x.obs:10" in w for w in obs.warnings)
    assert np.all(obs.sat_epoch == 0)  # the damaged epoch's rows are not used


def test_wrong_satellite_count(tmp_path: Path) -> None:
    text = RNX3.replace("33.9970000  0  2", "33.9970000  0  3")
    obs = read_obs(write(tmp_path, text))
    assert obs.epoch_status[0].startswith("corrupt_record: x.obs:7")
    assert any("announces 3 satellites but line 10 starts a new epoch" in w for w in obs.warnings)
    assert obs.epoch_status[1] == "" and list(obs.sat_epoch) == [1, 1]


def test_rinex2_wrong_satellite_count(tmp_path: Path) -> None:
    lines = (GEONET / "07590920.05o").read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith(" 05  4  2  0  0 30.0"))
    lines[i] = lines[i].replace("0  8G", "0  9G")
    obs = read_obs(write(tmp_path, "\n".join(lines) + "\n", "g.05o"))
    assert obs.epoch_status[1].startswith(f"corrupt_record: g.05o:{i + 1}")
    assert obs.n_epochs == 120 and sum(1 for s in obs.epoch_status if s) == 1


def test_the_time_system_is_read_where_a_writer_shifted_it(tmp_path: Path) -> None:
    """TIME OF FIRST OBS is (5I6, F13.7, 5X, A3); a writer that widens the seconds by a
    column puts "GPS" at columns 50-52 (column 49-51 then read "GP" and the file was refused
    as an unknown time system). Another system is still refused, by its name."""
    first = "  2019     4    28    12    44   33.9970000     GPS         TIME OF FIRST OBS"
    shifted = "  2019     4    28    12    44    33.9970000     GPS        TIME OF FIRST OBS"
    assert first in RNX3 and len(shifted) == len(first)
    obs = read_obs(write(tmp_path, RNX3.replace(first, shifted)))
    assert obs.header.time_system == "GPS" and obs.n_epochs == 2
    glo = first.replace("GPS", "GLO")
    with pytest.raises(RinexError, match="time system GLO is not supported"):
        read_obs(write(tmp_path, RNX3.replace(first, glo), "glo.obs"))


def test_beidou_time_tags_are_read_as_gpst(tmp_path: Path) -> None:
    """Epochs tagged in BDT (named, or a BeiDou-only file's default) are GPST + 14 s; a
    GLONASS-only file's default (GLO: UTC) is refused by name."""
    first = "  2019     4    28    12    44   33.9970000     GPS         TIME OF FIRST OBS"
    gps = read_obs(write(tmp_path, RNX3)).epoch_time_ns
    bdt = read_obs(write(tmp_path, RNX3.replace(first, first.replace("GPS", "BDT")), "b.obs"))
    assert np.array_equal(bdt.epoch_time_ns - gps, [14 * 10**9] * 2)
    c_only = RNX3.replace("M                   RINEX", "C                   RINEX")
    c_only = c_only.replace(first, first.replace("GPS", "   "))
    assert read_obs(write(tmp_path, c_only, "c.obs")).header.time_system == "BDT"
    r_only = c_only.replace("C                   RINEX", "R                   RINEX")
    with pytest.raises(RinexError, match="time system GLO is not supported"):
        read_obs(write(tmp_path, r_only, "r.obs"))


def test_a_header_whose_type_count_and_list_disagree(tmp_path: Path) -> None:
    """The names listed name the fields, warned. RINEX 2, where the count sets a record's
    lines (five fields a line): a count and a list that lay the records out differently
    are refused, naming the header record."""
    lines = (GEONET / "07590920.05o").read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln[60:].strip() == "# / TYPES OF OBSERV")
    assert lines[i][:6] == "     4" and lines[i][6:36].split() == ["L1", "C1", "L2", "P2"]

    def with_types(line: str, name: str) -> Path:
        return write(tmp_path, "\n".join([*lines[:i], line, *lines[i + 1 :]]) + "\n", name)

    obs = read_obs(with_types(lines[i][:36] + "    S1" + lines[i][42:], "a.05o"))  # 4, 5 listed
    assert obs.types == ["L1", "C1", "L2", "P2", "S1"] and obs.column("C1")[0] == 24767686.375
    assert np.all(np.isnan(obs.column("S1")))  # a name with no field: no value
    assert any("counts 4 observation types but lists 5; read as the 5" in w for w in obs.warnings)
    obs = read_obs(with_types("     3" + lines[i][6:], "b.05o"))  # 3 counted, 4 listed
    assert obs.column("P2")[0] == read_obs(GEONET / "07590920.05o").column("P2")[0]
    with pytest.raises(RinexError, match=r"counts 6 observation types but lists 4: the rec"):
        read_obs(with_types("     6" + lines[i][6:], "c.05o"))  # two lines a record, or one?
    obs = read_obs(write(tmp_path, RNX3.replace("G    2 C1C S1C", "G    3 C1C S1C"), "d.obs"))
    assert obs.column("C1C")[0] == 21600712.022
    assert any("SYS / # / OBS TYPES G counts 3 observation types but lists 2" in w
               for w in obs.warnings)  # fmt: skip


def test_corrupt_nav_field(tmp_path: Path) -> None:
    text = (
        (GEONET / "07590920.05n").read_text().replace("5.153636478420D+03", "5.15363x478420D+03", 1)
    )
    p = write(tmp_path, text, "bad.05n")
    with pytest.raises(
        RinexError, match=r"bad\.05n:15: G01 2005-04-02 02:00: field 10 .* not a number"
    ):
        read_nav(p, strict=True)
    nav = read_nav(p)
    assert len(nav.kepler) == 161 and "bad.05n:15" in nav.warnings[0]  # the damaged line


def test_no_nav_for_a_system(tmp_path: Path) -> None:
    obs = read_obs(write(tmp_path, RNX3))
    nav = read_nav(GEONET / "07590920.05n")  # GPS only, and from 2005
    cfg = load_config(None, ["gnss.systems=[C]"]).gnss
    with pytest.raises(NavigationError, match="no navigation data for the configured systems"):
        prepare_epochs(obs, nav, cfg)
    b = prepare_epochs(obs, nav, load_config(None, ["gnss.systems=[G,C]"]).gnss)
    assert any("no navigation data for system C" in w for w in b.warnings)
    assert set(b.reason[b.sys == "C"]) == {"no_ephemeris"}


def test_vectorised_fields_equal_float_bit_for_bit() -> None:
    """Every F14.3 field parsed in numpy is the double `float()` gives; other forms go
    through `float()`; blanks are NaN; a field that is not a number is reported."""
    from fgnss.gnss.rinex_fields import parse_fields

    rng = np.random.default_rng(3)
    ints = rng.integers(-(10**12), 10**13, 5000)
    texts = [f"{v / 1000:14.3f}" for v in ints] + [
        "       -0.000",
        "          .125",
        "         -.250",
        "   1.25e+03   ",
        "  +12.5       ",
        "\t\t",
        "              ",
        "  0.1234567891",
    ]
    rec = [t.ljust(14) + "1" + "7" for t in texts]  # LLI 1, strength 7
    values, lli, bad = parse_fields([*rec, "  12.3x45     "], 1)
    want = [float(t) if t.strip() else np.nan for t in texts]
    got = values[: len(texts), 0]
    assert np.array_equal(np.array(want).view(np.int64), got.view(np.int64))
    n = len(texts)
    assert np.all(lli[: n - 3, 0] == 1) and list(lli[n - 3 :, 0]) == [0, 0, 1, 0]
    assert bad == [(len(texts), 0, "  12.3x45     ")] and np.isnan(values[-1, 0])


def test_a_field_that_is_not_a_number_costs_its_epoch(tmp_path: Path) -> None:
    text = RNX3.replace("21600627.834", "216006x7.834")
    obs = read_obs(write(tmp_path, text))
    assert obs.n_epochs == 2 and obs.epoch_status[1] == "corrupt_record: x.obs:10"
    assert list(obs.sat_epoch) == [0, 0] and obs.values[1, 2] == 22238239.302
    assert any("x.obs:11" in w and "'216006x7.834' is not a number" in w for w in obs.warnings)
