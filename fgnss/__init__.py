"""fgnss: factor-graph GNSS positioning for urban canyons with LiDAR-based NLOS gating.

The public API (docs/api.md): `solve()` a drive into per-method results (`.to_pandas()`),
`Positioner` for one epoch at a time, the readers `read_obs`, `read_navs`, `read_ubx`,
`read_truth`, `load_config`, and `run_sweep` (`fgnss sweep`). Names are imported on first
use, so `import fgnss` is light.
"""

from importlib import import_module
from typing import Any

__version__ = "0.1.0"  # the package's version (pyproject reads it from here)

_LAZY = {
    "solve": "fgnss.api",
    "Positioner": "fgnss.api",
    "Results": "fgnss.api",
    "MethodSolution": "fgnss.api",
    "read_obs": "fgnss.gnss.rinex",
    "read_nav": "fgnss.gnss.rinex_nav",
    "read_navs": "fgnss.gnss.rinex_nav",
    "read_ubx": "fgnss.io.ubx",
    "read_truth": "fgnss.io.truth",
    "load_config": "fgnss.config",
    "Config": "fgnss.config",
    "FgnssError": "fgnss.errors",
    "run_sweep": "fgnss.sweep.runner",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fgnss' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The module's own names and the lazy public ones (tab completion in IPython/Jupyter)."""
    return sorted({*globals(), *_LAZY})
