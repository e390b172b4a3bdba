"""A drive: GNSS epochs paired with the nearest LiDAR scan and the attitude (+ truth).

Sources are opened through a registry of `DriveSource` implementations (`sim`, `urbannav`,
`files`). Scans are streamed: a bag or a PCD folder is read in time order and a scan is
decoded only when it is paired, so an hour-long bag never sits in memory.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from functools import partial
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError
from fgnss.gnss.time import NS_PER_S, from_week_tow, unix_to_gpst_ns
from fgnss.io.pcd import iter_pcd_folder, read_pcd
from fgnss.io.rosbag import (
    ATTITUDE_TYPES,
    CLOUD_TYPES,
    bag_topics,
    iter_messages,
    pointcloud2_to_array,
    quat_to_rpy,
)
from fgnss.io.sources import YawSeries, interp_angle, read_yaw_csv
from fgnss.io.truth import Truth, read_truth

FloatArray = npt.NDArray[np.float64]


@dataclass
class Attitude:
    """Body->ENU attitude (rad) at GPST ns; yaw counter-clockwise from east (REP-103)."""

    t_ns: npt.NDArray[np.int64]
    roll: FloatArray
    pitch: FloatArray
    yaw: FloatArray

    def at(
        self, t_ns: npt.NDArray[np.int64], max_gap_s: float = 1.0
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        return (
            interp_angle(self.t_ns, self.roll, t_ns, max_gap_s),
            interp_angle(self.t_ns, self.pitch, t_ns, max_gap_s),
            interp_angle(self.t_ns, self.yaw, t_ns, max_gap_s),
        )


@dataclass
class Frame:
    """One GNSS epoch with its sensors; `scan` is None when no scan lies within tolerance."""

    epoch: int
    t_ns: int
    scan: npt.NDArray[Any] | None
    scan_t_ns: int | None
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    status: str = ""
    # iter_frames(since_s=...): the scans since the last frame (at most since_s before this
    # one), the paired one included, as (t_ns, loader, roll_rad, pitch_rad, yaw_rad): what
    # online odometry registers
    scans_since: list[tuple[int, ScanLoader, float, float, float]] = field(default_factory=list)


ScanLoader = Callable[[], npt.NDArray[Any]]
PAIRING_TOLERANCE_S = 0.05  # a scan pairs with an epoch within this (s)
SCANS_SINCE_S = 5.0  # the odometry gets the scans this far before an epoch (iter_frames)


class DriveSource(Protocol):
    """What a dataset provides (all times GPST ns)."""

    name: str

    def gnss_paths(self) -> tuple[Path, list[Path]]: ...

    def scans(self) -> Iterator[tuple[int, ScanLoader]]: ...

    def attitude(self) -> Attitude | None: ...

    def truth(self) -> Truth | None: ...

    def validate(self) -> None:
        """Raise InputError now (before any output is written) if a source is unusable."""


@dataclass
class BagDrive:
    """RINEX/UBX + a ROS bag (PointCloud2 + Imu) + a truth file (UrbanNav layout, simulator)."""

    obs: Path
    navs: list[Path]
    bag: Path
    lidar_topic: str = "/velodyne_points"
    imu_topic: str | None = "/imu/data"
    truth_path: Path | None = None
    time_offset_s: float = 0.0  # added to every bag stamp (sensor vs GNSS clock)
    truth_topic: str | None = None  # sensor_msgs/NavSatFix or novatel_msgs/INSPVAX in the bag
    name: str = "urbannav"

    def gnss_paths(self) -> tuple[Path, list[Path]]:
        return self.obs, self.navs

    def validate(self) -> None:
        if not self.bag.exists():
            raise InputError(self.bag, "bag not found")
        have = bag_topics(self.bag)
        listing = ", ".join(f"{k} ({v})" for k, v in sorted(have.items()))
        want: list[tuple[str, tuple[str, ...], str]] = [
            (self.lidar_topic, CLOUD_TYPES, "a LiDAR point cloud")
        ]
        if self.imu_topic:
            want.append((self.imu_topic, ATTITUDE_TYPES, "an attitude (IMU or odometry)"))
        for t, types, what in want:
            if t not in have:
                raise InputError(self.bag, f"topic {t} not in the bag; it has: {listing}")
            if have[t] not in types:
                raise InputError(
                    self.bag,
                    f"topic {t} carries {have[t]}, not {what} ({' or '.join(types)}); "
                    f"the bag has: {listing}",
                )

    def _t(self, stamp_utc_ns: int) -> int:
        return unix_to_gpst_ns(stamp_utc_ns) + round(self.time_offset_s * NS_PER_S)

    def scans(self) -> Iterator[tuple[int, ScanLoader]]:
        for m in iter_messages(self.bag, [self.lidar_topic]):
            yield self._t(m.t_ns), partial(pointcloud2_to_array, m.msg)

    def attitude(self) -> Attitude | None:
        if self.imu_topic is None:
            return None
        t, q = [], []
        for m in iter_messages(self.bag, [self.imu_topic]):
            o = m.msg.pose.pose.orientation if hasattr(m.msg, "pose") else m.msg.orientation
            t.append(self._t(m.t_ns))
            q.append((o.x, o.y, o.z, o.w))
        if not t:
            return None
        qa = np.array(q)
        r, p, y = quat_to_rpy(qa[:, 0], qa[:, 1], qa[:, 2], qa[:, 3])
        order = np.argsort(t)
        return Attitude(np.array(t, dtype=np.int64)[order], r[order], p[order], y[order])

    def truth(self) -> Truth | None:
        if self.truth_topic is not None:
            return truth_from_bag(self.bag, self.truth_topic)
        return None if self.truth_path is None else read_truth(self.truth_path)


def truth_from_bag(bag: Path, topic: str) -> Truth:
    """Truth from NavSatFix (header stamp, UTC) or NovAtel INSPVAX (its GPS week/ms) messages."""
    t, llh = [], []
    for m in iter_messages(bag, [topic]):
        msg = m.msg
        if hasattr(msg, "novatel_msg_header"):
            h = msg.novatel_msg_header
            t.append(int(from_week_tow(h.gps_week_number, h.gps_week_milliseconds / 1000.0)))
        else:
            t.append(unix_to_gpst_ns(m.t_ns))
        llh.append((msg.latitude, msg.longitude, msg.altitude))
    if not t:
        raise InputError(bag, f"no messages on {topic}")
    order = np.argsort(t)
    return Truth(np.array(t, dtype=np.int64)[order], np.array(llh)[order], f"{bag}:{topic}")


@dataclass
class FilesDrive:
    """RINEX/UBX + a folder of timestamped PCD files + a CSV of yaw + a truth file."""

    obs: Path
    navs: list[Path]
    pcd_dir: Path | None = None
    yaw_csv: Path | None = None
    yaw_convention: str = "enu"
    truth_path: Path | None = None
    time_offset_s: float = 0.0
    name: str = "files"

    def gnss_paths(self) -> tuple[Path, list[Path]]:
        return self.obs, self.navs

    def validate(self) -> None:
        for p in (self.pcd_dir, self.yaw_csv):
            if p is not None and not p.exists():
                raise InputError(p, "not found")

    def scans(self) -> Iterator[tuple[int, ScanLoader]]:
        if self.pcd_dir is None:
            return
        for stamp, path in iter_pcd_folder(self.pcd_dir):
            yield (
                unix_to_gpst_ns(stamp) + round(self.time_offset_s * NS_PER_S),
                partial(read_pcd, path),
            )

    def attitude(self) -> Attitude | None:
        if self.yaw_csv is None:
            return None
        y: YawSeries = read_yaw_csv(self.yaw_csv, self.yaw_convention)
        z = np.zeros_like(y.yaw_rad)
        return Attitude(y.t_ns, z, z, y.yaw_rad)

    def truth(self) -> Truth | None:
        return None if self.truth_path is None else read_truth(self.truth_path)


def sim_drive(folder: str | Path) -> BagDrive:
    """A folder written by `fgnss simulate`."""
    d = Path(folder)
    if not (d / "scene.json").exists():
        raise InputError(d, "not a simulator output folder (no scene.json)")
    return BagDrive(
        d / "rover.obs",
        [d / "rover.nav"],
        d / "drive.bag",
        "/velodyne_points",
        "/imu/data",
        d / "truth.csv",
        name="sim",
    )


REGISTRY: dict[str, Callable[..., DriveSource]] = {
    "sim": sim_drive,
    "urbannav": BagDrive,
    "files": FilesDrive,
}


def open_drive(kind: str, *args: Any, **kwargs: Any) -> DriveSource:
    if kind not in REGISTRY:
        raise InputError(None, f"unknown dataset kind {kind!r}; known: {', '.join(REGISTRY)}")
    return REGISTRY[kind](*args, **kwargs)


@dataclass
class Drive:
    """Everything one solve reads: the GNSS files, and what comes with them (truth, a LiDAR
    source of scans and attitude, a file of static obstacles, an RTKLIB .pos to also score on
    its epochs). `fgnss solve`, `fgnss.solve()`, the demo and sweeps all build one."""

    obs: Path
    navs: list[Path]
    truth: Truth | None = None
    lidar: DriveSource | None = None
    obstacles: Path | None = None
    rtklib_pos: Path | None = None
    pairing_tolerance_s: float = PAIRING_TOLERANCE_S
    name: str = ""

    @property
    def label(self) -> str:
        """The name in progress bars and messages (the observation file's without one)."""
        return self.name or self.obs.name

    @property
    def paths(self) -> list[Path]:
        """The GNSS input files (run.json's `inputs`)."""
        return [self.obs, *self.navs]

    @property
    def inputs(self) -> list[Path]:
        """Every file and folder the run reads (none may be written: RunFolder's check)."""
        found = [*self.paths, *source_paths(self.lidar)]
        found += [p for p in (self.obstacles, self.rtklib_pos) if p is not None]
        if self.truth is not None and Path(self.truth.source).exists():
            found.append(Path(self.truth.source))
        return found

    def validate(self) -> None:
        """Raise InputError now (before any output is written) if an input is unusable."""
        for p in (self.obstacles, self.rtklib_pos):
            if p is not None and not p.exists():
                raise InputError(p, "not found")
        if self.lidar is not None:
            self.lidar.validate()


def source_paths(source: object) -> list[Path]:
    """The Path fields (and lists of paths) of a dataclass such as a DriveSource."""
    if source is None or not is_dataclass(source):
        return []
    found: list[Path] = []
    for f in fields(source):
        v = getattr(source, f.name)
        for p in v if isinstance(v, list | tuple) else [v]:
            if isinstance(p, Path):
                found.append(p)
    return found


def open_files(
    obs: str | Path,
    navs: Sequence[str | Path] = (),
    *,
    truth: Truth | None = None,
    bag: str | Path | None = None,
    lidar_topic: str = "/velodyne_points",
    imu_topic: str | None = "/imu/data",
    pcd_dir: str | Path | None = None,
    yaw_csv: str | Path | None = None,
    obstacles: str | Path | None = None,
    rtklib_pos: str | Path | None = None,
    name: str = "",
) -> Drive:
    """A Drive from file names: a ROS bag (`bag`, its PointCloud2 and IMU topics) or a PCD
    folder and yaw CSV as its LiDAR source, or none."""
    o, ns = Path(obs), [Path(p) for p in navs]
    lidar: DriveSource | None = None
    if bag is not None:
        lidar = BagDrive(o, ns, Path(bag), lidar_topic, imu_topic)
    elif pcd_dir is not None or yaw_csv is not None:
        lidar = FilesDrive(
            o, ns, None if pcd_dir is None else Path(pcd_dir),
            None if yaw_csv is None else Path(yaw_csv),
        )  # fmt: skip
    return Drive(
        o, ns, truth, lidar,
        None if obstacles is None else Path(obstacles),
        None if rtklib_pos is None else Path(rtklib_pos),
        name=name,
    )  # fmt: skip


def simulated(folder: str | Path, name: str = "") -> Drive:
    """A folder written by `fgnss simulate` (or an embedded dataset) with its truth."""
    lidar = sim_drive(folder)
    return Drive(lidar.obs, lidar.navs, lidar.truth(), lidar, name=name or Path(folder).name)


@dataclass
class PairingStats:
    epochs: int = 0
    with_scan: int = 0
    with_attitude: int = 0
    scans_seen: int = 0
    max_dt_s: float = 0.0
    dts_s: list[float] = field(default_factory=list)
    bad_scans: int = 0  # scans that could not be decoded (status bad_scan)
    first_bad: str = ""


def iter_frames(
    epoch_t_ns: npt.NDArray[np.int64],
    scans: Iterator[tuple[int, ScanLoader]],
    attitude: Attitude | None,
    tolerance_s: float = 0.05,
    stats: PairingStats | None = None,
    load: bool = True,
    since_s: float = 0.0,
) -> Iterator[Frame]:
    """Merge-join epochs (sorted) with a time-ordered scan stream; O(1) scans in memory
    (with `since_s` > 0 also the loaders of the scans since the last frame, those at most
    `since_s` before the epoch: a gap in the GNSS epochs does not pile up scans)."""
    tol = round(tolerance_s * NS_PER_S)
    st = stats if stats is not None else PairingStats()
    if attitude is not None:
        roll, pitch, yaw = attitude.at(epoch_t_ns)
    else:
        roll = pitch = yaw = np.full(epoch_t_ns.shape, np.nan)
    it = iter(scans)
    prev: tuple[int, ScanLoader] | None = None
    nxt = next(it, None)
    since = since_s > 0
    window_ns = round(since_s * NS_PER_S)
    pending: deque[tuple[int, ScanLoader]] = deque()  # since: scans not handed out yet
    delivered_ns = -1
    for e, t in enumerate(epoch_t_ns.tolist()):
        while nxt is not None and nxt[0] <= t:
            prev = nxt
            st.scans_seen += 1
            if since and prev[0] > delivered_ns:
                pending.append(prev)
                while pending and pending[0][0] < t - window_ns:
                    pending.popleft()
            nxt = next(it, None)
        cands = [c for c in (prev, nxt) if c is not None and abs(c[0] - t) <= tol]
        best = min(cands, key=lambda c: abs(c[0] - t)) if cands else None
        scans_since: list[tuple[int, ScanLoader, float, float, float]] = []
        if since:
            if best is not None and best is nxt and nxt[0] > delivered_ns:
                pending.append(nxt)  # the paired scan just after the epoch
            if pending:
                ts = np.array([c[0] for c in pending], dtype=np.int64)
                rpy = attitude.at(ts) if attitude is not None else np.full((3, len(ts)), np.nan)
                scans_since = [
                    (c[0], c[1], float(rpy[0][i]), float(rpy[1][i]), float(rpy[2][i]))
                    for i, c in enumerate(pending)
                ]
                delivered_ns = int(ts[-1])
                pending.clear()
        status = "" if best is not None else "no_scan"
        if np.isnan(yaw[e]):
            status = (status + ",no_attitude").lstrip(",")
        st.epochs += 1
        if best is not None:
            st.with_scan += 1
            dt = abs(best[0] - t) / NS_PER_S
            st.max_dt_s = max(st.max_dt_s, dt)
        if not np.isnan(yaw[e]):
            st.with_attitude += 1
        scan = None
        if best is not None and load:
            try:
                scan = best[1]()
            except InputError as err:  # one bad scan never aborts a drive
                st.bad_scans += 1
                st.first_bad = st.first_bad or str(err)
                status = ("bad_scan," + status).rstrip(",")
        yield Frame(
            e,
            t,
            scan,
            None if best is None else best[0],
            float(roll[e]),
            float(pitch[e]),
            float(yaw[e]),
            status,
            scans_since,
        )
