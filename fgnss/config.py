"""Configuration: pydantic models per stage, YAML presets, `--set key=value` overrides.

Resolution order: the packaged `default.yaml`, then a user YAML (`--config`), then each
`--set` (value parsed as YAML). Unknown keys are errors that name the closest valid key."""

from __future__ import annotations

import difflib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, Field, ValidationError

from fgnss.config_lidar import LidarConfig, MapConfig, OdometryConfig
from fgnss.config_types import (
    SATELLITE_PATTERN,
    SYSTEMS,
    Deg90,
    NonNeg,
    NonNegInt,
    Pos,
    PosInt,
    Prob,
    SystemLetter,
    Unit,
    _Model,
)
from fgnss.errors import ConfigError

DEFAULT_CODES: dict[str, list[str]] = {
    # priority per system; RINEX 2 names (C1, P1, ...) included for RINEX 2 files
    "G": ["C1C", "C1", "C1W", "P1", "C1X", "C1P"],
    "J": ["C1C", "C1", "C1X", "C1Z"],
    "E": ["C1C", "C1X", "C1B", "C1", "C7Q", "C7X", "C5Q", "C5X"],
    "C": ["C2I", "C1I", "C2X", "C2Q", "C2", "C7I", "C6I"],
    "R": ["C1C", "C1", "C1P", "P1"],
}


class PaperWeightConfig(_Model):
    """Eq. (8) of Wen et al. 2019 (the SNR/elevation model of Herrera et al. 2016).

    T_dbhz is the C/N0 at and above which only the elevation term remains. It is not in the
    paper's Table I; 50 dB-Hz is the value of the authors' own implementation (GraphGNSSLib)
    and the top of a u-blox receiver's C/N0 range, so weights vary over all observed values."""

    T_dbhz: NonNeg = 50.0  # C/N0 (dB-Hz) from which only the elevation term remains
    a: Pos = 30.0  # eq. (8) a
    A: Pos = 32.0  # eq. (8) A (Table I)
    F_dbhz: NonNeg = 10.0  # eq. (8) F (dB-Hz)


class RtklibWeightConfig(_Model):
    """RTKLIB 2.4.3 SPP error model: err = (factor, base m, elevation m), EFACT per system."""

    err: list[float] = Field(default_factory=lambda: [100.0, 0.003, 0.003])  # factor, a, b (m)
    efact_glonass: Pos = 1.5  # GLONASS error factor (RTKLIB EFACT_GLO)


class GnssConfig(_Model):
    systems: list[SystemLetter] = Field(default_factory=lambda: list(SYSTEMS), min_length=1)
    elevation_mask_deg: Deg90 = 20.0
    weighting: Literal["paper", "rtklib", "unit"] = "paper"
    iono: Literal["klobuchar", "none"] = "klobuchar"
    tropo: Literal["saastamoinen", "none"] = "saastamoinen"
    snr_threshold_dbhz: NonNeg = 45.0
    codes: dict[str, list[str]] = Field(
        default_factory=lambda: dict(DEFAULT_CODES)
    )  # pseudorange code priority per system
    compat: Literal["icd", "rtklib"] = "icd"
    paper_weight: PaperWeightConfig = Field(default_factory=PaperWeightConfig)
    rtklib_weight: RtklibWeightConfig = Field(default_factory=RtklibWeightConfig)
    sigma0_m: Pos = 1.0
    humidity: Unit = 0.7
    use_unhealthy: bool = False  # also use satellites whose ephemeris says unhealthy
    exclude: list[Annotated[str, Field(pattern=SATELLITE_PATTERN)]] = Field(default_factory=list)
    min_cn0_dbhz: NonNeg = 0.0
    fde: Literal["none", "raim"] = "none"  # fault detection and exclusion in the epoch solvers
    chi2_alpha: Prob = 0.001  # false-alarm rate of the chi-square test of each fix
    fde_max_exclusions: NonNegInt = 5  # satellites FDE may exclude from one epoch


class SolverConfig(_Model):
    max_iter: PosInt = 10
    tol_m: Pos = 1e-4
    lm_max_iter: NonNegInt = 50  # Levenberg-Marquardt fallback iterations
    lm_rel_tol: Pos = 1e-12
    max_gdop: Pos = 30.0


class GatingConfig(_Model):
    # bus (the paper), bus-ray (exact ray test on the tracked vehicles), panorama (one scan,
    # Kumar's image), map (the accumulated static map), bus+map (bus-ray + map), none
    detector: Literal["bus", "bus-ray", "panorama", "map", "bus+map", "none"] = "bus+map"
    policy: Literal["drop", "robust", "inflate"] = "drop"
    theta_thres_deg: Deg90 = 5.0  # paper criterion: elevation margin above the bus edge (deg)
    s_threshold: NonNeg = 10.0  # paper criterion: S threshold (Table I)
    yaw_sigma_deg: NonNeg = 0.2  # bus-ray: yaw uncertainty -> `uncertain` margin
    margin_m: NonNeg = 0.0  # bus-ray: extra box margin (m) for extrinsic/box uncertainty
    panorama_window_deg: Pos = 2.0  # panorama detector: window about the satellite (deg)
    panorama_threshold: Unit = 0.3  # panorama detector: occupied fraction that means NLOS
    uncertain_as_nlos: bool = True  # gate satellites at an obstacle edge too
    map_test: Literal["ray", "panorama"] = "ray"  # map detectors: height-map ray test or Kumar
    facade_extension_m: NonNeg = 60.0  # map: a facade whose top the top beam cut may go this high
    cn0_slope_db: NonNeg = 12.0  # map: line-of-sight C/N0 rise from horizon to zenith (dB-Hz)
    cn0_drop_db: NonNeg = 5.0  # map: below its facade's unseen top, NLOS if this far under LOS
    top_beam_tol_deg: NonNeg = 0.7  # map: points this close below the top beam count as cut
    map_cell_m: Pos = 0.5  # map ray test: the height map's column (m)
    map_az_bin_deg: Pos = 0.5  # map ray test: the skyline's azimuth bin (deg)
    map_range_m: Pos = 60.0  # map ray test: columns farther from the antenna are ignored (m)
    map_margin_deg: NonNeg = 1.0  # map ray test: +- this about the skyline is `uncertain` (deg)
    map_pos_sigma_m: NonNeg = 0.3  # map ray test: the map's placement sigma (m) -> margin
    nlos_hold_s: NonNeg = 3.0  # map: a satellite blamed on a facade stays uncertain this long (s)
    occlusion_range_m: NonNeg = 8.0  # map: behind a vehicle this close the sky is unknown (0: off)
    map_min_voxels: NonNegInt = 200  # fewer map voxels in range: the map is not used (no_map)
    reject_facade_buses: bool = True  # map detectors: a "bus" with the map's facade above is none
    graph_guard: bool = False  # graph methods keep the geometry guard too (they need not)
    max_pdop: Pos = 10.0  # geometry guard: never drop below 4 + (systems - 1) or above this PDOP
    inflate_factor: Pos = 1000.0  # inflate (and the guard): variance factor of gated observations
    huber_k: Pos = 1.345  # robust, epoch solvers: Huber threshold (normalised residual)
    irls_iterations: PosInt = 3  # robust, epoch solvers: re-weighting passes


class GraphConfig(_Model):
    """The factor-graph engine: kernels, motion and clock models, online modes."""

    robust_kernel: Literal["huber", "cauchy", "dcs", "gm", "tukey", "none"] = "cauchy"
    robust_all: bool = True  # drive graphs: the kernel on every pseudorange, not only gated ones
    accel_psd_m2ps3: Pos = 1.0  # constant-velocity model: white-acceleration PSD
    accel_psd_up_m2ps3: Pos = 0.01  # its vertical (nav up) component: cars climb gently
    clock_rw_m: Pos = 1.0  # receiver clock random walk (m / sqrt(s))
    drift_rw_mps: Pos = 0.1  # clock drift random walk (m/s / sqrt(s))
    isb_rw_m: NonNeg = 0.01  # inter-system clock bias random walk (m / sqrt(s)); 0: unlinked
    clock_jump_m: Pos = 1000.0  # a clock step larger than this (vs the drift) is a jump
    prior_pos_m: Pos = 100.0  # first epoch: position prior sigma about the WLS fix
    prior_vel_mps: Pos = 30.0  # first-epoch velocity prior sigma (m/s)
    prior_clock_s: Pos = 1e-2  # first epoch: receiver clock prior sigma about the WLS clock (s)
    prior_drift: Pos = 1e-5  # first epoch: clock drift prior sigma (s/s)
    static_accel_psd_m2ps3: Pos = 1e-8  # motion PSD between two epochs of a static drive
    stop_accel_psd_m2ps3: Pos = 1e-4  # ... of a stop in a drive (a car at a light; docs/graph.md)
    jump_clock_sigma_s: Pos = 1e-2  # a cut clock link (3000 km): the clock after a jump is free
    lag_s: Pos = 10.0  # fixed-lag smoother window
    max_gap_s: Pos = 120.0  # a longer gap between epochs cuts the motion and clock links
    # iSAM2: a state is relinearised when its update moved it this far, in metres of range:
    # m (position), m/s (velocity), c*s (clocks), c*s/s (drift), 10 m per rad (attitude)
    relinearize_threshold: NonNeg = 0.5
    relinearize_skip: PosInt = 1  # iSAM2: check for relinearisation every this many updates
    online_extra_updates: NonNegInt = 0  # iSAM2: relinearisation passes per epoch after its update
    covariance: bool = True  # batch: marginal covariances per epoch
    batch_rel_tol: Pos = 1e-4  # LM stop: relative cost decrease (1e-10 for um agreement)
    gnc_step: Annotated[float, Field(gt=1)] = 3.0  # fgo-gnc: TLS continuation step (lambdaStep)
    motion: Literal["auto", "static", "dynamic"] = "auto"  # static: the WLS fixes stay put
    static_spread_m: Pos = 30.0  # auto: 68 % of WLS fixes within this of their median (m)
    zero_velocity_mps: Pos = 0.01  # static: zero-velocity factor sigma
    doppler: bool = True  # GTSAM DopplerFactors when the observations carry Doppler
    doppler_sigma_mps: Pos = 0.2  # range-rate sigma (m/s)
    heading_factor: bool = True  # use the INS yaw (when a drive gives one): attitude prior
    attitude_sigma_deg: tuple[Pos, Pos, Pos] = (2.0, 2.0, 0.5)  # roll, pitch, yaw prior
    nonholonomic: bool = True  # with a yaw: the lateral velocity is ~0
    heading_lateral_mps: Pos = 0.3  # its sigma: lateral velocity in the yaw's frame (m/s)
    lidar_odometry: bool = False  # LiDAR drives: KISS-ICP relative-pose factors (odometry.*)
    tdcp: bool = False  # carrier-phase displacement factors between epochs (tdcp.*)
    stationary_detection: bool = True  # dynamic drives: zero velocity where the car stands
    stationary_speed_mps: NonNeg = 0.2  # Doppler speed below this (a stop ends above 2x) ...
    stationary_min_s: NonNeg = 3.0  # ... for at least this long is a stop
    stop_pr_corr_s: NonNeg = 30.0  # stops: pseudorange error correlation time (0: white; graph.md)


class ExtrinsicsConfig(_Model):
    """Sensor mounting in the body frame (REP-103: x forward, y left, z up; m, deg)."""

    lidar_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # LiDAR origin in the body frame
    lidar_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # LiDAR to body roll, pitch, yaw
    antenna_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # GNSS antenna in the body frame


EXPORTS: tuple[Literal["kml", "geojson", "tum"], ...] = ("kml", "geojson", "tum")


class OutputConfig(_Model):
    """What `fgnss solve` writes besides <method>.csv / .pos, satellites.csv, metrics.json."""

    methods: list[str] = Field(
        default_factory=lambda: ["ls", "ls-ef", "wls-ef"], min_length=1
    )  # when --methods is not given
    truth_max_gap_s: Pos = 1.5
    report: bool = True  # report.md, report.html and plots/
    exports: list[Literal["kml", "geojson", "tum"]] = Field(default_factory=lambda: list(EXPORTS))
    tum_time: Literal["gpst", "unix"] = "gpst"  # TUM timestamps: GPST since 1980 or Unix UTC


class TdcpConfig(_Model):
    """Time-differenced carrier phase: displacements, slip tests, graph factor (`graph.tdcp`)."""

    sigma_m: Pos = 0.01  # carrier-phase sigma at zenith per epoch (m; / sin(el))
    cn0_ref_dbhz: NonNeg = 45.0  # below this C/N0 the sigma grows by the amplitude ratio
    max_dt_s: Pos = 5.0  # epochs farther apart than this are not differenced (s)
    doppler_slip_m: Pos = 3.0  # a phase change this far from the Doppler's is a slip (m)
    residual_k: Pos = 4.0  # normalised residual above which a difference is left out
    max_variance_factor: Pos = 25.0  # a pair with a larger a-posteriori variance factor: none
    clock_change: Literal["common", "per_system"] = "common"  # receiver clock's, over a pair
    min_redundancy: PosInt = 2  # satellites beyond the unknowns (3 + clock changes) a pair needs
    doppler_gate_m: Pos = 1.5  # a displacement this far from the Doppler's (same satellites): none
    partial: bool = True  # too few satellites for the tested pair: the directions they constrain


class Config(_Model):
    gnss: GnssConfig = Field(default_factory=GnssConfig)
    lidar: LidarConfig = Field(default_factory=LidarConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    tdcp: TdcpConfig = Field(default_factory=TdcpConfig)
    map: MapConfig = Field(default_factory=MapConfig)
    solver: SolverConfig = Field(default_factory=SolverConfig)
    gating: GatingConfig = Field(default_factory=GatingConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    extrinsics: ExtrinsicsConfig = Field(default_factory=ExtrinsicsConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)


def preset_path(name: str) -> Path:
    """Path of a packaged preset (`default`, `paper`, ...)."""
    return Path(str(resources.files("fgnss") / "configs" / f"{name}.yaml"))


def preset_names() -> list[str]:
    return sorted(
        Path(str(f)).stem for f in (resources.files("fgnss") / "configs").iterdir()
        if str(f).endswith(".yaml")
    )  # fmt: skip


def resolve_config_path(path: str | Path) -> Path:
    """`--config`: a preset name first (`rtklib`, even beside a folder of that name), else a
    YAML file; anything else is an error that lists the presets."""
    name = str(path)
    if "/" not in name and not name.endswith((".yaml", ".yml")) and preset_path(name).exists():
        return preset_path(name)
    p = Path(path)
    presets = ", ".join(preset_names())
    if p.is_dir():
        raise ConfigError(f"--config {name}: a folder, not a YAML file; presets: {presets}")
    if not p.exists():
        raise ConfigError(f"--config {name}: no such file or preset; presets: {presets}")
    return p


def _valid_keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    out = []
    for name, f in model.model_fields.items():
        key = f"{prefix}{name}"
        out.append(key)
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _valid_keys(ann, key + ".")
    return out


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


RENAMED_KEYS = {  # old key -> its replacement (a clear error, not "unknown key")
    "graph.lever_arm_m": "extrinsics.antenna_xyz_m",
}


def _check_keys(
    data: dict[str, Any], model: type[BaseModel], source: str, prefix: str = ""
) -> None:
    valid = _valid_keys(Config)
    for k, v in data.items():
        key = f"{prefix}{k}"
        if key in RENAMED_KEYS:
            raise ConfigError(f"{source}: config key '{key}' is now '{RENAMED_KEYS[key]}'")
        if k not in model.model_fields:
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError(f"{source}: unknown config key '{key}'{hint}")
        ann = model.model_fields[k].annotation
        if isinstance(v, dict) and isinstance(ann, type) and issubclass(ann, BaseModel):
            _check_keys(v, ann, source, key + ".")


MAX_YAML_NODES = 100_000  # a config expands to far fewer; an alias bomb to billions
MAX_MESSAGE_CHARS = 160  # values quoted in error messages are cut to this


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= MAX_MESSAGE_CHARS else r[: MAX_MESSAGE_CHARS - 3] + "..."


_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's: 10x faster
_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def safe_yaml(text: str, source: str) -> Any:
    """yaml.safe_load with the expanded size bounded: aliases are counted as often as they
    are used, so a 1 KB 'billion laughs' document is refused before it is built."""
    loader = _LOADER(text)  # parsed once: the node graph is measured, then constructed
    try:
        node = loader.get_single_node()
    except yaml.YAMLError as err:
        raise ConfigError(f"{source}: not valid YAML: {_short(str(err))}") from err
    if node is None:
        return None
    sizes: dict[int, int] = {}

    def size(n: yaml.Node) -> int:
        if id(n) in sizes:
            return sizes[id(n)]
        sizes[id(n)] = 1  # cycles count once
        total = 1
        if isinstance(n, yaml.SequenceNode):
            total += sum(size(c) for c in n.value)
        elif isinstance(n, yaml.MappingNode):
            total += sum(size(a) + size(b) for a, b in n.value)
        total = min(total, MAX_YAML_NODES + 1)
        sizes[id(n)] = total
        return total

    if size(node) > MAX_YAML_NODES:
        raise ConfigError(
            f"{source}: the YAML expands to more than {MAX_YAML_NODES} nodes (aliases); refused"
        )
    try:
        return loader.construct_document(node)
    except (yaml.YAMLError, ValueError) as err:  # ValueError: e.g. a 5000-digit integer
        raise ConfigError(f"{source}: not valid YAML: {_short(str(err))}") from err


def _load_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config: {err.strerror}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a text (UTF-8) file, byte {err.start}") from err
    data = safe_yaml(text, str(path)) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must be a mapping of sections")
    return data


def _apply_set(data: dict[str, Any], assignment: str) -> dict[str, Any]:
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected key=value")
    key, raw = assignment.split("=", 1)
    key = key.strip()
    value = safe_yaml(raw, f"--set {key}")
    parts = key.split(".")
    nested: Any = value
    for p in reversed(parts):
        nested = {p: nested}
    # keys inside a dict-valued field (gnss.codes.G) are accepted below it
    _check_keys(_strip_dict_fields(nested), Config, f"--set {key}")
    return _deep_merge(data, nested)


def _strip_dict_fields(data: dict[str, Any], model: type[BaseModel] = Config) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        f = model.model_fields.get(k)
        ann = None if f is None else f.annotation
        if isinstance(v, dict) and isinstance(ann, type) and issubclass(ann, BaseModel):
            out[k] = _strip_dict_fields(v, ann)
        elif isinstance(v, dict) and f is not None:
            out[k] = None
        else:
            out[k] = v
    return out


def load_config(path: str | Path | None = None, sets: list[str] | None = None) -> Config:
    """Resolve the configuration from the default preset, a user file and overrides."""
    data = _deep_merge(Config().model_dump(), _load_yaml(preset_path("default")))
    if path is not None:
        p = resolve_config_path(path)
        user = _load_yaml(p)
        _check_keys(_strip_dict_fields(user), Config, str(p))
        data = _deep_merge(data, user)
    for s in sets or []:
        data = _apply_set(data, s)
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        raise ConfigError(
            f"config key '{loc}': {first['msg']} (got {_short(first.get('input'))})"
        ) from err


def dump_config(cfg: Config) -> str:
    """The resolved configuration as YAML (written beside the results)."""
    return yaml.dump(cfg.model_dump(mode="json"), Dumper=_DUMPER, sort_keys=False)
