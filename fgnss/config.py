"""Configuration: pydantic models per stage, YAML presets, `--set key=value` overrides.

Resolution order: the packaged `default.yaml`, then a user YAML (`--config`), then each
`--set` (value parsed as YAML). Unknown keys are errors that name the closest valid key."""

from __future__ import annotations

import difflib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fgnss.errors import ConfigError

SystemLetter = Literal["G", "R", "E", "C", "J"]
SYSTEMS: tuple[SystemLetter, ...] = ("G", "C")  # gnss.systems by default
SATELLITE_PATTERN = r"^[GRECJ](0[1-9]|[1-9][0-9])$"  # G05, C06, R24: RINEX letter + 2 digits
# value ranges of the numeric keys (a value outside is an error naming the key)
Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Deg90 = Annotated[float, Field(ge=0, le=90)]
Unit = Annotated[float, Field(ge=0, le=1)]
Prob = Annotated[float, Field(gt=0, lt=1)]
PosInt = Annotated[int, Field(ge=1)]
NonNegInt = Annotated[int, Field(ge=0)]

DEFAULT_CODES: dict[str, list[str]] = {
    # priority per system; RINEX 2 names (C1, P1, ...) included for RINEX 2 files
    "G": ["C1C", "C1", "C1W", "P1", "C1X", "C1P"],
    "J": ["C1C", "C1", "C1X", "C1Z"],
    "E": ["C1C", "C1X", "C1B", "C1", "C7Q", "C7X", "C5Q", "C5X"],
    "C": ["C2I", "C1I", "C2X", "C2Q", "C2", "C7I", "C6I"],
    "R": ["C1C", "C1", "C1P", "P1"],
}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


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


class VehicleClass(_Model):
    """A tall-vehicle class: footprint ranges (m) and its true height (m) for height extension."""

    length_m: tuple[float, float]
    width_m: tuple[float, float]
    height_m: Pos
    min_observed_height_m: NonNeg = 2.0


def _default_classes() -> dict[str, VehicleClass]:
    return {
        "double_decker": VehicleClass(
            length_m=(9.5, 13.5), width_m=(2.2, 2.9), height_m=4.5, min_observed_height_m=3.9
        ),
        "single_deck_bus": VehicleClass(
            length_m=(9.5, 13.5), width_m=(2.2, 2.9), height_m=3.2, min_observed_height_m=2.8
        ),
        "truck": VehicleClass(
            length_m=(6.0, 9.5), width_m=(2.2, 2.8), height_m=3.8, min_observed_height_m=3.0
        ),
        "tram": VehicleClass(
            length_m=(11.0, 13.0), width_m=(2.0, 2.4), height_m=4.3, min_observed_height_m=3.5
        ),
    }


class LidarConfig(_Model):
    """Detection of tall vehicles (Wen et al. 2019 Alg. 1-2, with the thresholds configurable)."""

    min_range_m: NonNeg = 1.5  # points closer to the LiDAR are dropped (m)
    max_range_m: Pos = 40.0  # a bus farther away hides less than 4 deg of sky
    ego_box_m: tuple[float, float, float, float] = (
        -3.0,
        3.0,
        -1.2,
        1.2,
    )  # ego-vehicle box x0, x1, y0, y1 (LiDAR frame, m): its points are dropped
    ground_cell_m: Pos = 1.0  # grid cell of the ground height estimate (m)
    ground_height_m: NonNeg = 0.3  # points below ground + this are ground (kerbs are lower)
    max_height_m: Pos = 6.0  # above ground: higher points (trees, facades) are dropped
    cluster_cell_m: Pos = 0.35  # Euclidean clustering tolerance (grid connectivity)
    min_points: PosInt = 30  # smallest cluster considered a vehicle
    min_spread_m: NonNeg = 0.8  # point spread along the long axis (eq. 2-3)
    max_observed_height_m: Pos = 4.8  # taller objects are buildings
    classes: dict[str, VehicleClass] = Field(
        default_factory=_default_classes
    )  # size classes of tall vehicles
    # long vehicles whose top is above the LiDAR's field of view are assumed to be this class
    default_tall_class: str = "double_decker"  # class of long vehicles topping the field of view
    voxel_m: NonNeg = 0.0  # 0 = no downsampling
    track_gate_m: Pos = 3.0  # tracking: association distance between scans (m)
    track_max_missed: NonNegInt = 2  # tracking: scans a track survives undetected
    max_points: PosInt = 2_000_000  # larger scans are thinned to this many points
    units: Literal["m", "mm", "auto"] = "auto"  # point units (auto: mm if the median range > 500)
    top_beam_deg: Deg90 = 10.67  # the scanner's highest beam above its horizon (HDL-32E: 10.67)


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


class OdometryConfig(_Model):
    """LiDAR odometry (KISS-ICP registration against a local voxel map) and its graph factor."""

    voxel_m: Pos = 1.0  # map voxel (m); scans are downsampled at 0.5x and 1.5x of it
    min_range_m: NonNeg = 2.0  # points closer to the LiDAR are dropped (m)
    max_range_m: Pos = 80.0  # and farther ones; the local map keeps points within this (m)
    max_points_per_voxel: PosInt = 20  # the local map keeps at most this many points per voxel
    initial_threshold_m: Pos = 2.0  # KISS-ICP's first correspondence threshold (m)
    max_iterations: PosInt = 100  # ICP iterations per scan
    ground_split: bool = True  # along-road motion registered without the road's points
    roll_pitch: Literal["ins", "registration"] = "ins"  # where a scan's tilt change comes from
    min_points: PosInt = 200  # a scan with fewer points (after filtering) is not registered
    movable_size_m: NonNeg = 15.0  # objects this small (footprint) ...
    movable_top_m: NonNeg = 4.8  # ... and lower than this above the ground are left out (0: keep)
    min_fitness: Unit = 0.5  # share of a scan's points next to the map after alignment
    restart_after_poor: PosInt = 3  # this many poor fits in a row: a new map from the next scan
    max_deviation_m: NonNeg = 0.75  # a registration this far from the predicted motion ...
    max_deviation_frac: NonNeg = 0.1  # ... plus this share of the predicted distance ...
    max_deviation_deg: NonNeg = 3.0  # ... or turned this much more is rejected
    max_doppler_gap_m: NonNeg = 0.3  # an epoch's odometry this far from the Doppler motion ...
    max_doppler_gap_frac: NonNeg = 0.05  # ... plus this share of it gets no factor
    sigma_m: Pos = 0.05  # relative-pose factor: translation sigma per epoch (m) ...
    sigma_frac: NonNeg = 0.01  # ... plus, along the motion, this share of the distance
    sigma_deg: Pos = 0.1  # rotation sigma per epoch (deg)
    max_chain_s: Pos = 2.0  # epochs farther apart than this get no odometry factor (s)


class MapConfig(_Model):
    """The local map of the static scene (LiDAR drives): scans without movable objects placed
    with a method's fixes and the INS attitude, voxelised, within a radius and an age."""

    enabled: bool = False  # build it (a second pass over the scans after solving)
    method: str = ""  # whose fixes place the scans ("": the first graph method run, else the first)
    voxel_m: Pos = 0.2  # voxel edge (m); one centroid per voxel
    radius_m: Pos = 60.0  # voxels farther from the vehicle (horizontally) are dropped (m)
    max_age_s: Pos = 120.0  # voxels not seen for this long are dropped (s)
    max_voxels: PosInt = 2_000_000  # and beyond this many, the least recently seen
    export_every_s: NonNeg = 0.0  # map_<tow>.ply this often (0: once, at the last epoch)
    movable_size_m: NonNeg = 1000.0  # objects this long (footprint, m) ...
    movable_top_m: NonNeg = 4.8  # ... and lower than this above the ground are cut (m)
    vehicle_margin_m: NonNeg = 0.5  # the tracked vehicles' boxes, grown by this, are cut (m)
    ground: bool = False  # the road too (errors between fixes blur it upwards; the gate's: kept)
    carve_margin_m: NonNeg = 1.0  # voxels this far in front of a beam's return are free (0: off)
    carve_az_deg: Pos = 0.5  # free-space carving: range-image cell, azimuth ...
    carve_el_deg: Pos = 1.0  # ... and elevation (deg)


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
