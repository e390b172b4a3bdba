"""Containers for broadcast navigation data (struct-of-arrays, one row per record)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import numpy.typing as npt

# Kepler-type records (GPS, Galileo, BeiDou, QZSS): field name -> column in the RINEX record
KEPLER_FIELDS: tuple[str, ...] = (
    "af0",
    "af1",
    "af2",
    "iode",
    "crs",
    "deln",
    "m0",
    "cuc",
    "e",
    "cus",
    "sqrta",
    "toes",
    "cic",
    "omg0",
    "cis",
    "i0",
    "crc",
    "omg",
    "omgd",
    "idot",
    "codes",
    "week",
    "l2p",
    "sva_m",
    "svh",
    "tgd1_s",
    "tgd2_s",
    "ttr_s",
    "fit",
)
KEPLER_REQUIRED = frozenset(KEPLER_FIELDS[:20]) | {"week"}


@dataclass
class KeplerEphemerides:
    """Kepler broadcast ephemerides. Times in GPST ns; `toes` in the system's own second of week.

    `tgd1_s`/`tgd2_s` hold TGD (GPS/QZSS, tgd2 = IODC), TGD1/TGD2 (BeiDou B1I/B2I) or
    BGD E5a/E1 and BGD E5b/E1 (Galileo). `codes` holds Galileo's data-source bits.
    """

    sys: npt.NDArray[np.str_]
    prn: npt.NDArray[np.int16]
    toc_ns: npt.NDArray[np.int64]
    toe_ns: npt.NDArray[np.int64]
    line: npt.NDArray[np.int32]  # first line of the record in its file (1-based)
    values: dict[str, npt.NDArray[np.float64]] = field(default_factory=dict)
    src: npt.NDArray[np.int16] = field(default_factory=lambda: np.zeros(0, np.int16))

    def __post_init__(self) -> None:  # src: index into NavData.sources (0 by default)
        if self.src.shape[0] != self.sys.shape[0]:
            self.src = np.zeros(self.sys.shape[0], dtype=np.int16)

    def __len__(self) -> int:
        return int(self.sys.shape[0])

    def __getitem__(self, name: str) -> npt.NDArray[np.float64]:
        return self.values[name]

    @classmethod
    def empty(cls) -> KeplerEphemerides:
        return cls(
            sys=np.zeros(0, dtype="<U1"),
            prn=np.zeros(0, dtype=np.int16),
            toc_ns=np.zeros(0, dtype=np.int64),
            toe_ns=np.zeros(0, dtype=np.int64),
            line=np.zeros(0, dtype=np.int32),
            values={k: np.zeros(0) for k in KEPLER_FIELDS},
        )

    def take(self, idx: npt.NDArray[np.intp]) -> KeplerEphemerides:
        return KeplerEphemerides(
            sys=self.sys[idx],
            prn=self.prn[idx],
            toc_ns=self.toc_ns[idx],
            toe_ns=self.toe_ns[idx],
            line=self.line[idx],
            values={k: v[idx] for k, v in self.values.items()},
            src=self.src[idx],
        )

    @staticmethod
    def concat(parts: list[KeplerEphemerides]) -> KeplerEphemerides:
        if not parts:
            return KeplerEphemerides.empty()
        return KeplerEphemerides(
            sys=np.concatenate([p.sys for p in parts]),
            prn=np.concatenate([p.prn for p in parts]),
            toc_ns=np.concatenate([p.toc_ns for p in parts]),
            toe_ns=np.concatenate([p.toe_ns for p in parts]),
            line=np.concatenate([p.line for p in parts]),
            values={
                k: np.concatenate([p.values[k] for p in parts])
                for k in parts[0].values
                if all(k in p.values for p in parts)  # the CNAV family's adot/dndot too
            },
            src=np.concatenate([p.src for p in parts]),
        )


@dataclass
class GlonassEphemerides:
    """GLONASS broadcast state vectors in PZ-90 ECEF (m, m/s, m/s^2); toe in GPST ns.

    Clock: dts = -tau_n + gamma_n * (t - toe), stored as `taun_s` (= tau_n) and `gamn`.
    """

    prn: npt.NDArray[np.int16]
    toe_ns: npt.NDArray[np.int64]
    line: npt.NDArray[np.int32]
    taun_s: npt.NDArray[np.float64]
    gamn: npt.NDArray[np.float64]
    pos_m: npt.NDArray[np.float64]
    vel_mps: npt.NDArray[np.float64]
    acc_mps2: npt.NDArray[np.float64]
    svh: npt.NDArray[np.float64]
    freq_num: npt.NDArray[np.int16]
    age_d: npt.NDArray[np.float64]
    src: npt.NDArray[np.int16] = field(default_factory=lambda: np.zeros(0, np.int16))

    def __post_init__(self) -> None:  # src: index into NavData.sources (0 by default)
        if self.src.shape[0] != self.prn.shape[0]:
            self.src = np.zeros(self.prn.shape[0], dtype=np.int16)

    def __len__(self) -> int:
        return int(self.prn.shape[0])

    @classmethod
    def empty(cls) -> GlonassEphemerides:
        z = np.zeros(0)
        return cls(
            prn=np.zeros(0, np.int16),
            toe_ns=np.zeros(0, np.int64),
            line=np.zeros(0, np.int32),
            taun_s=z,
            gamn=z,
            pos_m=np.zeros((0, 3)),
            vel_mps=np.zeros((0, 3)),
            acc_mps2=np.zeros((0, 3)),
            svh=z,
            freq_num=np.zeros(0, np.int16),
            age_d=z,
        )

    def take(self, idx: npt.NDArray[np.intp]) -> GlonassEphemerides:
        return GlonassEphemerides(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def concat(parts: list[GlonassEphemerides]) -> GlonassEphemerides:
        if not parts:
            return GlonassEphemerides.empty()
        return GlonassEphemerides(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in parts])
                for f in fields(GlonassEphemerides)
            }
        )


@dataclass
class NavData:
    """Merged broadcast navigation data of one or more files.

    `iono` maps a model name to its 8 Klobuchar coefficients: "GPS" (alpha0..3, beta0..3),
    "BDS", "QZS"; "GAL" holds the 3 NeQuick ai coefficients, "BDGIM" BeiDou-3's 9 (neither
    is modelled). `iono_source` says where each came from (file and header record, or the
    log's message). RINEX 4 gives them as time-tagged `> ION` records: `iono_records` holds
    each (model, GPST ns of transmission, coefficients, file:line) and `at(t_ns)` the set in
    effect at a time.

    `modern` holds the records of messages read but not used for positioning, by "SYS MSG"
    (RINEX 4's GPS/QZSS CNAV and CNV2, BeiDou CNV1 and CNV2: their orbits are computable,
    with `adot`/`dndot`); `counts` the records read per "EPH SYS MSG" (or record kind) and
    `skipped` those passed over, by the same names (SBAS, NavIC, STO, EOP, ...).
    """

    kepler: KeplerEphemerides
    glonass: GlonassEphemerides
    iono: dict[str, npt.NDArray[np.float64]] = field(default_factory=dict)
    leap_seconds: int | None = None
    sources: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    iono_source: dict[str, str] = field(default_factory=dict)
    iono_records: list[tuple[str, int, npt.NDArray[np.float64], str]] = field(default_factory=list)
    modern: dict[str, KeplerEphemerides] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)

    @classmethod
    def empty(cls) -> NavData:
        return cls(KeplerEphemerides.empty(), GlonassEphemerides.empty())

    def at(self, t_ns: int) -> NavData:
        """This data with `iono` from the time-tagged records in effect at GPST `t_ns`: per
        model the latest transmitted at or before it, else the earliest (a drive that starts
        before the file's first broadcast). Without such records, `self`."""
        if not self.iono_records:
            return self
        iono, source = dict(self.iono), dict(self.iono_source)
        rank: dict[str, tuple[int, int]] = {}  # (in effect, its time or minus it) -> highest
        for model, t_rec, coeffs, where in self.iono_records:
            r = (1, t_rec) if t_rec <= t_ns else (0, -t_rec)
            if model not in rank or r >= rank[model]:
                rank[model] = r
                iono[model], source[model] = coeffs, where
        return dataclasses.replace(self, iono=iono, iono_source=source)

    def where(self, sys: str, idx: int) -> str:
        """`file:line` of record `idx` of the Kepler (or, `sys` "R", GLONASS) table."""
        t = self.glonass if sys == "R" else self.kepler
        src = int(t.src[idx])
        name = str(self.sources[src]) if src < len(self.sources) else "nav"
        ln = int(t.line[idx])
        return f"{name}:{ln}" if ln > 0 else name

    def systems(self) -> set[str]:
        s = {str(x) for x in np.unique(self.kepler.sys)}
        if len(self.glonass):
            s.add("R")
        return s

    @staticmethod
    def merge(parts: list[NavData]) -> NavData:
        """Merge several files' data; duplicate records (same satellite, toe, IODE) kept once."""
        kep = KeplerEphemerides.concat([p.kepler for p in parts])
        glo = GlonassEphemerides.concat([p.glonass for p in parts])
        offset = np.cumsum([0] + [len(p.sources) for p in parts])[:-1]  # into merged sources
        if parts:
            kep.src = np.concatenate(
                [p.kepler.src + o for p, o in zip(parts, offset, strict=True)]
            ).astype(np.int16)
            glo.src = np.concatenate(
                [p.glonass.src + o for p, o in zip(parts, offset, strict=True)]
            ).astype(np.int16)
        if len(kep):
            key = np.stack(
                [
                    np.frombuffer(kep.sys.astype("<U1").tobytes(), dtype=np.uint32).astype(
                        np.int64
                    ),
                    kep.prn.astype(np.int64),
                    kep.toe_ns,
                    kep["iode"].astype(np.int64),
                    kep["codes"].astype(np.int64) & 0x7,  # Galileo I/NAV vs F/NAV
                ],
                axis=1,
            )
            _, first = np.unique(key, axis=0, return_index=True)
            kep = kep.take(np.sort(first))
        if len(glo):
            gkey = np.stack([glo.prn.astype(np.int64), glo.toe_ns], axis=1)
            _, gfirst = np.unique(gkey, axis=0, return_index=True)
            glo = glo.take(np.sort(gfirst))
        iono: dict[str, npt.NDArray[np.float64]] = {}
        source: dict[str, str] = {}
        leap = None
        for p in parts:
            for k, v in p.iono.items():
                if k not in iono and np.any(v != 0):
                    iono[k] = v
                    source[k] = p.iono_source.get(k, ", ".join(str(s) for s in p.sources))
            if leap is None:
                leap = p.leap_seconds
        return NavData(
            kepler=kep,
            glonass=glo,
            iono=iono,
            leap_seconds=leap,
            sources=[s for p in parts for s in p.sources],
            warnings=[w for p in parts for w in p.warnings],
            iono_source=source,
            iono_records=[r for p in parts for r in p.iono_records],
            modern=_merge_modern(parts, [int(o) for o in offset]),
            counts=_sum_counts([p.counts for p in parts]),
            skipped=_sum_counts([p.skipped for p in parts]),
        )


def _merge_modern(parts: list[NavData], offsets: list[int]) -> dict[str, KeplerEphemerides]:
    out: dict[str, KeplerEphemerides] = {}
    for k in dict.fromkeys(k for p in parts for k in p.modern):
        have = [(p.modern[k], o) for p, o in zip(parts, offsets, strict=True) if k in p.modern]
        table = KeplerEphemerides.concat([t for t, _ in have])
        table.src = np.concatenate([t.src + o for t, o in have]).astype(np.int16)
        out[k] = table
    return out


def _sum_counts(parts: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in parts:
        for k, n in d.items():
            out[k] = out.get(k, 0) + n
    return out
