"""Shared fixtures: the real recordings of ../shared/data (or $FGNSS_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _data_root() -> Path | None:
    env = os.environ.get("FGNSS_DATA")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "data"]:
        if cand.is_dir():
            return cand
    return None


@pytest.fixture(scope="session")
def data_dir() -> Path:
    root = _data_root()
    if root is None:
        pytest.skip("real data not found: set $FGNSS_DATA or place ../shared/data beside the repo")
    return root


@pytest.fixture(scope="session")
def dataset(data_dir: Path):  # type: ignore[no-untyped-def]
    """dataset('tst2019') -> folder, skipping when that recording is absent."""

    def get(name: str) -> Path:
        p = data_dir / name
        if not p.is_dir():
            pytest.skip(f"recording {name} not in {data_dir}")
        return p

    return get


def sim_solve_args(d: Path, out: Path, *extra: str) -> list[str]:
    """`fgnss solve` arguments for a simulated drive folder (RINEX, nav, bag), then `extra`."""
    return [
        "solve",
        "--obs",
        str(d / "rover.obs"),
        "--nav",
        str(d / "rover.nav"),
        "--bag",
        str(d / "drive.bag"),
        *extra,
        "--out",
        str(out),
    ]
