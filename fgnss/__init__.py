"""fgnss: factor-graph GNSS positioning for urban canyons with LiDAR-based NLOS gating."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("fgnss")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+src"

__all__ = ["__version__"]
