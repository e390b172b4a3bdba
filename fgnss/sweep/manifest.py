"""The sweep manifest: drives × settings × methods, validated like the config before anything
runs, and expanded into one `RunSpec` per (drive, setting) that carries paths and `--set`
strings only (what goes through the scheduler)."""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fgnss.config import dump_config, load_config
from fgnss.errors import ConfigError
from fgnss.methods import METHODS

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DriveEntry(_Strict):
    """One drive: its files (relative to the manifest) or an embedded dataset's name."""

    name: str
    dataset: str | None = None  # an embedded dataset (fgnss demo's), generated once
    obs: str | None = None
    nav: list[str] = Field(default_factory=list)
    truth: str | None = None
    truth_ecef: list[float] | None = None  # a static point instead of a truth file
    truth_llh: list[float] | None = None
    bag: str | None = None
    lidar_topic: str = "/velodyne_points"
    imu_topic: str = "/imu/data"
    pcd_dir: str | None = None
    yaw_csv: str | None = None
    obstacles: str | None = None
    rtklib_pos: str | None = None
    set: list[str] = Field(default_factory=list)  # overrides for this drive (a static mount)
    methods: list[str] | None = None  # instead of the manifest's

    @model_validator(mode="after")
    def _one_source(self) -> DriveEntry:
        if not NAME.match(self.name):
            raise ValueError(f"name {self.name!r}: use letters, digits, '_', '-', '.'")
        if (self.dataset is None) == (self.obs is None):
            raise ValueError("give either `dataset` (an embedded dataset) or `obs` (a file)")
        if self.dataset is not None and (self.nav or self.bag or self.pcd_dir or self.truth):
            raise ValueError("an embedded `dataset` brings its own files; drop obs/nav/bag/truth")
        if sum(x is not None for x in (self.truth, self.truth_ecef, self.truth_llh)) > 1:
            raise ValueError("give only one of truth, truth_ecef, truth_llh")
        return self


class Manifest(_Strict):
    """`fgnss sweep`'s input (docs/sweep.md)."""

    drives: list[DriveEntry] = Field(min_length=1)
    methods: list[str] = Field(min_length=1)
    config: str | None = None  # a preset name or a YAML file (relative to the manifest)
    set: list[str] = Field(default_factory=list)  # overrides for every run
    grid: dict[str, list[Any]] = Field(default_factory=dict)  # the cartesian product
    settings: list[dict[str, Any]] = Field(default_factory=list)  # explicit combinations
    metric: str = "mae_3d_m"  # what "best" means in the report
    report_metrics: list[str] = Field(
        default_factory=lambda: ["mae_3d_m", "rmse_h_m", "p95_h_m", "availability"]
    )
    report: bool = False  # each run's own report.html (off: figures cost a second a run)

    @model_validator(mode="after")
    def _check(self) -> Manifest:
        names = [d.name for d in self.drives]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"drive names must be unique; repeated: {', '.join(dup)}")
        for k, v in self.grid.items():
            if not v:
                raise ValueError(f"grid key {k!r} has no values")
        return self


# higher is better for these; lower for every other metric
HIGHER_IS_BETTER = {"availability", "n_solved", "pct_3d_lt_5m", "pct_3d_lt_10m"}


@dataclass(frozen=True)
class RunSpec:
    """One (drive, setting) solve, as plain data: what a worker needs to run it."""

    drive: str
    setting_id: str
    swept: dict[str, Any]  # the swept keys' values (the table's columns)
    sets: list[str]  # every --set, in order: manifest, drive, setting, output
    config: str | None
    methods: list[str]
    inputs: dict[str, Any]  # DriveEntry fields with absolute paths
    out_dir: str
    config_yaml: str = ""  # the resolved config as the run will write it (resume check)
    extra: dict[str, Any] = field(default_factory=dict)


def _set_string(key: str, value: Any) -> str:
    """A --set assignment whose YAML value reads back as `value` (JSON is YAML)."""
    return f"{key}={json.dumps(value)}"


def setting_id(swept: dict[str, Any]) -> str:
    """A readable folder name for a setting: `key=value` pairs (the last part of each key),
    or `default`; long ones end in a hash of the whole setting so that ids stay unique."""
    if not swept:
        return "default"
    parts = []
    for k, v in swept.items():
        text = v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))
        parts.append(f"{k.rsplit('.', 1)[-1]}={text}")
    sid = re.sub(r"[^A-Za-z0-9_.=,+-]", "", "_".join(parts))
    digest = hashlib.sha1(json.dumps(swept, sort_keys=True).encode()).hexdigest()[:8]
    short_keys = [k.rsplit(".", 1)[-1] for k in swept]
    if len(sid) > 80 or len(set(short_keys)) < len(short_keys):
        sid = f"{sid[:60]}-{digest}"
    return sid


def settings_of(m: Manifest) -> list[dict[str, Any]]:
    """The explicit settings (or one empty one) × the grid's cartesian product."""
    base = m.settings or [{}]
    keys = list(m.grid)
    combos = [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*m.grid.values())]
    out = []
    for b in base:
        for c in combos:
            clash = set(b) & set(c)
            if clash:
                raise ConfigError(f"key(s) {', '.join(sorted(clash))} in both grid and settings")
            out.append({**b, **c})
    return out


def _abs(root: Path, p: str | None) -> str | None:
    return None if p is None else str((root / p).resolve())


def load_manifest(path: str | Path) -> tuple[Manifest, Path]:
    """The manifest at `path` and its folder (relative paths resolve there)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as err:
        raise ConfigError(f"{p}: cannot read the manifest: {err.strerror or err}") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{p}: not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: a manifest is a mapping with drives, methods and grid")
    try:
        return Manifest.model_validate(data), p.resolve().parent
    except ValidationError as err:
        e = err.errors()[0]
        loc = ".".join(str(x) for x in e["loc"])
        raise ConfigError(f"{p}: manifest key '{loc}': {e['msg']}") from err


def expand(m: Manifest, root: Path, out: Path, where: str = "manifest") -> list[RunSpec]:
    """Every (drive, setting) run, each checked now: the config resolves with its overrides,
    its methods exist and have the inputs they need, its files are there. Raises ConfigError
    naming the drive, the setting and what is wrong."""
    from fgnss.datasets import DATASETS

    runs: list[RunSpec] = []
    settings = settings_of(m)
    for d in m.drives:
        meths = d.methods or m.methods
        unknown = [x for x in meths if x not in METHODS]
        if unknown:
            raise ConfigError(
                f"{where}: drive {d.name}: unknown method(s) {', '.join(unknown)}; "
                f"known: {', '.join(METHODS)}"
            )
        inputs = d.model_dump()
        extra_sets: list[str] = []
        if d.dataset is not None:
            if d.dataset not in DATASETS:
                raise ConfigError(
                    f"{where}: drive {d.name}: unknown dataset {d.dataset!r}; "
                    f"available: {', '.join(DATASETS)}"
                )
            extra_sets = list(DATASETS[d.dataset].solve_sets)
        else:
            for k in ("obs", "truth", "bag", "pcd_dir", "yaw_csv", "obstacles", "rtklib_pos"):
                inputs[k] = _abs(root, inputs[k])
                if inputs[k] is not None and not Path(inputs[k]).exists():
                    raise ConfigError(f"{where}: drive {d.name}: {k} {inputs[k]} not found")
            inputs["nav"] = [_abs(root, n) for n in d.nav]
            for n in inputs["nav"]:
                if not Path(n).exists():
                    raise ConfigError(f"{where}: drive {d.name}: nav {n} not found")
        has_lidar = d.dataset is not None or any(
            inputs[k] is not None for k in ("bag", "pcd_dir", "obstacles")
        )
        gated = [x for x in meths if METHODS[x].gated]
        if gated and not has_lidar:
            raise ConfigError(
                f"{where}: drive {d.name}: method(s) {', '.join(gated)} gate with a LiDAR, "
                "and this drive has no bag, pcd_dir, obstacles or dataset"
            )
        config = m.config
        if config is not None and ("/" in config or config.endswith((".yaml", ".yml"))):
            config = _abs(root, config)
        for s in settings:
            sid = setting_id(s)
            sets = [*m.set, *extra_sets, *d.set, *(_set_string(k, v) for k, v in s.items())]
            sets.append(f"output.report={json.dumps(m.report)}")
            try:
                cfg = load_config(config, sets)
            except ConfigError as err:
                raise ConfigError(f"{where}: drive {d.name}, setting {sid}: {err}") from err
            runs.append(
                RunSpec(
                    d.name,
                    sid,
                    dict(s),
                    sets,
                    config,
                    list(meths),
                    inputs,
                    str(out / d.name / sid),
                    dump_config(cfg),
                )
            )
    ids = [(r.drive, r.setting_id) for r in runs]
    if len(set(ids)) < len(ids):
        raise ConfigError(f"{where}: two settings give the same folder name; list them apart")
    return runs


Direction = Literal["min", "max"]


def direction(metric: str) -> Direction:
    return "max" if metric in HIGHER_IS_BETTER else "min"
