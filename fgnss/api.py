"""The public Python API: `solve()` a drive into per-method results, `Positioner` for one
epoch at a time. The command line is a thin layer over the same functions.

    import fgnss
    res = fgnss.solve("rover.obs", nav=["brdc.nav"], methods=["wls-ef", "fgo"],
                      truth="truth.csv")
    res["fgo"].to_pandas()          # the columns of fgo.csv
    res.metrics["fgo"]["rmse_h_m"]  # as metrics.json
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.config import Config, load_config
from fgnss.errors import FgnssError

PathLike = str | Path


@dataclass
class MethodSolution:
    """One method's fixes over the drive (one row per epoch, failures included)."""

    name: str
    gps_week: npt.NDArray[np.int64]
    tow_s: npt.NDArray[np.float64]
    x_ecef_m: npt.NDArray[np.float64]  # (E, 3), NaN without a position
    cov_ecef_m2: npt.NDArray[np.float64]  # (E, 3, 3)
    status: npt.NDArray[np.str_]
    n_sats: npt.NDArray[np.int64]
    n_excluded: npt.NDArray[np.int64]
    hdop: npt.NDArray[np.float64]
    seconds: float

    def to_pandas(self) -> Any:
        """A pandas DataFrame with the columns of `<method>.csv` (docs/outputs.md)."""
        import pandas as pd

        from fgnss.gnss.frames import ecef_to_geodetic

        have = np.all(np.isfinite(self.x_ecef_m), axis=1)
        llh = np.full((len(have), 3), np.nan)
        if np.any(have):
            llh[have] = ecef_to_geodetic(self.x_ecef_m[have])
        return pd.DataFrame(
            {
                "gps_week": self.gps_week,
                "tow_s": self.tow_s,
                "x_ecef_m": self.x_ecef_m[:, 0],
                "y_ecef_m": self.x_ecef_m[:, 1],
                "z_ecef_m": self.x_ecef_m[:, 2],
                "lat_deg": llh[:, 0],
                "lon_deg": llh[:, 1],
                "h_m": llh[:, 2],
                "n_sats": self.n_sats,
                "n_excluded": self.n_excluded,
                "hdop": self.hdop,
                "status": self.status.astype(str),
            }
        )


class Results(Mapping[str, MethodSolution]):
    """Per-method solutions (`res["fgo"]`), `metrics` (as metrics.json's `methods`) and
    `warnings` of the measurement model; `to_pandas()` stacks every method with a `method`
    column."""

    def __init__(
        self,
        methods: dict[str, MethodSolution],
        metrics: dict[str, dict[str, Any]],
        warnings: list[str],
        out: Path | None,
    ) -> None:
        self._methods = methods
        self.metrics = metrics
        self.warnings = warnings
        self.out = out

    def __getitem__(self, name: str) -> MethodSolution:
        return self._methods[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._methods)

    def __len__(self) -> int:
        return len(self._methods)

    def to_pandas(self) -> Any:
        import pandas as pd

        frames = [m.to_pandas().assign(method=name) for name, m in self._methods.items()]
        return pd.concat(frames, ignore_index=True)


def _config(config: Config | PathLike | None, sets: Sequence[str]) -> Config:
    if isinstance(config, Config):
        return load_config(None, list(sets)) if sets else config
    return load_config(config, list(sets))


def _truth(truth: Any) -> Any:
    from fgnss.io.truth import Truth, read_truth, static_truth_ecef, static_truth_llh

    if truth is None or isinstance(truth, Truth):
        return truth
    if isinstance(truth, str | Path):
        return read_truth(truth)
    vals = tuple(float(v) for v in truth)
    if len(vals) == 3 and abs(vals[0]) > 360:  # metres from the Earth's centre
        return static_truth_ecef((vals[0], vals[1], vals[2]))
    return static_truth_llh(vals)


def solve(
    obs: PathLike,
    nav: PathLike | Sequence[PathLike] = (),
    *,
    methods: Sequence[str] | None = None,
    truth: Any = None,
    config: Config | PathLike | None = None,
    sets: Sequence[str] = (),
    bag: PathLike | None = None,
    lidar_topic: str = "/velodyne_points",
    imu_topic: str = "/imu/data",
    pcd_dir: PathLike | None = None,
    yaw_csv: PathLike | None = None,
    obstacles: PathLike | None = None,
    out: PathLike | None = None,
    force: bool = False,
) -> Results:
    """Solve a drive with the chosen methods (default: the config's `output.methods`).

    `obs`: RINEX observations (plain or compressed) or a u-blox log; `nav`: RINEX nav file(s);
    `truth`: a truth file, a `Truth`, an ECEF (x, y, z) or a (lat, lon[, h]) static point;
    `config`: a preset name, a YAML path or a Config, `sets`: `key=value` overrides; a LiDAR
    drive from `bag` (PointCloud2 + Imu topics) or `pcd_dir`/`yaw_csv`; static `obstacles`.
    With `out`, every output file is written there as `fgnss solve --out` does; without it,
    nothing is kept on disk. Errors are `FgnssError`s naming the file and what is wrong.
    """
    from fgnss.pipeline import run_solve

    cfg = _config(config, sets)
    navs = [nav] if isinstance(nav, str | Path) else list(nav)
    meths = list(methods) if methods is not None else list(cfg.output.methods)
    from fgnss.sources.drive import open_files

    drive = open_files(
        obs, navs, truth=_truth(truth), bag=bag, lidar_topic=lidar_topic, imu_topic=imu_topic,
        pcd_dir=pcd_dir, yaw_csv=yaw_csv, obstacles=obstacles,
    )  # fmt: skip
    if out is None:
        cfg = cfg.model_copy(update={"output": cfg.output.model_copy(update={"report": False})})
        with tempfile.TemporaryDirectory(prefix="fgnss-") as tmp:
            res = run_solve(drive, cfg, meths, Path(tmp) / "run")
    else:
        from fgnss.config import resolve_config_path

        read = [] if config is None or isinstance(config, Config) else [config]
        res = run_solve(
            drive, cfg, meths, out, force=force, inputs=[resolve_config_path(c) for c in read]
        )
    b = res.batch
    sols = {
        m: MethodSolution(
            m,
            b.week,
            b.tow_s,
            r.sol.x_ecef_m,
            r.sol.cov_ecef_m2,
            r.sol.status,
            r.sol.n_sats,
            r.n_excluded,
            r.sol.dop[:, 2],
            r.seconds,
        )
        for m, r in res.methods.items()
    }
    return Results(sols, res.metrics, list(b.warnings), None if out is None else Path(out))


class Positioner:
    """Online positioning, one epoch at a time: `step(obs_epoch, nav)` returns that epoch's
    causal fix (`LiveFix`: t_ns, x_ecef_m, llh, status, n_sat, latency_s). `mode` is `isam2`
    or `fixed-lag`; `obstacles` (an EpochObstacles) gates the epoch's pseudoranges."""

    def __init__(
        self, config: Config | PathLike | None = None, mode: str = "isam2", sets: Sequence[str] = ()
    ) -> None:
        from fgnss.live import LivePositioner

        self._pos = LivePositioner(_config(config, sets), mode)

    def step(self, obs_epoch: Any, nav: Any, obstacles: Any = None) -> Any:
        return self._pos.step(obs_epoch, nav, obstacles)

    def run(self, obs: PathLike, nav: PathLike | Sequence[PathLike]) -> list[Any]:
        """Every epoch of a RINEX or UBX file through `step`, as fast as it goes."""
        from fgnss.sources.stream import iter_epochs

        navs = [Path(nav)] if isinstance(nav, str | Path) else [Path(p) for p in nav]
        return [self.step(o, n) for o, n, _ in iter_epochs(str(obs), navs, pace=0.0)]


__all__ = ["FgnssError", "MethodSolution", "Positioner", "Results", "solve"]
