"""LiDAR odometry (no I/O): each scan registered against a local voxel map with KISS-ICP
(point-to-point ICP with an adaptive threshold, Vizzo et al. 2023), seeded with a predicted
motion, judged by a quality test; the scan poses chained and read at the GNSS epochs.

Seeds come from the caller (the GNSS Doppler velocity and the INS attitude change, so that
1 Hz scans 10 m apart still register); without one the last relative motion is repeated, as
KISS-ICP does. Scans with a per-point time field are deskewed with the seed. A registration
is rejected, and the map not updated from it, when fewer than `odometry.min_fitness` of its
points lie next to the map after alignment (`poor_fit`: the seed stands in for it) or when it
lands farther from the seed than `odometry.max_deviation_*` (`far_from_prediction`: the chain
follows the map, the epochs around it get no odometry).

Frames: `lidar_T_*` are LiDAR-frame poses, `body_T_lidar` the extrinsics; relative poses are
`inv(T_prev) @ T_cur` (4x4, the current frame seen from the previous one).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from fgnss.config import LidarConfig, OdometryConfig
from fgnss.gnss.frames import rot_rpy
from fgnss.lidar.detect import ground_heights, in_ego_box, movable_mask

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

OK, FIRST, FEW_POINTS, POOR_FIT, FAR = (
    "ok",
    "first_scan",
    "few_points",
    "poor_fit",
    "far_from_prediction",
)
ROAD_ITERATIONS = 3
TIME_FIELDS = ("time", "t", "timestamp", "offset_time")  # per-point times (Velodyne, Ouster)


def pose_matrix(rot: FloatArray, t: FloatArray) -> FloatArray:
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = t
    return out


def body_T_lidar(
    xyz_m: tuple[float, float, float], rpy_deg: tuple[float, float, float]
) -> FloatArray:
    """The LiDAR's pose in the body frame from `extrinsics.lidar_xyz_m` / `lidar_rpy_deg`."""
    return pose_matrix(rot_rpy(*np.radians(rpy_deg)), np.asarray(xyz_m, dtype=np.float64))


def rotation_angle_deg(rot: FloatArray) -> float:
    """The angle (deg) of a rotation matrix."""
    c = (np.trace(rot[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rpy_of(rot: FloatArray) -> FloatArray:
    """Roll, pitch, yaw (rad, ZYX) of a rotation matrix."""
    r = rot[:3, :3]
    return np.array(
        [
            np.arctan2(r[2, 1], r[2, 2]),
            -np.arcsin(np.clip(r[2, 0], -1.0, 1.0)),
            np.arctan2(r[1, 0], r[0, 0]),
        ]
    )


@dataclass
class ScanResult:
    """One scan's registration: its pose in the odometry frame (the first scan's LiDAR
    frame), the relative motion from the last scan, and how good it was."""

    t_ns: int
    pose: FloatArray  # 4x4 odom <- lidar
    rel: FloatArray  # 4x4 last scan <- this scan
    status: str
    fitness: float  # share of the scan's points next to the map after alignment (NaN: none)
    n_points: int
    seconds: float
    # the registration's point-to-plane information per point (3x3, LiDAR frame of this scan:
    # the mean of n n^T over the registered points' surface normals, `plane_information`);
    # an eigenvalue near 0 is a direction the scan's surfaces do not constrain; None: none
    info: FloatArray | None = None


PLANE_NEIGHBOURS = 10  # points per normal (`plane_information`)
PLANE_RADIUS_M = 1.5  # a normal's neighbours lie within this of the point
PLANARITY_MIN = 0.6  # (l2 - l3) / l1 of the neighbourhood's covariance: a surface, not a blob
PLANE_SAMPLE = 1500  # at most this many points (evenly strided) estimate the mean


def plane_information(points: FloatArray, cloud: FloatArray) -> FloatArray | None:
    """The translation information of point-to-plane alignment per point: the mean of
    n n^T (3x3) over the `points` whose `PLANE_NEIGHBOURS` nearest in `cloud` (both (N, 3),
    one frame) lie within PLANE_RADIUS_M on a plane (planarity >= PLANARITY_MIN), n its
    unit normal; its trace is 1, its eigenvalues say how much of the scan's surface faces
    each direction (a corridor of flat walls: ~0 along the street). None with fewer than
    PLANE_NEIGHBOURS planar points. A mean: PLANE_SAMPLE of the points estimate it."""
    from scipy.spatial import cKDTree

    if len(points) < PLANE_NEIGHBOURS or len(cloud) < PLANE_NEIGHBOURS:
        return None
    points = points[:: max(1, -(-len(points) // PLANE_SAMPLE))]
    dist, idx = cKDTree(cloud).query(points, k=PLANE_NEIGHBOURS)
    near = cloud[idx]  # (N, k, 3)
    centred = near - near.mean(axis=1, keepdims=True)
    evals, evecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))  # ascending
    l1 = np.maximum(evals[:, 2], 1e-12)
    planar = (dist[:, -1] <= PLANE_RADIUS_M) & ((evals[:, 1] - evals[:, 0]) / l1 >= PLANARITY_MIN)
    if planar.sum() < PLANE_NEIGHBOURS:
        return None
    n = evecs[planar, :, 0]
    return np.asarray(np.einsum("ni,nj->ij", n, n) / len(n))


def unconstrained_directions(info: FloatArray, min_information: float) -> FloatArray:
    """The unit directions (k, 3) along which the information `info` (`plane_information`,
    one frame) is below `min_information`."""
    evals, evecs = np.linalg.eigh(info)
    return np.asarray(evecs[:, evals < min_information].T)


def follow_seed_where_unconstrained(
    rel: FloatArray, seed: FloatArray, info: FloatArray, min_information: float
) -> FloatArray:
    """The registered motion `rel` (4x4, last <- this) with its translation along the
    directions its scan does not constrain (`info` in this scan's frame) taken from the
    `seed`: ICP's reading there is the sampling pattern's, not the motion (a flat corridor at
    10 Hz: 3.2 % short of the distance)."""
    free = unconstrained_directions(rel[:3, :3] @ info @ rel[:3, :3].T, min_information)
    if not len(free):
        return rel
    out = rel.copy()
    gap = rel[:3, 3] - seed[:3, 3]
    out[:3, 3] = rel[:3, 3] - free.T @ (free @ gap)
    return out


def cloud_xyz(points: npt.NDArray[Any]) -> FloatArray:
    """A point cloud's x, y, z (N, 3, m), NaN rows included."""
    return np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)


class ScanPoints(NamedTuple):
    """The points odometry registers, in the LiDAR frame."""

    xyz: FloatArray  # (N, 3) m
    times: FloatArray | None  # (N,) within the scan, normalised to [0, 1]; None: no time field
    ground: BoolArray  # (N,) on the road: within lidar.ground_height_m of the local ground


def scan_xyz(points: npt.NDArray[Any], odo: OdometryConfig, lidar: LidarConfig) -> ScanPoints:
    """The points odometry registers: finite, outside the ego-vehicle box, without the
    movable objects (`movable_mask`: moving buses bias ICP towards their own motion), their
    times within the scan when the cloud has a time field, and which are ground."""
    names = points.dtype.names or ()
    xyz = cloud_xyz(points)
    keep = np.all(np.isfinite(xyz), axis=1)
    keep &= ~in_ego_box(xyz, lidar.ego_box_m)
    idx = np.flatnonzero(keep)
    hag = xyz[idx, 2] - ground_heights(xyz[idx], lidar) if idx.size else np.zeros(0)
    if odo.movable_top_m > 0 and idx.size:
        moving = movable_mask(xyz[idx], lidar, odo.movable_size_m, odo.movable_top_m, hag)
        keep[idx[moving]] = False
        hag = hag[~moving]
    t = None
    field = next((f for f in TIME_FIELDS if f in names), None)
    if field is not None:
        tt = np.asarray(points[field], dtype=np.float64)[keep]
        span = float(np.nanmax(tt) - np.nanmin(tt)) if tt.size else 0.0
        if span > 0 and np.all(np.isfinite(tt)):
            t = (tt - tt.min()) / span
    return ScanPoints(xyz[keep], t, hag < lidar.ground_height_m)


class ScanOdometry:
    """KISS-ICP's components (its C++ registration, voxel map, adaptive threshold and
    deskewing) driven scan by scan with our seeds and quality test."""

    def __init__(self, cfg: OdometryConfig, body_t_lidar: FloatArray | None = None) -> None:
        from kiss_icp.pybind import kiss_icp_pybind as kp

        self.kp = kp
        self.cfg = cfg
        self.btl = np.eye(4) if body_t_lidar is None else np.asarray(body_t_lidar)
        self.btl_inv = np.linalg.inv(self.btl)
        self.map = self._new_map()
        self.reg = kp._Registration(
            max_num_iterations=cfg.max_iterations, convergence_criterion=1e-4, max_num_threads=1
        )
        # the road pass starts where the first ended and is flat along the road: a few
        # iterations settle its height (ICP would slide along it to max_iterations)
        self.reg_road = kp._Registration(
            max_num_iterations=ROAD_ITERATIONS, convergence_criterion=1e-4, max_num_threads=1
        )
        self.threshold = kp._AdaptiveThreshold(
            initial_threshold=cfg.initial_threshold_m, min_motion_th=0.1, max_range=cfg.max_range_m
        )
        self.pre = {
            d: kp._Preprocessor(cfg.max_range_m, cfg.min_range_m, d, 1) for d in (False, True)
        }
        self.pose = np.eye(4)
        self.last_delta = np.eye(4)
        self.started = False
        self.n_poor = 0  # consecutive poor fits

    def _new_map(self) -> Any:
        cfg = self.cfg
        return self.kp._VoxelHashMap(
            voxel_size=cfg.voxel_m,
            max_distance=cfg.max_range_m,
            max_points_per_voxel=cfg.max_points_per_voxel,
        )

    def _voxels(self, xyz: FloatArray) -> npt.NDArray[np.int64]:
        """One integer key per point's map voxel."""
        v = np.floor(xyz / self.cfg.voxel_m).astype(np.int64)
        return (v[:, 0] * 73856093) ^ (v[:, 1] * 19349663) ^ (v[:, 2] * 83492791)

    def _fitness(self, source: FloatArray, pose: FloatArray) -> float:
        """Share of the aligned source points whose voxel (or a face neighbour's) holds map
        points: a cheap stand-in for the inlier ratio of the final correspondences."""
        cloud = np.asarray(self.map._point_cloud())
        if not len(cloud) or not len(source):
            return float("nan")
        occupied = np.unique(self._voxels(cloud))  # sorted: looked up by bisection
        pts = source @ pose[:3, :3].T + pose[:3, 3]
        hit = np.zeros(len(pts), bool)
        step = self.cfg.voxel_m
        for d in (np.zeros(3), *np.vstack([np.eye(3), -np.eye(3)]) * 0.5 * step):
            k = self._voxels(pts + d)
            at = np.minimum(np.searchsorted(occupied, k), occupied.size - 1)
            hit |= occupied[at] == k
        return float(hit.mean())

    def _prepare(
        self, xyz: FloatArray, times: FloatArray | None, motion: FloatArray
    ) -> tuple[FloatArray, FloatArray, int]:
        """KISS-ICP's range filter and deskewing, then its two voxel grids: the points that
        go into the map (0.5 voxel) and the ones registered (1.5 voxel); and the count kept."""
        kp, v = self.kp, self.cfg.voxel_m
        frame = np.asarray(
            self.pre[times is not None]._preprocess(
                kp._Vector3dVector(xyz), np.zeros(len(xyz)) if times is None else times, motion
            )
        )
        down = np.asarray(kp._voxel_down_sample(kp._Vector3dVector(frame), v * 0.5))
        source = np.asarray(kp._voxel_down_sample(kp._Vector3dVector(down), v * 1.5))
        return down.reshape(-1, 3), source.reshape(-1, 3), len(frame)

    def _align(
        self, source: FloatArray, guess: FloatArray, sigma: float, road: bool = False
    ) -> FloatArray:
        return np.asarray(
            (self.reg_road if road else self.reg)._align_points_to_map(
                points=self.kp._Vector3dVector(source),
                voxel_map=self.map,
                initial_guess=guess,
                max_correspondance_distance=3.0 * sigma,
                kernel=sigma / 3.0,
            )
        )

    def _compose(
        self, rel_along: FloatArray, rel_height: FloatArray, seed: FloatArray | None
    ) -> FloatArray:
        """One motion (LiDAR frame) from parts, in the body frame: along the road (x, y, yaw)
        from `rel_along` (the registration above the road), the height from `rel_height`
        (the road's), roll and pitch from the `seed` (the INS attitude's change) with
        `odometry.roll_pitch: ins`, else from `rel_height`."""
        b, b_inv = self.btl, self.btl_inv
        along, height = b @ rel_along @ b_inv, b @ rel_height @ b_inv
        tilt = rpy_of(height if seed is None else b @ seed @ b_inv)
        yaw = rpy_of(along)[2]
        mixed = pose_matrix(rot_rpy(tilt[0], tilt[1], yaw), np.r_[along[:2, 3], height[2, 3]])
        return np.asarray(b_inv @ mixed @ b)

    def step(
        self,
        points_xyz: FloatArray,
        t_ns: int,
        point_times: FloatArray | None = None,
        seed: FloatArray | None = None,
        ground: BoolArray | None = None,
    ) -> ScanResult:
        """Register one scan ((N, 3) in the LiDAR frame); `seed` is the predicted motion from
        the last scan (4x4, last <- this); `ground` marks the road's points (`ScanPoints`).

        With `odometry.ground_split` the scan is registered twice: without the ground for
        the motion along the road, then the road's points (from there) for the height (and
        roll and pitch). A flat road returns the same rings around the sensor in every scan, and
        point-to-point ICP drawn to them under-reads the motion (simulated 10 Hz drives:
        0.5 m per 0.6 m). With `odometry.roll_pitch: ins` and a seed, roll and pitch are the
        seed's (the INS attitude's change: gravity-referenced, where ICP's drift by ~0.03 deg
        per registration, tilting the chained trajectory by degrees over a few hundred m)."""
        t0 = time.perf_counter()
        kp, cfg = self.kp, self.cfg
        motion = self.last_delta if seed is None else seed
        parts = [np.ones(len(points_xyz), dtype=bool)]
        split = cfg.ground_split and ground is not None and bool(np.any(ground))
        if split and ground is not None:
            parts = [~ground, ground]
        prepared = [
            self._prepare(points_xyz[m], None if point_times is None else point_times[m], motion)
            for m in parts
        ]
        n_frame = sum(p[2] for p in prepared)
        if n_frame < cfg.min_points:
            self.pose = self.pose @ motion
            return ScanResult(t_ns, self.pose.copy(), motion.copy(), FEW_POINTS, np.nan,
                              n_frame, time.perf_counter() - t0)  # fmt: skip
        down = np.vstack([p[0] for p in prepared])
        source = np.vstack([p[1] for p in prepared])
        # too little above the road (a view filled by filtered vehicles): registered whole;
        # too little road: the height from the registration above it
        above = prepared[0][1] if split and prepared[0][2] >= cfg.min_points else None
        road = prepared[1][1] if above is not None and prepared[1][2] >= cfg.min_points else None
        if not self.started:
            self.map._update(kp._Vector3dVector(down), self.pose)
            self.started = True
            return ScanResult(t_ns, self.pose.copy(), np.eye(4), FIRST, np.nan, n_frame,
                              time.perf_counter() - t0)  # fmt: skip
        sigma = self.threshold._compute_threshold()
        guess = self.pose @ motion
        new = self._align(source if above is None else above, guess, sigma)
        rel = rel_height = np.linalg.inv(self.pose) @ new
        if road is not None:
            rel_height = np.linalg.inv(self.pose) @ self._align(road, new, sigma, road=True)
        tilt_seed = seed if cfg.roll_pitch == "ins" else None
        if above is not None or tilt_seed is not None:
            rel = self._compose(rel, rel_height, tilt_seed)
            new = self.pose @ rel
        info = plane_information(source, down)
        if info is not None and cfg.min_plane_information > 0:
            rel = follow_seed_where_unconstrained(rel, motion, info, cfg.min_plane_information)
            new = self.pose @ rel
        fitness = self._fitness(source, new)
        status = OK
        if not fitness >= cfg.min_fitness:
            status = POOR_FIT
        elif seed is not None:
            dev = np.linalg.inv(seed) @ rel
            dist = float(np.linalg.norm(seed[:3, 3]))
            too_far = (
                np.linalg.norm(dev[:3, 3]) > cfg.max_deviation_m + cfg.max_deviation_frac * dist
            )
            if too_far or rotation_angle_deg(dev) > cfg.max_deviation_deg:
                status = FAR
        self.n_poor = self.n_poor + 1 if status == POOR_FIT else 0
        if status == POOR_FIT:  # the registration is not to be trusted: the prediction is
            rel = motion
            new = self.pose @ motion
            if self.n_poor >= cfg.restart_after_poor:  # lost: a new map from this scan on
                self.map = self._new_map()
                self.map._update(kp._Vector3dVector(down), new)
                self.n_poor = 0
        elif status == OK:
            self.threshold._update_model_deviation(np.linalg.inv(guess) @ new)
            self.map._update(kp._Vector3dVector(down), new)
            self.last_delta = rel
        # far_from_prediction: the scan agrees with the map but not with the seed; the chain
        # follows the map (else every later scan would disagree with its seed too) and the
        # epochs around it get no odometry; the map is not updated from it
        self.pose = new
        return ScanResult(t_ns, new.copy(), rel.copy(), status, fitness, n_frame,
                          time.perf_counter() - t0, info)  # fmt: skip


@dataclass
class OdometryEpoch:
    """The odometry between two consecutive GNSS epochs, in the body frame."""

    rel: FloatArray  # 4x4 body(previous epoch) <- body(this epoch)
    status: str  # ok, or the worst status among the scans between them
    fitness: float  # the lowest fitness among those scans
    n_scans: int
    # the mean of those scans' `ScanResult.info` in the previous epoch's body frame (None:
    # no scan had one)
    info: FloatArray | None = None


def interpolate_pose(t_ns: npt.NDArray[np.int64], poses: FloatArray, t: int) -> FloatArray | None:
    """The pose (4x4) at time `t` from a time-ordered chain (linear in translation, the
    relative rotation scaled by its angle), None outside the chain."""
    if len(t_ns) == 0 or t < t_ns[0] or t > t_ns[-1]:
        return None
    j = int(np.searchsorted(t_ns, t, side="right")) - 1
    if j >= len(t_ns) - 1 or t_ns[j] == t:
        return np.asarray(poses[j]).copy()
    a = (t - t_ns[j]) / (t_ns[j + 1] - t_ns[j])
    p0, p1 = poses[j], poses[j + 1]
    return np.asarray(p0 @ scaled_motion(np.linalg.inv(p0) @ p1, a))


def scaled_motion(rel: FloatArray, a: float) -> FloatArray:
    """The motion `rel` (4x4) for the fraction `a` of its duration (translation and
    rotation angle scaled; a > 1 continues it)."""
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(rel[:3, :3]).as_rotvec() * a
    return pose_matrix(Rotation.from_rotvec(rv).as_matrix(), rel[:3, 3] * a)


def motion_between(prev: FloatArray, cur: FloatArray, scans: list[ScanResult]) -> OdometryEpoch:
    """The body motion between two epochs' poses (odom <- body) and the quality of the
    `scans` whose registrations it rests on: the worst status, the lowest fitness, their
    mean information in the body frame at `prev`."""
    bad = [s.status for s in scans if s.status not in (OK, FIRST)]
    fit = [s.fitness for s in scans if np.isfinite(s.fitness)]
    infos = []
    for s in scans:
        if s.info is not None:
            r = prev[:3, :3].T @ s.pose[:3, :3]  # body (previous epoch) <- this scan's LiDAR
            infos.append(r @ s.info @ r.T)
    return OdometryEpoch(
        np.linalg.inv(prev) @ cur,
        bad[0] if bad else OK,
        float(min(fit)) if fit else float("nan"),
        len(scans),
        np.mean(infos, axis=0) if infos else None,
    )
