"""ROS bags without ROS (rosbags): sensor_msgs/PointCloud2 and sensor_msgs/Imu in and out.

PointCloud2 decoding builds one numpy dtype from the message's field list (names, offsets,
types, point_step padding, endianness) and views the data buffer through it: no Python loop
over points.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

# sensor_msgs/PointField datatypes -> numpy type characters
_PF_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_NP_TO_PF = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
CLOUD_FIELDS = ("x", "y", "z", "intensity", "ring")
CLOUD_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")]
)


@functools.cache
def typestore() -> Any:
    """The ROS1 Noetic message types (rosbags), built on first use: 0.1 s, which an
    epoch-only run should not pay."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    register_msgdefs(NOVATEL_MSGDEFS, store)
    return store


CLOUD_TYPES = ("sensor_msgs/msg/PointCloud2",)
ATTITUDE_TYPES = ("sensor_msgs/msg/Imu", "nav_msgs/msg/Odometry")


def _stamp(t_ns: int) -> Any:
    return typestore().types["builtin_interfaces/msg/Time"](
        sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
    )


def _header(t_ns: int, frame: str, seq: int) -> Any:
    return typestore().types["std_msgs/msg/Header"](seq=seq, stamp=_stamp(t_ns), frame_id=frame)


def pointcloud2_msg(points: npt.NDArray[np.void], t_ns: int, frame: str, seq: int = 0) -> Any:
    """A PointCloud2 message of a structured array (its dtype defines fields and layout)."""
    pf = typestore().types["sensor_msgs/msg/PointField"]
    dt = points.dtype
    assert dt.fields is not None
    fields = []
    big = False
    for name in dt.names or ():
        fdt, off = dt.fields[name][0], dt.fields[name][1]
        big = big or fdt.byteorder == ">"
        fields.append(pf(name=name, offset=off, datatype=_NP_TO_PF[fdt.str[1:]], count=1))
    data = np.frombuffer(np.ascontiguousarray(points).tobytes(), dtype=np.uint8)
    return typestore().types["sensor_msgs/msg/PointCloud2"](
        header=_header(t_ns, frame, seq),
        height=1,
        width=int(points.shape[0]),
        fields=fields,
        is_bigendian=big,
        point_step=dt.itemsize,
        row_step=dt.itemsize * int(points.shape[0]),
        data=data,
        is_dense=True,
    )


def pointcloud2_to_array(msg: Any, fields: tuple[str, ...] = CLOUD_FIELDS) -> npt.NDArray[np.void]:
    """Decode a PointCloud2 into CLOUD_DTYPE-like float32 columns (missing fields are 0).

    Any field order, padding (point_step > packed size), row padding and endianness.
    """
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    have = [f.name for f in msg.fields]
    if not {"x", "y", "z"} <= set(have):
        raise InputError(None, f"PointCloud2 without x/y/z fields (it has: {', '.join(have)})")
    n_bytes = len(msg.data)
    row = msg.width * msg.point_step
    if msg.height > 1 and msg.row_step < row:
        raise InputError(None, f"PointCloud2 row_step {msg.row_step} < width x point_step {row}")
    need = (msg.height - 1) * max(msg.row_step, row) + row if msg.height else 0
    if need > n_bytes:
        raise InputError(
            None,
            f"PointCloud2 of {msg.width} x {msg.height} points of {msg.point_step} bytes "
            f"(row_step {msg.row_step}) needs {need} bytes; its data has {n_bytes}",
        )
    for f in msg.fields:
        if f.datatype not in _PF_TYPES:
            raise InputError(
                None, f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}"
            )
        size = np.dtype(_PF_TYPES[f.datatype]).itemsize * max(int(f.count), 1)
        if f.offset + size > msg.point_step:
            raise InputError(
                None,
                f"PointCloud2 field {f.name!r} at offset {f.offset} runs past the point "
                f"step of {msg.point_step} bytes",
            )
        names.append(f.name)
        formats.append(
            (endian + _PF_TYPES[f.datatype])
            if f.count == 1
            else (endian + _PF_TYPES[f.datatype], (f.count,))
        )
        offsets.append(f.offset)
    dt = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step}
    )
    raw = np.asarray(msg.data, dtype=np.uint8)
    n_pts = msg.width * msg.height
    if msg.height > 1 and msg.row_step != msg.width * msg.point_step:
        rows = raw.reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step]
        raw = np.ascontiguousarray(rows).reshape(-1)
    arr = np.frombuffer(raw[: n_pts * msg.point_step].tobytes(), dtype=dt, count=n_pts)
    out_dt = np.dtype([(f, "<u2" if f == "ring" else "<f4") for f in fields])
    out = np.zeros(n_pts, dtype=out_dt)
    for f in fields:
        if f in names:
            out[f] = arr[f]
    return out


def imu_msg(
    t_ns: int, quat_xyzw: FloatArray, gyro: FloatArray, acc: FloatArray, frame: str, seq: int
) -> Any:
    t = typestore().types
    q = t["geometry_msgs/msg/Quaternion"](
        x=float(quat_xyzw[0]), y=float(quat_xyzw[1]), z=float(quat_xyzw[2]), w=float(quat_xyzw[3])
    )
    v3 = t["geometry_msgs/msg/Vector3"]
    cov = np.zeros(9)
    return t["sensor_msgs/msg/Imu"](
        header=_header(t_ns, frame, seq),
        orientation=q,
        orientation_covariance=cov,
        angular_velocity=v3(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
        angular_velocity_covariance=cov,
        linear_acceleration=v3(x=float(acc[0]), y=float(acc[1]), z=float(acc[2])),
        linear_acceleration_covariance=cov,
    )


class BagWriter:
    """ROS1 bag writer for the simulator's topics (messages appended in time order)."""

    def __init__(self, path: Path) -> None:
        if path.exists():
            path.unlink()
        from rosbags.rosbag1 import Writer as Ros1Writer

        self.w = Ros1Writer(path)
        self.w.open()
        self.conns: dict[str, Any] = {}
        self.seq: dict[str, int] = {}

    def write(self, topic: str, msgtype: str, t_ns: int, msg: Any) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=typestore())
            self.seq[topic] = 0
        self.w.write(self.conns[topic], t_ns, typestore().serialize_ros1(msg, msgtype))
        self.seq[topic] += 1

    def close(self) -> None:
        self.w.close()


@dataclass
class BagMessage:
    topic: str
    t_ns: int  # header stamp (UTC ns)
    msg: Any


def bag_topics(path: Path) -> dict[str, str]:
    """Topic -> message type of a bag."""
    try:
        from rosbags.highlevel import AnyReader

        with AnyReader([path], default_typestore=typestore()) as r:
            return {c.topic: c.msgtype for c in r.connections}
    except Exception as err:  # rosbags raises several unrelated types for bad files
        raise InputError(path, f"cannot open bag: {err}") from err


def iter_messages(path: str | Path, topics: list[str]) -> Iterator[BagMessage]:
    """Messages of the given topics in bag order (ROS1 .bag, ROS2 .db3/.mcap folders)."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "bag not found")
    try:
        from rosbags.highlevel import AnyReader

        reader = AnyReader([p], default_typestore=typestore())
        reader.open()
    except Exception as err:  # rosbags raises several unrelated types for bad files
        raise InputError(p, f"cannot open bag: {err}") from err
    try:
        have = {c.topic: c for c in reader.connections}
        missing = [t for t in topics if t not in have]
        if missing:
            listing = ", ".join(f"{t} ({have[t].msgtype})" for t in sorted(have))
            raise InputError(p, f"topic {missing[0]} not in the bag; it has: {listing}")
        conns = [have[t] for t in topics]
        damaged, first = 0, ""
        start: int | None = None
        last_t: int | None = None
        while True:
            try:
                for conn, t, raw in reader.messages(connections=conns, start=start):
                    last_t = t
                    try:
                        msg: Any = reader.deserialize(raw, conn.msgtype)
                        st = msg.header.stamp
                    except Exception as err:  # a damaged message: counted, skipped
                        damaged += 1
                        first = first or f"{conn.topic} at {t} ns: {err}"
                        continue
                    yield BagMessage(conn.topic, int(st.sec) * 1_000_000_000 + int(st.nanosec), msg)
                break
            except InputError:
                raise
            except Exception as err:  # a damaged record or chunk: skip past it
                nxt = _next_entry_time(reader, conns, last_t)
                if nxt is None:
                    if damaged == 0 and last_t is None:
                        raise InputError(p, f"damaged bag, no message readable: {err}") from err
                    break
                n_skip = _entries_at(reader, conns, nxt)
                damaged += max(n_skip, 1)
                first = first or f"record at {nxt} ns: {err}"
                start, last_t = nxt + 1, nxt
        if damaged:
            log.warning(
                "%s: %d damaged message(s) of %s skipped (first: %s)",
                p,
                damaged,
                ", ".join(topics),
                first,
            )
    finally:
        reader.close()


def _index_times(reader: Any, conns: list[Any]) -> npt.NDArray[np.int64] | None:
    """The index times of `conns`' messages (ROS1 bags), sorted; None when not known."""
    if len(reader.readers) != 1 or not hasattr(reader.readers[0], "indexes"):
        return None
    idx = reader.readers[0].indexes
    times = [e.time for c in conns for e in idx.get(c.id, [])]
    return np.sort(np.array(times, dtype=np.int64))


def _next_entry_time(reader: Any, conns: list[Any], after: int | None) -> int | None:
    times = _index_times(reader, conns)
    if times is None:
        return None
    later = times[times > after] if after is not None else times
    return int(later[0]) if later.size else None


def _entries_at(reader: Any, conns: list[Any], t: int) -> int:
    times = _index_times(reader, conns)
    return 0 if times is None else int(np.sum(times == t))


def quat_to_rpy(
    x: FloatArray, y: FloatArray, z: FloatArray, w: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Roll, pitch, yaw (rad) of body->world quaternions (ZYX convention)."""
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def rpy_to_quat(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Quaternion (x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )


# NovAtel SPAN INSPVAX as recorded by the novatel_span_driver (UrbanNav ground truth). Users
# with another driver version pass their own definition text to `register_msgdefs`.
NOVATEL_MSGDEFS = {
    "novatel_msgs/msg/CommonHeader": """
uint8 port_address
uint16 sequence
uint8 idle_time
uint8 gps_time_status
uint16 gps_week_number
uint32 gps_week_milliseconds
uint32 receiver_status
uint16 receiver_software_version
""",
    "novatel_msgs/msg/INSPVAX": """
std_msgs/Header header
novatel_msgs/CommonHeader novatel_msg_header
uint32 ins_status
uint32 position_type
float64 latitude
float64 longitude
float64 altitude
float32 undulation
float64 north_velocity
float64 east_velocity
float64 up_velocity
float64 roll
float64 pitch
float64 azimuth
float32 latitude_std
float32 longitude_std
float32 altitude_std
float32 north_velocity_std
float32 east_velocity_std
float32 up_velocity_std
float32 roll_std
float32 pitch_std
float32 azimuth_std
uint32 extended_status
uint16 seconds_since_update
""",
}


def register_msgdefs(defs: dict[str, str], store: Any = None) -> None:
    """Register message types from their .msg text (e.g. NovAtel INSPVAX) in a typestore."""
    from rosbags.typesys import get_types_from_msg

    types: dict[str, Any] = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    (typestore() if store is None else store).register(types)


def message_time_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)
