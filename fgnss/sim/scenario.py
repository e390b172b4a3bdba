"""Scenario description of the urban simulator (pydantic; YAML files or the built-in presets).

Frames: the world is a local ENU frame at `origin_llh`; the street runs along world +x
rotated by `street.azimuth_deg` (clockwise from north, like a heading). Body frame per
REP-103 (x forward, y left, z up); extrinsics give the LiDAR and the antenna in the body.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fgnss.errors import ConfigError


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StreetConfig(_M):
    length_m: float = 800.0
    width_m: float = 26.0  # facade to facade
    sidewalk_m: float = 4.0  # on each side, kerb height below
    kerb_height_m: float = 0.15
    building_height_m: tuple[float, float] = (30.0, 80.0)
    # heights on the -y side (the ego's side) if different, e.g. a waterfront road
    near_side_height_m: tuple[float, float] | None = None
    building_length_m: tuple[float, float] = (20.0, 45.0)
    gap_m: tuple[float, float] = (0.0, 12.0)
    gap_probability: float = 0.25
    azimuth_deg: float = 30.0  # street direction, clockwise from north
    slope_pct: float = 0.0  # road grade along the street (%)
    # facade relief: pilasters standing out of every facade, full height, spaced and sized
    # at random (a flat facade sampled by a beam pattern fixed to the sensor gives ICP no
    # hold along the street: 10 Hz odometry locked to the sampling lattice); depth 0: flat
    relief_spacing_m: tuple[float, float] = (2.0, 5.0)
    relief_width_m: tuple[float, float] = (0.3, 0.8)
    relief_depth_m: float = 0.3
    # the road surface's unevenness (RMS, m): world-fixed waves of 2-20 m seen by the LiDAR
    # (realism only: the rings a flat road repeats in every scan are the odometry's to handle,
    # `odometry.ground_split`; 5 cm of it did not stop them pulling ICP towards zero motion)
    ground_roughness_m: float = 0.015


class BusConfig(_M):
    """Double-decker buses: `stop` buses park at bus stops beside the kerb lane;
    `moving` buses drive in the lanes next to the ego lane in both directions."""

    length_m: tuple[float, float] = (11.0, 12.5)
    width_m: float = 2.55
    height_m: tuple[float, float] = (4.4, 4.6)
    stops_x_m: list[float] = Field(default_factory=lambda: [150.0, 450.0])
    parked_per_stop: int = 1
    moving_count: int = 12
    speed_mps: tuple[float, float] = (4.0, 10.0)
    window_loss: float = 0.85  # probability that a LiDAR ray hitting a window is lost
    lanes_same_y_m: list[float] = Field(default_factory=lambda: [-5.25])  # same direction as ego
    lanes_opposite_y_m: list[float] = Field(default_factory=lambda: [1.75, 5.25])


class TrafficConfig(_M):
    cars: int = 30
    poles_per_100m: float = 3.0


class EgoConfig(_M):
    mode: Literal["static", "drive"] = "drive"
    start_x_m: float = 50.0
    lane_y_m: float = -1.75  # lateral position in the street frame (+y = left of +x)
    cruise_mps: float = 10.0
    accel_mps2: float = 1.2
    stops_x_m: list[float] = Field(default_factory=lambda: [300.0, 600.0])
    stop_s: float = 15.0


class Extrinsics(_M):
    lidar_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.9)
    lidar_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    antenna_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.9)


class LidarConfig(_M):
    rate_hz: float = 10.0
    max_range_m: float = 90.0
    min_range_m: float = 1.0
    range_noise_m: float = 0.02
    azimuth_step_deg: float = 0.2


class GnssSimConfig(_M):
    start_gpst: str = "2019-04-28T12:44:34"
    rate_hz: float = 1.0
    systems: list[Literal["G", "C"]] = Field(
        default_factory=lambda: list[Literal["G", "C"]](["G", "C"])
    )
    nlos: bool = True  # false: no blockage at all (every satellite above the mask is LOS)
    min_elevation_deg: float = 5.0
    clock_bias_s: float = 1.0e-4
    clock_drift_sps: float = 2.0e-8
    clock_rw_sps: float = 1.0e-9  # drift random walk per sqrt(s)
    iono_error: float = 0.15  # true ionosphere = Klobuchar * (1 + iono_error + N(0, 0.05))
    tropo_error: float = 0.03
    noise_m_at_45dbhz: float = 0.3
    multipath_m: float = 0.4
    nlos_cn0_loss_dbhz: tuple[float, float] = (6.0, 12.0)
    # carrier phase: white noise, multipath (the code's multipath process scaled), cycle slips
    phase_noise_cyc: float = 0.01
    phase_multipath_m: float = 0.005
    slip_prob: float = 0.0  # per tracked satellite and epoch
    slip_max_cycles: int = 20  # a slip is 1..this many cycles, either sign
    slip_flagged_frac: float = 0.5  # the share of slips the receiver flags (LLI bit 0)


class FaultConfig(_M):
    missed_detection_prob: float = 0.0  # per bus and scan: its points removed
    phantom_prob: float = 0.0  # per scan: a phantom object's points added
    yaw_bias_deg: float = 0.0
    yaw_noise_deg: float = 0.0
    lidar_time_offset_s: float = 0.0  # added to every bag stamp
    drop_scan_prob: float = 0.0
    drop_epoch_prob: float = 0.0


class Scenario(_M):
    name: str = "custom"
    duration_s: float = 300.0
    origin_llh: tuple[float, float, float] = (22.2988, 114.1722, 5.0)
    street: StreetConfig = Field(default_factory=StreetConfig)
    buses: BusConfig = Field(default_factory=BusConfig)
    traffic: TrafficConfig = Field(default_factory=TrafficConfig)
    ego: EgoConfig = Field(default_factory=EgoConfig)
    extrinsics: Extrinsics = Field(default_factory=Extrinsics)
    lidar: LidarConfig = Field(default_factory=LidarConfig)
    gnss: GnssSimConfig = Field(default_factory=GnssSimConfig)
    faults: FaultConfig = Field(default_factory=FaultConfig)


PRESETS: dict[str, dict[str, Any]] = {
    # the paper's static experiment: the antenna on a wide pavement at a bus stop, a parked
    # double-decker always beside it (0.6 m away), buses passing in both directions
    "static_busstop": {
        "name": "static_busstop",
        "street": {
            "width_m": 60.0,
            "sidewalk_m": 16.0,
            "building_height_m": [20.0, 45.0],
            "near_side_height_m": [15.0, 30.0],
            "gap_probability": 0.3,
        },
        "ego": {"mode": "static", "start_x_m": 150.0, "lane_y_m": -14.8},
        "buses": {
            "stops_x_m": [150.0],
            "parked_per_stop": 1,
            "moving_count": 16,
            "speed_mps": [3.0, 8.0],
        },
    },
    # a Hong Kong waterfront avenue: towers on the far side, low-rise on the ego's side,
    # double-deckers in the lanes on both sides of the ego, at stops and oncoming;
    # cruise with traffic-light stops
    "dynamic_drive": {
        "name": "dynamic_drive",
        "street": {
            "length_m": 2000.0,
            "width_m": 50.0,
            "sidewalk_m": 6.0,
            "building_height_m": [30.0, 60.0],
            "near_side_height_m": [6.0, 12.0],
            "gap_probability": 0.3,
        },
        "ego": {
            "mode": "drive",
            "start_x_m": 60.0,
            "lane_y_m": -5.25,
            "cruise_mps": 6.0,
            "stops_x_m": [500.0, 1100.0],
            "stop_s": 20.0,
        },
        "buses": {
            "stops_x_m": [250.0, 700.0, 1000.0, 1400.0],
            "parked_per_stop": 2,
            "moving_count": 300,
            "speed_mps": [5.5, 6.5],
            "lanes_same_y_m": [-1.75, -8.75],
            "lanes_opposite_y_m": [1.75, 5.25, 8.75],
        },
    },
    # a narrow street canyon: 22 m facade to facade, 2 m pavements (facades at the kerb),
    # towers of 20-60 m on both sides, two lanes each way, buses at stops and in the lanes
    "narrow_canyon": {
        "name": "narrow_canyon",
        "street": {
            "length_m": 1500.0,
            "width_m": 22.0,
            "sidewalk_m": 2.0,
            "building_height_m": [20.0, 60.0],
            "building_length_m": [15.0, 40.0],
            "gap_m": [0.0, 8.0],
            "gap_probability": 0.15,
            "azimuth_deg": 60.0,
        },
        "ego": {
            "mode": "drive",
            "start_x_m": 60.0,
            "lane_y_m": -1.75,
            "cruise_mps": 7.0,
            "stops_x_m": [450.0, 900.0],
            "stop_s": 20.0,
        },
        "buses": {
            "stops_x_m": [250.0, 650.0, 1100.0],
            "parked_per_stop": 1,
            "moving_count": 60,
            "speed_mps": [5.0, 7.0],
            "lanes_same_y_m": [-5.25],
            "lanes_opposite_y_m": [1.75, 5.25],
        },
        "traffic": {"cars": 30, "poles_per_100m": 2.0},
    },
    # LiDAR odometry's degenerate case: a straight corridor of continuous flat facades without
    # relief or gaps, no poles, no parked cars: ICP sees planes parallel to the motion and
    # nothing along it (the along-street translation is unobserved); buses optional
    # (`buses.moving_count`, `buses.parked_per_stop`), 1 or 10 Hz (`lidar.rate_hz`)
    "flat_corridor": {
        "name": "flat_corridor",
        "street": {
            "length_m": 1500.0,
            "width_m": 30.0,
            "sidewalk_m": 4.0,
            "building_height_m": [10.0, 25.0],
            "gap_probability": 0.0,
            "relief_depth_m": 0.0,
            "azimuth_deg": 15.0,
        },
        "ego": {
            "mode": "drive",
            "start_x_m": 60.0,
            "lane_y_m": -1.75,
            "cruise_mps": 8.0,
            "stops_x_m": [700.0],
            "stop_s": 15.0,
        },
        "buses": {
            "stops_x_m": [400.0, 900.0],
            "parked_per_stop": 1,
            "moving_count": 40,
            "speed_mps": [5.0, 9.0],
        },
        "traffic": {"cars": 0, "poles_per_100m": 0.0},
    },
}


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = (
            _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        )
    return out


def _validate(data: dict[str, Any], source: str) -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        e = err.errors()[0]
        loc = ".".join(str(x) for x in e["loc"])
        if e["type"] == "extra_forbidden":
            raise ConfigError(f"{source}: unknown scenario key '{loc}'") from err
        raise ConfigError(
            f"{source}: scenario key '{loc}': {e['msg']} (got {e.get('input')!r})"
        ) from err


def load_scenario(name_or_path: str | Path, duration_s: float | None = None) -> Scenario:
    """A preset name (`static_busstop`, `dynamic_drive`, `narrow_canyon`, `flat_corridor`) or
    a YAML file
    (merged onto defaults, or onto a preset named by its `preset:` key)."""
    key = str(name_or_path)
    if key in PRESETS:
        sc = _validate(PRESETS[key], f"preset {key}")
    else:
        p = Path(name_or_path)
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except OSError as err:
            raise ConfigError(
                f"{p}: cannot read scenario ({err.strerror}); presets: {', '.join(PRESETS)}"
            ) from err
        except yaml.YAMLError as err:
            raise ConfigError(f"{p}: not valid YAML: {err}") from err
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: a scenario file must be a mapping")
        base = data.pop("preset", None)
        if base is not None:
            if base not in PRESETS:
                raise ConfigError(f"{p}: unknown preset {base!r}; presets: {', '.join(PRESETS)}")
            data = _deep_merge(PRESETS[base], data)
        sc = _validate(data, str(p))
    if duration_s is not None:
        sc = sc.model_copy(update={"duration_s": float(duration_s)})
    return sc
