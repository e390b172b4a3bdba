"""The LiDAR stages' configuration: detection (`lidar`), odometry (`odometry`) and the local
map (`map`); part of `fgnss.config.Config`."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from fgnss.config_types import Deg90, NonNeg, NonNegInt, Pos, PosInt, Unit, _Model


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
    # a direction the scan's surfaces do not constrain (flat walls along a street): the
    # registration's motion along it is replaced by the seed's, its factor sigma is loose
    min_plane_information: NonNeg = 0.002  # point-to-plane information per point below (0: off)
    unconstrained_sigma_m: Pos = 10.0  # factor sigma along such a direction (m)
    kernel: Literal["huber", "cauchy", "none"] = "huber"  # on the relative-pose factors ...
    kernel_k: Pos = 3.0  # ... at this norm of the 6-D whitened error (chi2(6) 90 %: 3.3)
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
