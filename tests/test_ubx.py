"""u-blox logs against RTKLIB convbin's decode of the same files and independent counts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.gnss.ephemeris_types import KEPLER_FIELDS
from fgnss.gnss.epoch_solvers import solve_epochs
from fgnss.gnss.model import EpochSolverOptions
from fgnss.gnss.navmsg import bits_u, galileo_inav_word
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_nav
from fgnss.io.rtklib import read_rtklib_pos
from fgnss.io.ubx import read_ubx


def naive_ubx_count(data: bytes) -> tuple[int, int]:
    """Independent byte-by-byte sync + Fletcher-8 scan: (valid frames, failed candidates)."""
    ok = bad = 0
    i, n = 0, len(data)
    while i + 8 <= n:
        if data[i] == 0xB5 and data[i + 1] == 0x62:
            ln = data[i + 4] + 256 * data[i + 5]
            end = i + 8 + ln
            if ln <= 8192 and end <= n:
                a = b = 0
                for byte in data[i + 2 : i + 6 + ln]:
                    a = (a + byte) & 0xFF
                    b = (b + a) & 0xFF
                if a == data[end - 2] and b == data[end - 1]:
                    ok += 1
                    i = end
                    continue
            bad += 1
        i += 1
    return ok, bad


@pytest.fixture(scope="module")
def f9p(dataset):  # type: ignore[no-untyped-def]
    d = dataset("ubx")
    return d, read_ubx(d / "f9p_rawx_sfrbx.ubx")


def test_sfrbx_ephemerides_equal_convbin_field_by_field(f9p) -> None:  # type: ignore[no-untyped-def]
    d, log = f9p
    ref = read_nav(d / "f9p_rawx_sfrbx.convbin.nav")
    k, rk = log.nav.kepler, ref.kepler
    assert len(rk) == 7
    for i in range(len(rk)):
        j = np.flatnonzero((k.sys == rk.sys[i]) & (k.prn == rk.prn[i]) & (k.toe_ns == rk.toe_ns[i]))
        assert j.size == 1, (rk.sys[i], rk.prn[i])
        assert k.toc_ns[j[0]] == rk.toc_ns[i]
        for f in KEPLER_FIELDS:
            if f == "ttr_s":  # RTKLIB writes the receiver time of the last subframe it saw
                continue
            # RINEX prints 12 mantissa digits
            np.testing.assert_allclose(
                k[f][j[0]], rk[f][i], rtol=1e-11, atol=1e-25, err_msg=f"{rk.sys[i]}{rk.prn[i]} {f}"
            )
    g, rg = log.nav.glonass, ref.glonass
    assert len(rg) == 8
    for i in range(len(rg)):
        j = np.flatnonzero((g.prn == rg.prn[i]) & (g.toe_ns == rg.toe_ns[i]))
        assert j.size == 1
        for f in ("taun_s", "gamn", "svh", "freq_num", "age_d"):
            np.testing.assert_allclose(
                getattr(g, f)[j[0]], getattr(rg, f)[i], rtol=1e-11, atol=1e-20
            )
        for f in ("pos_m", "vel_mps", "acc_mps2"):  # km in RINEX with 12 digits
            np.testing.assert_allclose(
                getattr(g, f)[j[0]], getattr(rg, f)[i], rtol=1e-11, atol=1e-5
            )
    # Galileo I/NAV is decoded too (convbin 2.4.3 leaves it out): all pages CRC-checked
    assert {int(p) for p in k.prn[k.sys == "E"]} == {5, 15, 27, 30, 34}


def test_galileo_records_equal_convbin_with_inav_decoding(f9p) -> None:  # type: ignore[no-untyped-def]
    """The Galileo records against RTKLIB's own I/NAV decoder (8-word pages allowed) field by
    field. Two fields differ by design: `ttr_s` (RTKLIB writes the time of the last page it
    saw) and the data-source bits of E05, received on E5b-I: we write 516 (E5b-I, E5b/E1
    clock), RTKLIB marks every I/NAV record 513 (E1-B). Both have the I/NAV clock bit 9."""
    d, log = f9p
    ref = read_nav(d / "f9p_rawx_sfrbx.convbin_gal_logiono.nav").kepler
    k = log.nav.kepler
    gal = np.flatnonzero(ref.sys == "E")
    assert {int(p) for p in ref.prn[gal]} == {5, 15, 27, 30, 34}
    for i in gal:
        j = np.flatnonzero((k.sys == "E") & (k.prn == ref.prn[i]) & (k.toe_ns == ref.toe_ns[i]))
        assert j.size == 1 and k.toc_ns[j[0]] == ref.toc_ns[i]
        for f in KEPLER_FIELDS:
            if f == "ttr_s":
                continue
            if f == "codes":
                assert int(k[f][j[0]]) & 512 and int(ref[f][i]) & 512
                assert int(k[f][j[0]]) == (516 if ref.prn[i] == 5 else 513)
                continue
            np.testing.assert_allclose(
                k[f][j[0]], ref[f][i], rtol=1e-11, atol=1e-25, err_msg=f"E{ref.prn[i]} {f}"
            )


def test_rawx_equals_convbin_observations(f9p) -> None:  # type: ignore[no-untyped-def]
    d, log = f9p
    ours, ref = log.obs, read_obs(d / "f9p_rawx_sfrbx.convbin.obs")
    assert np.array_equal(ours.epoch_time_ns, ref.epoch_time_ns)

    def table(o):  # type: ignore[no-untyped-def]
        out = {}
        for r in range(o.values.shape[0]):
            for c, t in enumerate(o.types):
                v = o.values[r, c]
                if np.isfinite(v) and t[0] in "CS":
                    out[(int(o.sat_epoch[r]), str(o.sat_sys[r]), int(o.sat_prn[r]), t)] = v
        return out

    a, b = table(ours), table(ref)
    assert set(a) == set(b) and len(a) > 5000
    pr = np.array([abs(a[key] - b[key]) for key in a if key[3][0] == "C"])
    cn0 = np.array([abs(a[key] - b[key]) for key in a if key[3][0] == "S"])
    assert pr.max() <= 1e-3 and cn0.max() == 0.0


def test_rawx_matches_pyubx2_parse(f9p) -> None:  # type: ignore[no-untyped-def]
    from pyubx2 import UBXReader

    d, log = f9p
    with (d / "f9p_rawx_sfrbx.ubx").open("rb") as fh:
        msg = next(m for _, m in UBXReader(fh, protfilter=2) if m.identity == "RXM-RAWX")
    o = log.obs
    e0 = o.sat_epoch == 0
    for k in range(1, msg.numMeas + 1):
        if getattr(msg, f"gnssId_{k:02d}") != "GPS" or getattr(msg, f"sigId_{k:02d}") != "L1_C/A":
            continue
        prn = getattr(msg, f"svId_{k:02d}")
        row = np.flatnonzero(e0 & (o.sat_sys == "G") & (o.sat_prn == prn))[0]
        assert o.values[row, o.types.index("C1C")] == getattr(msg, f"prMes_{k:02d}")
        assert o.values[row, o.types.index("S1C")] == getattr(msg, f"cno_{k:02d}")


@pytest.mark.parametrize(
    "systems,pos",
    [
        ("[G,R,J,C]", "f9p_rawx_sfrbx.rtklib_spp_GREJC_logiono.pos"),  # RTKLIB b34: no Galileo
        ("[G,R,E,J,C]", "f9p_rawx_sfrbx.rtklib_spp_GREJC_gal_logiono.pos"),
    ],
)
def test_spp_from_the_ubx_log_alone_matches_rtklib(f9p, systems: str, pos: str) -> None:  # type: ignore[no-untyped-def]
    """The log alone (RAWX, SFRBX ephemerides and its own Klobuchar words) against RTKLIB
    2.4.3 on the same log converted by convbin -oi."""
    d, log = f9p
    assert log.nav.iono_source["GPS"].endswith("subframe 4 page 18")
    cfg = load_config("rtklib", [f"gnss.systems={systems}"])
    batch = prepare_epochs(log.obs, log.nav, cfg.gnss)
    assert batch.iono_info["G"]["source"] == log.nav.iono_source["GPS"]
    sol = solve_epochs(batch, cfg.gnss, cfg.solver, EpochSolverOptions(15.0, "rtklib"))
    ref = read_rtklib_pos(d / pos)
    j = np.searchsorted(batch.t_ns, ref.t_ns - 500_000_000)
    diff = np.linalg.norm(sol.x_ecef_m[j] - ref.x_ecef_m, axis=1)
    assert np.all(np.isfinite(diff)) and np.median(diff) <= 0.01 and diff.max() <= 0.02
    if "E" in systems:
        assert np.any(sol.used & (batch.sys == "E"))
    # RTKLIB's built-in ionosphere instead of the log's moves the fix by metres: the words count
    old = read_rtklib_pos(d / "f9p_rawx_sfrbx.rtklib_spp_GREJC.pos")
    assert np.median(np.linalg.norm(old.x_ecef_m - ref.x_ecef_m, axis=1)) > 1.0


def test_log_ionosphere_words_equal_convbin(f9p) -> None:  # type: ignore[no-untyped-def]
    """GPS subframe 4 page 18, BeiDou D1 subframe 1 and Galileo word 5 against the header
    convbin -oi wrote from the same log (RINEX prints 4 digits)."""
    d, log = f9p
    ref = read_nav(d / "f9p_rawx_sfrbx.convbin_gal_logiono.nav")
    for model in ("GPS", "BDS", "GAL"):
        np.testing.assert_allclose(log.nav.iono[model], ref.iono[model], rtol=5e-4)


def test_gpsd_log_nav_sat_and_comment_header(dataset) -> None:  # type: ignore[no-untyped-def]
    log = read_ubx(dataset("ubx") / "gpsd_ublox_glo_navsat.log")
    assert log.stats.by_type["NAV-SAT"] == 300 and log.stats.by_type["NAV-PVT"] == 299
    assert log.stats.other_bytes > 0  # the '#' header, skipped
    assert len(log.pvt) == 299 and log.nav_sat["el_deg"].size == log.stats.by_type["NAV-SAT-svs"]
    assert np.all(np.abs(log.nav_sat["el_deg"]) <= 90)


def test_mixed_rtcm_nmea_stream_counts_every_valid_frame(dataset) -> None:  # type: ignore[no-untyped-def]
    p = dataset("ubx") / "m8p_base_mixed_rtcm3.ubx"
    log = read_ubx(p)  # pyubx2 1.4.0 raises UnicodeDecodeError on this file
    ok, _ = naive_ubx_count(p.read_bytes())
    assert log.stats.frames == ok == 6481
    assert log.obs is not None and log.obs.n_epochs == 321
    assert log.stats.rtcm3 > 2000 and log.stats.nmea > 0


@pytest.mark.parametrize(
    "name,frames,field,count",
    [
        ("pygpsdata-BADCK2.log", 25, "bad_checksum", 2),
        ("pygpsdata-BADEOF1.log", 3, "truncated", 1),
        ("pygpsdata-BADHDR.log", 2, "other_bytes", 100),
    ],
)
def test_corrupt_fixtures_are_handled_and_counted(
    dataset, name: str, frames: int, field: str, count: int
) -> None:  # type: ignore[no-untyped-def]
    p = dataset("ubx") / name
    log = read_ubx(p)
    assert log.stats.frames == frames == naive_ubx_count(p.read_bytes())[0]
    assert getattr(log.stats, field) == count


def test_galileo_page_crc_rejects_a_flipped_bit() -> None:
    # a page that passes: build even/odd parts with a valid CRC from the real log, then flip
    from fgnss.gnss.navmsg import crc24q

    word = (2 << 122) | (123 << 112)  # word type 2, IOD 123
    even = (0 << 127) | (0 << 126) | ((word >> 16) << 14)
    odd = (1 << 127) | ((word & 0xFFFF) << 110)
    crc_bits = ((even >> 14) << 82) | (odd >> 46)
    odd |= crc24q(crc_bits.to_bytes(25, "big")) << 22
    v = (even << 128) | odd
    words = [(v >> (32 * (7 - k))) & 0xFFFFFFFF for k in range(8)]
    got = galileo_inav_word(words)
    assert got is not None and got[0] == 2 and bits_u(got[1], 128, [(6, 10)]) == 123
    words[3] ^= 1 << 20
    assert galileo_inav_word(words) is None


def _encode(
    fields: dict[str, int], table: dict[str, list[tuple[int, int]]], total: int = 300
) -> int:
    v = 0
    for name, value in fields.items():
        parts = table[name]
        n = sum(ln for _, ln in parts)
        u = value & ((1 << n) - 1)
        shift = n
        for pos, ln in parts:
            shift -= ln
            v |= ((u >> shift) & ((1 << ln) - 1)) << (total - pos - ln)
    return v


def test_beidou_d2_geo_pages_round_trip(dataset) -> None:  # type: ignore[no-untyped-def]
    """A real C01 (GEO) ephemerides encoded into D2 subframe-1 pages decodes back exactly."""
    from fgnss.gnss.navmsg import _BDS_D2, PI_SC, URA_NOMINAL_M, decode_bds_d2
    from fgnss.gnss.orbits import kepler_orbit

    nav = read_nav(dataset("tst2019") / "hksc1180.19b")
    kep = nav.kepler
    i = int(np.flatnonzero((kep.sys == "C") & (kep.prn == 1))[0])
    v = {f: float(kep[f][i]) for f in KEPLER_FIELDS}
    scale = {
        "af0": 2.0**-33,
        "af1": 2.0**-50,
        "af2": 2.0**-66,
        "crs": 2.0**-6,
        "deln": 2.0**-43 * PI_SC,
        "m0": 2.0**-31 * PI_SC,
        "cuc": 2.0**-31,
        "e": 2.0**-33,
        "cus": 2.0**-31,
        "sqrta": 2.0**-19,
        "cic": 2.0**-31,
        "omg0": 2.0**-31 * PI_SC,
        "cis": 2.0**-31,
        "i0": 2.0**-31 * PI_SC,
        "crc": 2.0**-6,
        "omg": 2.0**-31 * PI_SC,
        "omgd": 2.0**-43 * PI_SC,
        "idot": 2.0**-43 * PI_SC,
        "tgd1_s": 1e-10,
        "tgd2_s": 1e-10,
    }
    ints = {name.removesuffix("_s"): round(v[name] / sc) for name, sc in scale.items()}
    ints.update(
        {
            "aode": int(v["iode"]),
            "toe": round(v["toes"] / 8.0),
            "toc": round(v["toes"] / 8.0),
            "week": int(v["week"]),
            "ura": URA_NOMINAL_M.index(2.0),
            "svh": int(v["svh"]),
            "aodc": int(v["fit"]),
        }
    )
    split = {"af1": 18, "cuc": 4, "e": 22, "cic": 8, "i0": 11, "omgd": 5, "omg": 5}
    pages = {}
    sow1 = int(v["toes"]) + 30
    sows = {1: sow1, 3: sow1 + 6}
    for k in range(4, 11):
        sows[k] = sows[k - 1] + 3
    for k, table in _BDS_D2.items():
        f = {"pnum": k, "sow": sows[k]}
        for name in table:
            base = name.removesuffix("_msb").removesuffix("_lsb")
            if name.endswith("_msb"):
                f[name] = ints[base] >> split[base]
            elif name.endswith("_lsb"):
                f[name] = ints[base] & ((1 << split[base]) - 1)
            elif name in ints:
                f[name] = ints[name]
        pages[k] = _encode(f, table)
    rec = decode_bds_d2(1, pages)
    assert rec is not None and rec.toe_ns == kep.toe_ns[i] and rec.toc_ns == kep.toc_ns[i]
    for f in KEPLER_FIELDS:  # equal to within half a least significant bit of the message
        if f in ("ttr_s", "codes", "l2p", "sva_m"):
            continue
        assert abs(rec.values[f] - v[f]) <= 0.5 * scale.get(f, 0.0) + 1e-12 * abs(v[f]), f
    from fgnss.gnss.ephemeris_types import KeplerEphemerides

    dec = KeplerEphemerides(
        np.array(["C"]),
        np.array([1], dtype=np.int16),
        np.array([rec.toc_ns]),
        np.array([rec.toe_ns]),
        np.zeros(1, dtype=np.int32),
        {f: np.array([rec.values.get(f, 0.0)]) for f in KEPLER_FIELDS},
    )
    tk = np.array([600.0])
    p_dec, _ = kepler_orbit(dec, np.array([0]), tk)
    p_ref, _ = kepler_orbit(kep, np.array([i]), tk)
    assert np.linalg.norm(p_dec - p_ref) < 1e-3


@pytest.mark.parametrize(
    "name", ["f9p_rawx_sfrbx.ubx", "m8p_base_mixed_rtcm3.ubx", "pygpsdata-BADCK2.log"]
)
def test_reading_in_blocks_equals_reading_whole(dataset, monkeypatch, name: str) -> None:  # type: ignore[no-untyped-def]
    """The file is read a block at a time (memory independent of its size): frames that cross
    a block's end are found all the same, whatever the block size."""
    import fgnss.io.ubx as ubx

    p = dataset("ubx") / name
    whole = read_ubx(p)
    monkeypatch.setattr(ubx, "BLOCK_BYTES", 997)  # frames straddle most block ends
    small = read_ubx(p)
    assert small.stats.frames == whole.stats.frames and small.stats.by_type == whole.stats.by_type
    assert small.stats.bad_checksum == whole.stats.bad_checksum
    if whole.obs is not None:
        assert small.obs is not None
        assert np.array_equal(np.nan_to_num(small.obs.values), np.nan_to_num(whole.obs.values))
    assert len(small.nav.kepler) == len(whole.nav.kepler)


def _packed(kind: str, data: bytes, tmp_path: Path) -> Path:
    import bz2
    import gzip
    import zipfile

    import ncompress

    p = tmp_path / f"log.{kind}"
    if kind == "zip":
        with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("log.ubx", data)
    else:
        pack = {"gz": gzip.compress, "bz2": bz2.compress, "Z": ncompress.compress}[kind]
        p.write_bytes(pack(data))
    return p


@pytest.mark.parametrize("kind", ["gz", "bz2", "zip", "Z"])
def test_a_compressed_log_reads_as_the_log(dataset, tmp_path: Path, kind: str) -> None:  # type: ignore[no-untyped-def]
    """A gzip'd (bzip2, zip, .Z) u-blox log is a u-blox log: its RAWX and SFRBX whole, and
    `--obs` takes it without a --nav (its own ephemerides)."""
    from fgnss.inputs import read_inputs

    plain = dataset("ubx") / "f9p_rawx_sfrbx.ubx"
    p = _packed(kind, plain.read_bytes(), tmp_path)
    whole, packed = read_ubx(plain), read_ubx(p)
    assert packed.stats.by_type == whole.stats.by_type and not packed.stats.cut_short
    assert whole.obs is not None and packed.obs is not None
    assert np.array_equal(np.nan_to_num(packed.obs.values), np.nan_to_num(whole.obs.values))
    obs, nav, log = read_inputs(p, [])
    assert log is not None and obs.n_epochs == whole.obs.n_epochs
    assert len(nav.kepler) == len(whole.nav.kepler) > 0


def test_a_compressed_log_cut_short_keeps_what_it_holds(dataset, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    plain = dataset("ubx") / "f9p_rawx_sfrbx.ubx"
    whole = read_ubx(plain)
    p = _packed("gz", plain.read_bytes(), tmp_path)
    p.write_bytes(p.read_bytes()[: p.stat().st_size * 2 // 3])  # a copy interrupted
    cut = read_ubx(p)
    assert cut.obs is not None and whole.obs is not None
    assert 0.4 * whole.obs.n_epochs < cut.obs.n_epochs < whole.obs.n_epochs
    assert any("the log ends early" in w for w in cut.obs.warnings), cut.obs.warnings


def test_the_gzipd_galway_rover_solves_from_its_own_sfrbx(dataset, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """`../shared/data/rtk_m8p_galway/rover-….ubx.gz` as given: the same fixes as the log
    uncompressed (2034 of 2072 epochs by wls-ef when measured)."""
    import gzip

    import fgnss

    gz = dataset("rtk_m8p_galway") / "rover-20181009-1221.ubx.gz"
    plain = tmp_path / "rover.ubx"
    plain.write_bytes(gzip.decompress(gz.read_bytes()))
    a = fgnss.solve(gz, methods=["wls-ef"])["wls-ef"]
    b = fgnss.solve(plain, methods=["wls-ef"])["wls-ef"]
    ok = np.all(np.isfinite(a.x_ecef_m), axis=1)  # solved (chi2_fail included)
    assert ok.sum() >= 2000 and len(ok) == 2072
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_allclose(a.x_ecef_m[ok], b.x_ecef_m[ok], atol=1e-6)
