"""Measure each RTKLIB 2.4.3 quirk that `gnss.compat: rtklib` reproduces: the position
change when that one choice is put back to the ICD's, on the recordings of ../shared/data
(or $FGNSS_DATA), and the ICD mode's distance from RTKLIB's own fixes.

    python tools/rtklib_quirks.py [--json FILE]

Prints one table row per quirk and drive: epochs compared, median and max 3D change (mm).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from fgnss.config import DEFAULT_CODES, Config, load_config
from fgnss.gnss import constants as k
from fgnss.gnss import ephemeris, observables
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.epoch_solvers import EpochSolutions, solve_epochs
from fgnss.gnss.model import EpochSolverOptions
from fgnss.gnss.obsdata import ObsData
from fgnss.gnss.observables import IONO_BDS, EpochBatch, prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.io.rtklib import read_rtklib_pos
from fgnss.io.ubx import read_ubx


def data_root() -> Path:
    env = os.environ.get("FGNSS_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
    if not root.is_dir():
        sys.exit(f"real data not found at {root}: set $FGNSS_DATA")
    return root


@contextlib.contextmanager
def patched(obj: Any, name: str, new: Any) -> Iterator[None]:
    old = getattr(obj, name)
    setattr(obj, name, new)
    try:
        yield
    finally:
        setattr(obj, name, old)


def signal_fallback() -> contextlib.AbstractContextManager[None]:
    """RTKLIB's one first-frequency code, then the ICD mode's fallbacks (B2I, E5b, ...)."""
    orig = observables.rtklib_codes

    def codes(obs: ObsData, systems: Any) -> dict[str, list[str]]:
        out = orig(obs, systems)
        return {s: out[s] + [c for c in DEFAULT_CODES.get(s, []) if c not in out[s]] for s in out}

    return patched(observables, "rtklib_codes", codes)


def galileo_bgd_e5a() -> contextlib.AbstractContextManager[None]:
    orig = observables.group_delay_s

    def gd(sys, code, f, tgd1, tgd2, gal, rtklib):  # type: ignore[no-untyped-def]
        return orig(sys, code, f, tgd1, np.where(sys == "E", tgd1, tgd2), gal, rtklib)

    return patched(observables, "group_delay_s", gd)


def selected_record_tgd() -> contextlib.AbstractContextManager[None]:
    return patched(observables, "first_record_index", lambda kep: np.arange(len(kep)))


def sisa_as_is() -> contextlib.AbstractContextManager[None]:
    orig = ephemeris.galileo_sisa_variance_m2
    return patched(ephemeris, "galileo_sisa_variance_m2", lambda v, rtklib=False: orig(v, False))


def galileo_nearest_toe() -> contextlib.AbstractContextManager[None]:
    orig = ephemeris.select_kepler

    def sel(kep, sys, prn, t, gal=None, rtklib=False):  # type: ignore[no-untyped-def]
        return orig(kep, sys, prn, t, gal, False)

    return patched(ephemeris, "select_kepler", sel)


def iono_variance_squared(b: EpochBatch) -> None:
    b.iono_var_scale = b.iono_scale**2


def bds_klobuchar(b: EpochBatch) -> None:
    if "BDS" not in b.iono_coeffs:
        return
    c = b.sys == "C"
    b.iono_model = np.where(c, IONO_BDS, b.iono_model).astype(np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(c, (k.FREQ_B1I_HZ / b.freq_hz) ** 2, b.iono_scale)
    b.iono_scale = np.nan_to_num(s)
    b.iono_var_scale = np.where(c, b.iono_scale**2, b.iono_var_scale)


QUIRKS: dict[str, tuple[Callable[[], contextlib.AbstractContextManager[None]] | None,
                        Callable[[EpochBatch], None] | None]] = {
    "first-frequency code only (no B2I/E5b fallback)": (signal_fallback, None),
    "group delay of the first record (gettgd)": (selected_record_tgd, None),
    "Galileo E1 with BGD(E1,E5b) (ICD F/NAV-style E5a: tested)": (galileo_bgd_e5a, None),
    "Galileo SISA through RTKLIB's index truncation": (sisa_as_is, None),
    "Galileo I/NAV only, toe before the epoch": (galileo_nearest_toe, None),
    "iono variance x (f1/f)^2, not (f1/f)^4": (None, iono_variance_squared),
    "BeiDou ionosphere: GPS model scaled (not BDS Klobuchar)": (None, bds_klobuchar),
}  # fmt: skip


def solve(obs: ObsData, nav: NavData, cfg: Config, edit: Callable[[EpochBatch], None] | None
          ) -> tuple[EpochBatch, EpochSolutions]:  # fmt: skip
    b = prepare_epochs(obs, nav, cfg.gnss)
    if edit is not None:
        edit(b)
    return b, solve_epochs(b, cfg.gnss, cfg.solver, EpochSolverOptions(15.0, "rtklib"))


def distance_mm(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    d = np.linalg.norm(a - b, axis=1)
    d = d[np.isfinite(d)] * 1e3
    if d.size == 0:
        return {"n": 0}
    return {"n": int(d.size), "median_mm": float(np.median(d)), "max_mm": float(d.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    d = data_root()
    t, u, g = d / "tst2019", d / "ubx", d / "geonet0759"
    log = read_ubx(u / "f9p_rawx_sfrbx.ubx")
    assert log.obs is not None
    drives = {
        "geonet0759 G": (read_obs(g / "07590920.05o"), read_navs([g / "07590920.05n"]), "[G]",
                         g / "rtklib_spp_G.pos"),
        "tst2019 GC": (read_obs(t / "COM3_190428_124409.obs"),
                       read_navs([t / "hksc1180.19n", t / "hksc1180.19b"]), "[G,C]",
                       t / "rtklib_spp_GC.pos"),
        "f9p log GREJC": (log.obs, log.nav, "[G,R,E,J,C]",
                          u / "f9p_rawx_sfrbx.rtklib_spp_GREJC_gal_logiono.pos"),
    }  # fmt: skip
    rows: list[dict[str, Any]] = []
    for name, (obs, nav, systems, pos) in drives.items():
        cfg = load_config("rtklib", [f"gnss.systems={systems}"])
        ref = read_rtklib_pos(pos)
        b0, base = solve(obs, nav, cfg, None)
        j = np.searchsorted(b0.t_ns, ref.t_ns - 500_000_000)
        rows.append({"drive": name, "what": "compat: rtklib vs RTKLIB's .pos",
                     **distance_mm(base.x_ecef_m[j], ref.x_ecef_m)})  # fmt: skip
        icd = load_config(None, [f"gnss.systems={systems}", "gnss.weighting=rtklib",
                                 "gnss.elevation_mask_deg=15"])  # fmt: skip
        _, s_icd = solve(obs, nav, icd, None)
        n_flag = int(np.sum(s_icd.status == "chi2_fail"))
        rows.append({"drive": name, "what": f"ICD mode vs RTKLIB's .pos ({n_flag} chi2_fail kept)",
                     **distance_mm(s_icd.x_ecef_m[j], ref.x_ecef_m)})  # fmt: skip
        for quirk, (patch, edit) in QUIRKS.items():
            with patch() if patch is not None else contextlib.nullcontext():
                _, s = solve(obs, nav, cfg, edit)
            both = (base.status == "ok") & (s.status == "ok")
            r = distance_mm(s.x_ecef_m[both], base.x_ecef_m[both])
            r["epochs_changed_status"] = int(np.sum(base.status != s.status))
            rows.append({"drive": name, "what": quirk, **r})
    w = max(len(r["what"]) for r in rows)
    head = f"{'drive':16s} {'ICD choice instead of RTKLIB quirk':{w}s}"
    print(f"{head}     n  median mm     max mm  status")
    for r in rows:
        if r.get("n", 0) == 0:
            print(f"{r['drive']:16s} {r['what']:{w}s}     0")
            continue
        print(f"{r['drive']:16s} {r['what']:{w}s} {r['n']:5d} {r['median_mm']:10.3f} "
              f"{r['max_mm']:10.3f}  {r.get('epochs_changed_status', '')}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
