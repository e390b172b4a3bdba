"""Broadcast navigation messages from raw subframes (u-blox RXM-SFRBX words) to ephemerides.

GPS/QZSS LNAV subframes 1-3 (IS-GPS-200 20.3.3), BeiDou D1 subframes 1-3 and D2 subframe 1
pages 1-10 (BDS-SIS-ICD-B1I 5.2/5.3), Galileo I/NAV word types 0-5 (OS SIS ICD 4.3.5, with
the page CRC-24Q check) and GLONASS strings 1-4 (GLONASS ICD 4.4). Fields are described by
tables of (bit position, length) parts in the message as the ICDs number them; values come out
in the units of fgnss's KeplerEphemerides / GlonassEphemerides, so the orbit code is shared
with RINEX. No I/O here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fgnss.gnss.time import (
    BDT_WEEK_OFFSET,
    NS_PER_S,
    SECONDS_PER_WEEK,
    bdt_week_sow_to_gpst_ns,
    from_week_tow,
    leap_seconds_at_gpst_ns,
)

PI_SC = 3.1415926535898  # semicircle to radian, as the ICDs define it
# nominal URA (m) per index, IS-GPS-200 20.3.3.3.1.3: 2^(1 + N/2) for N <= 6, 2^(N - 2) above
URA_NOMINAL_M = (
    2.0,
    2.8,
    4.0,
    5.7,
    8.0,
    11.3,
    16.0,
    32.0,
    64.0,
    128.0,
    256.0,
    512.0,
    1024.0,
    2048.0,
    4096.0,
)

Part = tuple[int, int]


def bits_u(value: int, total: int, parts: Sequence[Part]) -> int:
    """Unsigned field made of `parts` (pos, len) of a `total`-bit big-endian bit string."""
    out = 0
    for pos, ln in parts:
        out = (out << ln) | ((value >> (total - pos - ln)) & ((1 << ln) - 1))
    return out


def bits_s(value: int, total: int, parts: Sequence[Part]) -> int:
    """Two's complement signed field."""
    n = sum(ln for _, ln in parts)
    u = bits_u(value, total, parts)
    return u - (1 << n) if u >> (n - 1) else u


def bits_sm(value: int, total: int, parts: Sequence[Part]) -> int:
    """Sign-magnitude field (GLONASS): MSB is the sign."""
    n = sum(ln for _, ln in parts)
    u = bits_u(value, total, parts)
    mag = u & ((1 << (n - 1)) - 1)
    return -mag if u >> (n - 1) else mag


def ura_m(index: int) -> float:
    """URA index to its nominal value in metres (as RINEX writes it; BeiDou uses the same)."""
    return URA_NOMINAL_M[index] if 0 <= index < len(URA_NOMINAL_M) else 8192.0


def sisa_m(index: int) -> float:
    """Galileo SISA index to metres (OS SIS ICD 5.1.11)."""
    if index <= 49:
        return index * 0.01
    if index <= 74:
        return 0.5 + (index - 50) * 0.02
    if index <= 99:
        return 1.0 + (index - 75) * 0.04
    if index <= 125:
        return 2.0 + (index - 100) * 0.16
    return -1.0 if index == 255 else 6.0


@dataclass
class KeplerRecord:
    """One decoded Kepler ephemeris: RINEX-order fields plus GPST toc/toe."""

    sys: str
    prn: int
    toc_ns: int
    toe_ns: int
    values: dict[str, float]


@dataclass
class GlonassRecord:
    prn: int
    toe_ns: int
    taun_s: float
    gamn: float
    tof_s: float
    pos_m: tuple[float, float, float]
    vel_mps: tuple[float, float, float]
    acc_mps2: tuple[float, float, float]
    svh: int
    freq_num: int
    age_d: int


# --------------------------------------------------------------------------------- GPS LNAV
# positions in the 240-bit subframe of ten 24-bit words (parity removed)
_GPS_SF1 = {
    "wn": [(48, 10)],
    "codes": [(58, 2)],
    "ura": [(60, 4)],
    "svh": [(64, 6)],
    "iodc": [(70, 2), (168, 8)],
    "l2p": [(72, 1)],
    "tgd": [(160, 8)],
    "toc": [(176, 16)],
    "af2": [(192, 8)],
    "af1": [(200, 16)],
    "af0": [(216, 22)],
}
_GPS_SF2 = {
    "iode": [(48, 8)],
    "crs": [(56, 16)],
    "deln": [(72, 16)],
    "m0": [(88, 8), (96, 24)],
    "cuc": [(120, 16)],
    "e": [(136, 8), (144, 24)],
    "cus": [(168, 16)],
    "sqrta": [(184, 8), (192, 24)],
    "toe": [(216, 16)],
    "fit": [(232, 1)],
}
_GPS_SF3 = {
    "cic": [(48, 16)],
    "omg0": [(64, 8), (72, 24)],
    "cis": [(96, 16)],
    "i0": [(112, 8), (120, 24)],
    "crc": [(144, 16)],
    "omg": [(160, 8), (168, 24)],
    "omgd": [(192, 24)],
    "iode": [(216, 8)],
    "idot": [(224, 14)],
}


def gps_subframe_bits(dwords: Sequence[int]) -> int:
    """u-blox GPS/QZSS L1 C/A SFRBX: 10 words, 24 data bits each at bits 29..6."""
    v = 0
    for w in dwords[:10]:
        v = (v << 24) | ((w >> 6) & 0xFFFFFF)
    return v


def gps_subframe_id(sf: int) -> int:
    return bits_u(sf, 240, [(43, 3)])


def decode_gps_lnav(
    sys: str, prn: int, sf1: int, sf2: int, sf3: int, week_hint: int
) -> KeplerRecord | None:
    """Subframes 1-3 to an ephemeris; None if IODE/IODC disagree (a change mid-frame)."""
    T = 240
    u = lambda sf, f, t: bits_u(sf, T, t[f])  # noqa: E731
    s = lambda sf, f, t: bits_s(sf, T, t[f])  # noqa: E731
    iodc = u(sf1, "iodc", _GPS_SF1)
    iode2, iode3 = u(sf2, "iode", _GPS_SF2), u(sf3, "iode", _GPS_SF3)
    if iode2 != iode3 or iode2 != (iodc & 0xFF):
        return None
    tow = bits_u(sf1, T, [(24, 17)]) * 6.0  # HOW of subframe 1 (start of the next subframe)
    wn10 = u(sf1, "wn", _GPS_SF1)
    week = week_hint - ((week_hint - wn10) % 1024)  # resolve the 1024-week rollover
    toe = u(sf2, "toe", _GPS_SF2) * 16.0
    toc = u(sf1, "toc", _GPS_SF1) * 16.0
    week_toe = week + (1 if toe < tow - 302400 else -1 if toe > tow + 302400 else 0)
    tgd = s(sf1, "tgd", _GPS_SF1)
    v = {
        "af0": s(sf1, "af0", _GPS_SF1) * 2.0**-31,
        "af1": s(sf1, "af1", _GPS_SF1) * 2.0**-43,
        "af2": s(sf1, "af2", _GPS_SF1) * 2.0**-55,
        "iode": float(iode2),
        "crs": s(sf2, "crs", _GPS_SF2) * 2.0**-5,
        "deln": s(sf2, "deln", _GPS_SF2) * 2.0**-43 * PI_SC,
        "m0": s(sf2, "m0", _GPS_SF2) * 2.0**-31 * PI_SC,
        "cuc": s(sf2, "cuc", _GPS_SF2) * 2.0**-29,
        "e": u(sf2, "e", _GPS_SF2) * 2.0**-33,
        "cus": s(sf2, "cus", _GPS_SF2) * 2.0**-29,
        "sqrta": u(sf2, "sqrta", _GPS_SF2) * 2.0**-19,
        "toes": toe,
        "cic": s(sf3, "cic", _GPS_SF3) * 2.0**-29,
        "omg0": s(sf3, "omg0", _GPS_SF3) * 2.0**-31 * PI_SC,
        "cis": s(sf3, "cis", _GPS_SF3) * 2.0**-29,
        "i0": s(sf3, "i0", _GPS_SF3) * 2.0**-31 * PI_SC,
        "crc": s(sf3, "crc", _GPS_SF3) * 2.0**-5,
        "omg": s(sf3, "omg", _GPS_SF3) * 2.0**-31 * PI_SC,
        "omgd": s(sf3, "omgd", _GPS_SF3) * 2.0**-43 * PI_SC,
        "idot": s(sf3, "idot", _GPS_SF3) * 2.0**-43 * PI_SC,
        "codes": float(u(sf1, "codes", _GPS_SF1)),
        "week": float(week_toe),
        "l2p": float(u(sf1, "l2p", _GPS_SF1)),
        "sva_m": ura_m(u(sf1, "ura", _GPS_SF1)),
        "svh": float(u(sf1, "svh", _GPS_SF1)),
        "tgd1_s": 0.0 if tgd == -128 else tgd * 2.0**-31,
        "tgd2_s": float(iodc),
        "ttr_s": tow - 6.0,
        "fit": 4.0 if u(sf2, "fit", _GPS_SF2) == 0 else 6.0,
    }
    toe_ns = int(from_week_tow(week_toe, toe))
    toc_ns = int(from_week_tow(week_toe, toc))
    half = 302400 * NS_PER_S
    if toc_ns - toe_ns > half:
        toc_ns -= SECONDS_PER_WEEK * NS_PER_S
    elif toe_ns - toc_ns > half:
        toc_ns += SECONDS_PER_WEEK * NS_PER_S
    return KeplerRecord(sys, prn, toc_ns, toe_ns, v)


# Klobuchar alpha0..3, beta0..3: scale factors (IS-GPS-200 Table 20-X; BDS-SIS-ICD 5.2.4.7)
_KLOB_SCALE = (2.0**-30, 2.0**-27, 2.0**-24, 2.0**-24, 2.0**11, 2.0**14, 2.0**16, 2.0**16)
# GPS/QZSS subframe 4 page 18 (data ID + SV ID 56): alpha0 at bit 56, then 8 bits each
_GPS_IONO = [[(56 + 8 * k, 8)] for k in range(8)]
# BeiDou D1 subframe 1 (300 bits with parity): alpha0 follows TGD2, split over words 5-8
_BDS_IONO = [
    [(126, 8)],
    [(134, 8)],
    [(150, 8)],
    [(158, 8)],
    [(166, 6), (180, 2)],
    [(182, 8)],
    [(190, 8)],
    [(198, 4), (210, 4)],
]


def gps_iono(sf4: int) -> list[float] | None:
    """Klobuchar coefficients of an LNAV subframe 4 page 18 (SV ID 56), else None."""
    if bits_u(sf4, 240, [(50, 6)]) != 56:
        return None
    return [bits_s(sf4, 240, p) * c for p, c in zip(_GPS_IONO, _KLOB_SCALE, strict=True)]


def bds_iono(sf1: int) -> list[float]:
    """Klobuchar coefficients of a BeiDou D1 subframe 1."""
    return [bits_s(sf1, 300, p) * c for p, c in zip(_BDS_IONO, _KLOB_SCALE, strict=True)]


def galileo_iono(word5: int) -> list[float]:
    """NeQuick ai0, ai1, ai2 of an I/NAV word type 5 (OS SIS ICD 5.1.6)."""
    return [
        bits_u(word5, 128, [(6, 11)]) * 2.0**-2,
        bits_s(word5, 128, [(17, 11)]) * 2.0**-8,
        bits_s(word5, 128, [(28, 14)]) * 2.0**-15,
    ]


# --------------------------------------------------------------------------------- BeiDou
# positions in the 300-bit subframe of ten 30-bit words (parity included)
_BDS_D1 = [
    {
        "frn": [(15, 3)],
        "sow": [(18, 8), (30, 12)],
        "svh": [(42, 1)],
        "aodc": [(43, 5)],
        "ura": [(48, 4)],
        "week": [(60, 13)],
        "toc": [(73, 9), (90, 8)],
        "tgd1": [(98, 10)],
        "tgd2": [(108, 4), (120, 6)],
        "alpha": [(126, 8), (134, 8), (150, 8), (158, 8)],
        "beta": [(166, 6), (180, 2)],
        "af2": [(214, 11)],
        "af0": [(225, 7), (240, 17)],
        "af1": [(257, 5), (270, 17)],
        "aode": [(287, 5)],
    },
    {
        "frn": [(15, 3)],
        "sow": [(18, 8), (30, 12)],
        "deln": [(42, 10), (60, 6)],
        "cuc": [(66, 16), (90, 2)],
        "m0": [(92, 20), (120, 12)],
        "e": [(132, 10), (150, 22)],
        "cus": [(180, 18)],
        "crc": [(198, 4), (210, 14)],
        "crs": [(224, 8), (240, 10)],
        "sqrta": [(250, 12), (270, 20)],
        "toe_msb": [(290, 2)],
    },
    {
        "frn": [(15, 3)],
        "sow": [(18, 8), (30, 12)],
        "toe_lsb": [(42, 10), (60, 5)],
        "i0": [(65, 17), (90, 15)],
        "cic": [(105, 7), (120, 11)],
        "omgd": [(131, 11), (150, 13)],
        "cis": [(163, 9), (180, 9)],
        "idot": [(189, 13), (210, 1)],
        "omg0": [(211, 21), (240, 11)],
        "omg": [(251, 11), (270, 21)],
    },
]
# D2 subframe 1, pages 1 and 3-10 (page 2 carries no ephemeris)
_BDS_D2 = {
    1: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "svh": [(46, 1)],
        "aodc": [(47, 5)],
        "ura": [(60, 4)],
        "week": [(64, 13)],
        "toc": [(77, 5), (90, 12)],
        "tgd1": [(102, 10)],
        "tgd2": [(120, 10)],
    },
    3: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "af0": [(100, 12), (120, 12)],
        "af1_msb": [(132, 4)],
    },
    4: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "af1_lsb": [(46, 6), (60, 12)],
        "af2": [(72, 10), (90, 1)],
        "aode": [(91, 5)],
        "deln": [(96, 16)],
        "cuc_msb": [(120, 14)],
    },
    5: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "cuc_lsb": [(46, 4)],
        "m0": [(50, 2), (60, 22), (90, 8)],
        "cus": [(98, 14), (120, 4)],
        "e_msb": [(124, 10)],
    },
    6: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "e_lsb": [(46, 6), (60, 16)],
        "sqrta": [(76, 6), (90, 22), (120, 4)],
        "cic_msb": [(124, 10)],
    },
    7: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "cic_lsb": [(46, 6), (60, 2)],
        "cis": [(62, 18)],
        "toe": [(80, 2), (90, 15)],
        "i0_msb": [(105, 7), (120, 14)],
    },
    8: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "i0_lsb": [(46, 6), (60, 5)],
        "crc": [(65, 17), (90, 1)],
        "crs": [(91, 18)],
        "omgd_msb": [(109, 3), (120, 16)],
    },
    9: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "omgd_lsb": [(46, 5)],
        "omg0": [(51, 1), (60, 22), (90, 9)],
        "omg_msb": [(99, 13), (120, 14)],
    },
    10: {
        "pnum": [(42, 4)],
        "sow": [(18, 8), (30, 12)],
        "omg_lsb": [(46, 5)],
        "idot": [(51, 1), (60, 13)],
    },
}
# merged D2 fields: (msb field, page, lsb field, page)
_D2_SPLIT = {
    "af1": ("af1_msb", 3, "af1_lsb", 4),
    "cuc": ("cuc_msb", 4, "cuc_lsb", 5),
    "e": ("e_msb", 5, "e_lsb", 6),
    "cic": ("cic_msb", 6, "cic_lsb", 7),
    "i0": ("i0_msb", 7, "i0_lsb", 8),
    "omgd": ("omgd_msb", 8, "omgd_lsb", 9),
    "omg": ("omg_msb", 9, "omg_lsb", 10),
}
_SIGNED = {
    "af0",
    "af1",
    "af2",
    "tgd1",
    "tgd2",
    "deln",
    "cuc",
    "m0",
    "cus",
    "crc",
    "crs",
    "i0",
    "cic",
    "omgd",
    "cis",
    "idot",
    "omg0",
    "omg",
}


def bds_subframe_bits(dwords: Sequence[int]) -> int:
    """u-blox BeiDou D1/D2 SFRBX: 10 words of 30 bits (parity included) at bits 29..0."""
    v = 0
    for w in dwords[:10]:
        v = (v << 30) | (w & 0x3FFFFFFF)
    return v


def bds_frame_id(sf: int) -> int:
    return bits_u(sf, 300, [(15, 3)])


def bds_d2_page(sf: int) -> int:
    return bits_u(sf, 300, [(42, 4)])


def _bds_record(prn: int, f: dict[str, float], sow1: int) -> KeplerRecord | None:
    week = int(f["week"])
    toes = f["toes"]
    if f["toc"] != toes:
        return None
    week += 1 if toes > sow1 + 302400 else -1 if toes < sow1 - 302400 else 0
    v = {
        "af0": f["af0"] * 2.0**-33,
        "af1": f["af1"] * 2.0**-50,
        "af2": f["af2"] * 2.0**-66,
        "iode": f["aode"],
        "crs": f["crs"] * 2.0**-6,
        "deln": f["deln"] * 2.0**-43 * PI_SC,
        "m0": f["m0"] * 2.0**-31 * PI_SC,
        "cuc": f["cuc"] * 2.0**-31,
        "e": f["e"] * 2.0**-33,
        "cus": f["cus"] * 2.0**-31,
        "sqrta": f["sqrta"] * 2.0**-19,
        "toes": toes,
        "cic": f["cic"] * 2.0**-31,
        "omg0": f["omg0"] * 2.0**-31 * PI_SC,
        "cis": f["cis"] * 2.0**-31,
        "i0": f["i0"] * 2.0**-31 * PI_SC,
        "crc": f["crc"] * 2.0**-6,
        "omg": f["omg"] * 2.0**-31 * PI_SC,
        "omgd": f["omgd"] * 2.0**-43 * PI_SC,
        "idot": f["idot"] * 2.0**-43 * PI_SC,
        "codes": 0.0,
        "week": float(week),
        "l2p": 0.0,
        "sva_m": ura_m(int(f["ura"])),
        "svh": f["svh"],
        "tgd1_s": f["tgd1"] * 1e-10,
        "tgd2_s": f["tgd2"] * 1e-10,
        "ttr_s": float(sow1),
        "fit": f["aodc"],
    }
    toe_ns = int(bdt_week_sow_to_gpst_ns(week, toes))
    return KeplerRecord("C", prn, toe_ns, toe_ns, v)


def _fields(sf: int, total: int, table: dict[str, list[Part]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, parts in table.items():
        base = name.removesuffix("_msb")
        signed = base in _SIGNED and not name.endswith("_lsb")
        out[name] = float(bits_s(sf, total, parts) if signed else bits_u(sf, total, parts))
    return out


def decode_bds_d1(prn: int, sfs: dict[int, int]) -> KeplerRecord | None:
    """D1 subframes 1-3 (MEO/IGSO)."""
    if not all(k in sfs for k in (1, 2, 3)):
        return None
    f = {}
    sows = []
    for k in (1, 2, 3):
        fk = _fields(sfs[k], 300, _BDS_D1[k - 1])
        if int(fk["frn"]) != k:
            return None
        sows.append(int(fk["sow"]))
        f.update(fk)
    if sows[1] != sows[0] + 6 or sows[2] != sows[1] + 6:
        return None
    f["toes"] = (int(f["toe_msb"]) << 15 | int(f["toe_lsb"])) * 8.0
    f["toc"] *= 8.0
    return _bds_record(prn, f, sows[0])


def decode_bds_d2(prn: int, pages: dict[int, int]) -> KeplerRecord | None:
    """D2 subframe 1 pages 1, 3-10 (GEO)."""
    need = (1, 3, 4, 5, 6, 7, 8, 9, 10)
    if not all(k in pages for k in need):
        return None
    f: dict[str, float] = {}
    sow: dict[int, int] = {}
    for k in need:
        fk = _fields(pages[k], 300, _BDS_D2[k])
        if int(fk["pnum"]) != k:
            return None
        sow[k] = int(fk["sow"])
        f.update(fk)
    if sow[3] != sow[1] + 6 or any(sow[k + 1] != sow[k] + 3 for k in range(3, 10)):
        return None
    lsb_len = {"af1": 18, "cuc": 4, "e": 22, "cic": 8, "i0": 11, "omgd": 5, "omg": 5}
    for name, (msb, _, lsb, _) in _D2_SPLIT.items():
        f[name] = float((int(f[msb]) << lsb_len[name]) + int(f[lsb]))
    f["toes"] = f["toe"] * 8.0
    f["toc"] *= 8.0
    return _bds_record(prn, f, sow[1])


# --------------------------------------------------------------------------------- Galileo
def _crc24q_table() -> list[int]:
    t = []
    for i in range(256):
        c = i << 16
        for _ in range(8):
            c = (c << 1) ^ 0x1864CFB if c & 0x800000 else c << 1
        t.append(c & 0xFFFFFF)
    return t


_CRC24Q = _crc24q_table()


def crc24q(data: bytes) -> int:
    crc = 0
    for b in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ _CRC24Q[(crc >> 16) ^ b]
    return crc


def galileo_inav_word(dwords: Sequence[int]) -> tuple[int, int] | None:
    """u-blox Galileo I/NAV SFRBX (8 words: even + odd page part) to (word type, 128-bit word).

    None for alert pages, a wrong even/odd order or a CRC failure.
    """
    v = 0
    for w in dwords[:8]:
        v = (v << 32) | w
    even, odd = v >> 128, v & _MASK128
    # even/odd flag (1st bit) must be 0 then 1; page type (2nd bit) 1 = alert page
    if (even >> 126) != 0 or (odd >> 126) != 2:
        return None
    crc_bits = ((even >> 14) << 82) | (odd >> 46)  # 114 bits of the even part, 82 of the odd
    if crc24q(crc_bits.to_bytes(25, "big")) != (odd >> 22) & 0xFFFFFF:
        return None
    word = (((even >> 14) & ((1 << 112) - 1)) << 16) | ((odd >> 110) & 0xFFFF)
    return word >> 122, word


_MASK128 = (1 << 128) - 1


_GAL = {
    0: {"time_f": [(6, 2)], "wn": [(96, 12)], "tow": [(108, 20)]},
    1: {
        "iod": [(6, 10)],
        "toe": [(16, 14)],
        "m0": [(30, 32)],
        "e": [(62, 32)],
        "sqrta": [(94, 32)],
    },
    2: {
        "iod": [(6, 10)],
        "omg0": [(16, 32)],
        "i0": [(48, 32)],
        "omg": [(80, 32)],
        "idot": [(112, 14)],
    },
    3: {
        "iod": [(6, 10)],
        "omgd": [(16, 24)],
        "deln": [(40, 16)],
        "cuc": [(56, 16)],
        "cus": [(72, 16)],
        "crc": [(88, 16)],
        "crs": [(104, 16)],
        "sisa": [(120, 8)],
    },
    4: {
        "iod": [(6, 10)],
        "svid": [(16, 6)],
        "cic": [(22, 16)],
        "cis": [(38, 16)],
        "toc": [(54, 14)],
        "af0": [(68, 31)],
        "af1": [(99, 21)],
        "af2": [(120, 6)],
    },
    5: {
        "bgd_a": [(47, 10)],
        "bgd_b": [(57, 10)],
        "e5b_hs": [(67, 2)],
        "e1b_hs": [(69, 2)],
        "e5b_dvs": [(71, 1)],
        "e1b_dvs": [(72, 1)],
    },
}
_GAL_SIGNED = {
    "m0",
    "omg0",
    "i0",
    "omg",
    "idot",
    "omgd",
    "deln",
    "cuc",
    "cus",
    "crc",
    "crs",
    "cic",
    "cis",
    "af0",
    "af1",
    "af2",
    "bgd_a",
    "bgd_b",
}


def decode_galileo_inav(words: dict[int, int], source_bits: int = 513) -> KeplerRecord | None:
    """Word types 0-5 (one IOD) to an ephemeris; `source_bits` is RINEX's data-source field
    (513 = I/NAV E1-B with E5b/E1 clock, 516 = I/NAV E5b-I)."""
    if not all(k in words for k in range(6)):
        return None
    f: dict[str, float] = {}
    for k in range(6):
        for name, parts in _GAL[k].items():
            val = (
                bits_s(words[k], 128, parts)
                if name in _GAL_SIGNED
                else bits_u(words[k], 128, parts)
            )
            f[name if name != "iod" else f"iod{k}"] = float(val)
    if int(f["time_f"]) != 2 or len({f["iod1"], f["iod2"], f["iod3"], f["iod4"]}) != 1:
        return None
    gst_week, tow = int(f["wn"]), f["tow"]
    toes = f["toe"] * 60.0
    week = gst_week + (1 if toes < tow - 302400 else -1 if toes > tow + 302400 else 0)
    gps_week = week + 1024
    svh = (
        (int(f["e5b_hs"]) << 7)
        | (int(f["e5b_dvs"]) << 6)
        | (int(f["e1b_hs"]) << 1)
        | int(f["e1b_dvs"])
    )
    v = {
        "af0": f["af0"] * 2.0**-34,
        "af1": f["af1"] * 2.0**-46,
        "af2": f["af2"] * 2.0**-59,
        "iode": f["iod1"],
        "crs": f["crs"] * 2.0**-5,
        "deln": f["deln"] * 2.0**-43 * PI_SC,
        "m0": f["m0"] * 2.0**-31 * PI_SC,
        "cuc": f["cuc"] * 2.0**-29,
        "e": f["e"] * 2.0**-33,
        "cus": f["cus"] * 2.0**-29,
        "sqrta": f["sqrta"] * 2.0**-19,
        "toes": toes,
        "cic": f["cic"] * 2.0**-29,
        "omg0": f["omg0"] * 2.0**-31 * PI_SC,
        "cis": f["cis"] * 2.0**-29,
        "i0": f["i0"] * 2.0**-31 * PI_SC,
        "crc": f["crc"] * 2.0**-5,
        "omg": f["omg"] * 2.0**-31 * PI_SC,
        "omgd": f["omgd"] * 2.0**-43 * PI_SC,
        "idot": f["idot"] * 2.0**-43 * PI_SC,
        "codes": float(source_bits),
        "week": float(gps_week),
        "l2p": 0.0,
        "sva_m": sisa_m(int(f["sisa"])),
        "svh": float(svh),
        "tgd1_s": f["bgd_a"] * 2.0**-32,
        "tgd2_s": f["bgd_b"] * 2.0**-32,
        "ttr_s": tow,
        "fit": 0.0,
    }
    toe_ns = int(from_week_tow(gps_week, toes))
    toc_ns = int(from_week_tow(gps_week, f["toc"] * 60.0))
    return KeplerRecord("E", int(f["svid"]), toc_ns, toe_ns, v)


# --------------------------------------------------------------------------------- GLONASS
def glonass_string_bits(dwords: Sequence[int]) -> int:
    """u-blox GLONASS SFRBX (4 words) to the 80 leading bits of the string (idle bit first)."""
    v = 0
    for w in dwords[:4]:
        v = (v << 32) | (w & 0xFFFFFFFF)
    return v >> 48


def glonass_string_number(s: int) -> int:
    return bits_u(s, 80, [(1, 4)])


def decode_glonass(strings: dict[int, int], freq_num: int, t_gpst_ns: int) -> GlonassRecord | None:
    """Strings 1-4 of one frame to an ephemeris; t_gpst_ns (receiver time) fixes the day."""
    if not all(k in strings for k in (1, 2, 3, 4)):
        return None
    s1, s2, s3, s4 = (strings[k] for k in (1, 2, 3, 4))
    if [glonass_string_number(s) for s in (s1, s2, s3, s4)] != [1, 2, 3, 4]:
        return None
    u = lambda s, p, n: bits_u(s, 80, [(p, n)])  # noqa: E731
    sm = lambda s, p, n: bits_sm(s, 80, [(p, n)])  # noqa: E731
    tk = u(s1, 9, 5) * 3600.0 + u(s1, 14, 6) * 60.0 + u(s1, 20, 1) * 30.0
    tb = u(s2, 9, 7)
    pos, vel, acc = [], [], []
    for s in (s1, s2, s3):
        vel.append(sm(s, 21, 24) * 2.0**-20 * 1e3)
        acc.append(sm(s, 45, 5) * 2.0**-30 * 1e3)
        pos.append(sm(s, 50, 27) * 2.0**-11 * 1e3)
    slot = u(s4, 70, 5)
    # health: the MSB of Bn (string 2 bits 78-80); the ICD says its other two bits are not used
    if slot < 1:
        return None
    leap = leap_seconds_at_gpst_ns(t_gpst_ns)
    t_utc_s = t_gpst_ns / NS_PER_S - leap
    day0 = np.floor(t_utc_s / 86400.0) * 86400.0
    tod = t_utc_s - day0

    def nearest(sec_of_day: float) -> float:
        x = sec_of_day - 10800.0  # Moscow time -> UTC
        while x < tod - 43200.0:
            x += 86400.0
        while x > tod + 43200.0:
            x -= 86400.0
        return day0 + x

    toe_utc = nearest(tb * 900.0)
    tof_utc = nearest(tk)
    toe_ns = round((toe_utc + leap) * NS_PER_S)
    week_start = np.floor((tof_utc + leap) / SECONDS_PER_WEEK) * SECONDS_PER_WEEK
    return GlonassRecord(
        prn=slot,
        toe_ns=toe_ns,
        taun_s=sm(s4, 5, 22) * 2.0**-30,
        gamn=sm(s3, 6, 11) * 2.0**-40,
        tof_s=float(tof_utc + leap - week_start),
        pos_m=(pos[0], pos[1], pos[2]),
        vel_mps=(vel[0], vel[1], vel[2]),
        acc_mps2=(acc[0], acc[1], acc[2]),
        svh=u(s2, 5, 1),
        freq_num=freq_num,
        age_d=u(s4, 32, 5),
    )


@dataclass
class NavDecoder:
    """Accumulates SFRBX words per satellite and emits each new ephemeris once."""

    kepler: list[KeplerRecord] = field(default_factory=list)
    glonass: list[GlonassRecord] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    # ionosphere coefficients ("GPS", "QZS", "BDS", "GAL"): the latest decoded, and from where
    iono: dict[str, list[float]] = field(default_factory=dict)
    iono_source: dict[str, str] = field(default_factory=dict)
    _gps: dict[tuple[str, int], dict[int, int]] = field(default_factory=dict)
    _bds: dict[int, dict[int, int]] = field(default_factory=dict)
    _gal: dict[int, dict[int, int]] = field(default_factory=dict)
    _glo: dict[int, dict[int, int]] = field(default_factory=dict)
    _gal_iod: dict[int, set[int]] = field(default_factory=dict)
    _seen: set[tuple[object, ...]] = field(default_factory=set)

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def _iono(self, model: str, coeffs: list[float], where: str) -> None:
        if not any(coeffs):
            return
        if model not in self.iono:
            self.iono_source[model] = where
        elif self.iono[model] != coeffs:
            self.iono_source[model] = where + " (latest of several)"
        self.iono[model] = coeffs

    def _emit(self, rec: KeplerRecord) -> None:
        key = (rec.sys, rec.prn, rec.toe_ns, rec.values["iode"], rec.values["af0"])
        if key not in self._seen:
            self._seen.add(key)
            self.kepler.append(rec)

    def add(
        self,
        gnss_id: int,
        sv_id: int,
        sig_id: int,
        freq_id: int,
        dwords: Sequence[int],
        week_hint: int,
        t_gpst_ns: int,
    ) -> None:
        """One RXM-SFRBX message (u-blox gnssId numbering)."""
        if gnss_id in (0, 5):  # GPS, QZSS L1 C/A LNAV
            if len(dwords) < 10 or (dwords[0] >> 24) == 0x8B:  # CNAV preamble: not LNAV
                return
            sys = "G" if gnss_id == 0 else "J"
            sf = gps_subframe_bits(dwords)
            sid = gps_subframe_id(sf)
            if not 1 <= sid <= 5:
                self._reject("gps_subframe_id")
                return
            buf = self._gps.setdefault((sys, sv_id), {})
            buf[sid] = sf
            if sid == 4 and (ion := gps_iono(sf)) is not None:
                where = f"RXM-SFRBX {sys}{sv_id:02d} subframe 4 page 18"
                self._iono("GPS" if sys == "G" else "QZS", ion, where)
            if sid == 3 and 1 in buf and 2 in buf:
                rec = decode_gps_lnav(sys, sv_id, buf[1], buf[2], buf[3], week_hint)
                if rec is None:
                    self._reject("gps_iode_mismatch")
                else:
                    self._emit(rec)
        elif gnss_id == 3 and len(dwords) >= 10:  # BeiDou
            sf = bds_subframe_bits(dwords)
            fid = bds_frame_id(sf)
            geo = sv_id <= 5 or sv_id >= 59
            if geo:
                if fid != 1:
                    return
                page = bds_d2_page(sf)
                pages = self._bds.setdefault(sv_id, {})
                pages[page] = sf
                if page == 10:
                    rec = decode_bds_d2(sv_id, pages)
                    if rec is not None:
                        self._emit(rec)
                    else:
                        self._reject("bds_d2_incomplete")
            else:
                if not 1 <= fid <= 5:
                    self._reject("bds_frame_id")
                    return
                sfs = self._bds.setdefault(sv_id, {})
                sfs[fid] = sf
                if fid == 1:
                    self._iono("BDS", bds_iono(sf), f"RXM-SFRBX C{sv_id:02d} D1 subframe 1")
                if fid == 3:
                    rec = decode_bds_d1(sv_id, sfs)
                    if rec is not None:
                        self._emit(rec)
                    else:
                        self._reject("bds_d1_inconsistent")
        elif gnss_id == 2 and len(dwords) >= 8:  # Galileo I/NAV
            got = galileo_inav_word(dwords)
            if got is None:
                self._reject("galileo_page")
                return
            wt, word = got
            if wt > 5:
                return
            buf = self._gal.setdefault(sv_id, {})
            buf[wt] = word
            if wt == 5:
                self._iono("GAL", galileo_iono(word), f"RXM-SFRBX E{sv_id:02d} I/NAV word 5")
            iods = {bits_u(buf[k], 128, [(6, 10)]) for k in (1, 2, 3, 4) if k in buf}
            if (
                len(iods) == 1
                and all(k in buf for k in range(6))
                and self._gal_iod.get(sv_id) != iods
            ):
                self._gal_iod[sv_id] = iods
                rec = decode_galileo_inav(buf, 516 if sig_id == 5 else 513)
                if rec is not None:
                    self._emit(rec)
        elif gnss_id == 6 and len(dwords) >= 4:  # GLONASS
            s = glonass_string_bits(dwords)
            m = glonass_string_number(s)
            if not 1 <= m <= 15:
                self._reject("glonass_string")
                return
            buf = self._glo.setdefault(sv_id, {})
            if m == 1:
                buf.clear()
            buf[m] = s
            if m == 4:
                g = decode_glonass(buf, int(freq_id) - 7, t_gpst_ns)
                if g is None:
                    self._reject("glonass_frame")
                    return
                key = ("R", g.prn, g.toe_ns)
                if key not in self._seen:
                    self._seen.add(key)
                    self.glonass.append(g)


__all__ = ["BDT_WEEK_OFFSET", "NavDecoder"]
