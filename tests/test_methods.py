"""The method registry and the status vocabulary."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fgnss.config import load_config
from fgnss.errors import ConfigError
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_navs
from fgnss.methods import METHODS, Status, check_methods, epoch_options, is_fix
from fgnss.pipeline import solve_batch

G = Path(__file__).resolve().parent.parent / "datasets" / "geonet0759"


def test_the_design_names_and_their_records() -> None:
    assert list(METHODS) == ["ls", "ls-ef", "wls-ef", "wls-ef-ne", "fgo-epoch", "fgo", "fgo-ne",
                             "fgo-gnc", "isam2", "isam2-ne",
                             "fixed-lag", "fixed-lag-ne"]  # fmt: skip
    assert {m for m, r in METHODS.items() if r.gated} == {m for m in METHODS if m.endswith("-ne")}
    cfg = load_config(None, ["gnss.elevation_mask_deg=15"])
    assert epoch_options("ls", cfg).elevation_mask_deg is None
    assert epoch_options("ls-ef", cfg).weighting == "unit"
    assert epoch_options("fgo", cfg) == epoch_options("wls-ef", cfg)
    with pytest.raises(ConfigError, match="did you mean 'fgo-ne'"):
        check_methods(["fgo-nee"], cfg)
    with pytest.raises(ConfigError, match="needs obstacles"):
        check_methods(["isam2-ne"], cfg, have_obstacles=False)


def test_every_status_a_drive_gives_is_in_the_vocabulary() -> None:
    cfg = load_config(None, ["gnss.systems=[G]", "gnss.exclude=[G07,G08]"])
    b = prepare_epochs(read_obs(G / "07590920.05o"), read_navs([G / "07590920.05n"]), cfg.gnss)
    res = solve_batch(b, cfg, ["ls", "ls-ef", "wls-ef", "fgo-epoch", "fgo", "isam2"])
    vocab = {s.value for s in Status}
    for m, r in res.items():
        assert set(r.sol.status.tolist()) <= vocab, m
        fix = is_fix(r.sol.status)
        assert np.all(np.isfinite(r.sol.x_ecef_m[fix])), m


def test_obstacles_without_a_gated_method_are_said_to_gate_nothing(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A LiDAR drive solved with the default methods (ls, ls-ef, wls-ef) detects vehicles
    and gates nothing: a warning naming the -ne methods; none once one is asked for."""
    cfg = load_config(None, [])
    check_methods(["ls", "wls-ef"], cfg, have_obstacles=True, have_lidar=True)
    assert "gate nothing" in caplog.text and "wls-ef-ne" in caplog.text
    caplog.clear()
    check_methods(["wls-ef", "wls-ef-ne"], cfg, have_obstacles=True, have_lidar=True)
    check_methods(["wls-ef"], cfg, have_obstacles=False, have_lidar=False)
    assert "gate nothing" not in caplog.text
