"""ROS bags (ROS1, ROS2 sqlite3 and mcap), PCD files, yaw CSV, SPAN truth and the drive pairing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

from fgnss.errors import InputError
from fgnss.gnss.time import NS_PER_S, from_week_tow, unix_to_gpst_ns
from fgnss.io.pcd import pcd_stamp_ns, read_pcd
from fgnss.io.rosbag import (
    NOVATEL_MSGDEFS,
    BagWriter,
    iter_messages,
    pointcloud2_msg,
    pointcloud2_to_array,
    quat_to_rpy,
    register_msgdefs,
    rpy_to_quat,
    typestore,
)
from fgnss.io.sources import read_yaw_csv
from fgnss.io.truth import dms_to_deg, read_span_truth
from fgnss.sources.drive import Attitude, iter_frames

T0 = 1_556_426_674_000_000_000  # 2019-04-28 04:44:34 UTC


def _cloud(endian: str, n: int = 1000, seed: int = 0) -> np.ndarray:
    """Velodyne-like layout with padding: x y z _ intensity ring _ (point_step 32)."""
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "ring"],
            "formats": [endian + "f4"] * 4 + [endian + "u2"],
            "offsets": [0, 4, 8, 16, 20],
            "itemsize": 32,
        }
    )
    rng = np.random.default_rng(seed)
    c = np.zeros(n, dtype=dt)
    for f in ("x", "y", "z", "intensity"):
        c[f] = rng.normal(0, 20, n)
    c["ring"] = rng.integers(0, 32, n)
    return c


def _ros2_msgs(
    ts: Any, t: int, cloud: np.ndarray, ros1: bool = False
) -> dict[str, tuple[str, Any]]:
    T = ts.types
    extra = {"seq": 0} if ros1 else {}
    hdr = T["std_msgs/msg/Header"](
        **extra,
        stamp=T["builtin_interfaces/msg/Time"](sec=t // NS_PER_S, nanosec=t % NS_PER_S),
        frame_id="velodyne",
    )
    pf = T["sensor_msgs/msg/PointField"]
    fields = [
        pf(name=n, offset=cloud.dtype.fields[n][1], datatype=7 if n != "ring" else 4, count=1)
        for n in cloud.dtype.names
    ]
    pc = T["sensor_msgs/msg/PointCloud2"](
        header=hdr,
        height=1,
        width=cloud.size,
        fields=fields,
        is_bigendian=cloud.dtype["x"].byteorder == ">",
        point_step=cloud.dtype.itemsize,
        row_step=cloud.dtype.itemsize * cloud.size,
        data=np.frombuffer(cloud.tobytes(), np.uint8),
        is_dense=True,
    )
    q = rpy_to_quat(0.01, -0.02, 1.2)
    quat = T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
    v3 = T["geometry_msgs/msg/Vector3"]
    imu = T["sensor_msgs/msg/Imu"](
        header=hdr,
        orientation=quat,
        orientation_covariance=np.zeros(9),
        angular_velocity=v3(x=0.0, y=0.0, z=0.1),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=v3(x=0.0, y=0.0, z=9.8),
        linear_acceleration_covariance=np.zeros(9),
    )
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0), orientation=quat
        ),
        covariance=np.zeros(36),
    )
    tw = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](
            linear=v3(x=5.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)
        ),
        covariance=np.zeros(36),
    )
    odo = T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id="base_link", pose=pose, twist=tw)
    return {
        "/points": ("sensor_msgs/msg/PointCloud2", pc),
        "/imu": ("sensor_msgs/msg/Imu", imu),
        "/odom": ("nav_msgs/msg/Odometry", odo),
    }


def _check_read_back(path: Path, clouds: list[np.ndarray]) -> None:
    got = list(iter_messages(path, ["/points"]))
    assert [m.t_ns for m in got] == [T0 + k * 100_000_000 for k in range(len(clouds))]
    for m, c in zip(got, clouds, strict=True):
        a = pointcloud2_to_array(m.msg)
        for f in ("x", "y", "z", "intensity", "ring"):
            assert np.array_equal(a[f], c[f].astype(a.dtype[f]))
    imu = next(iter_messages(path, ["/imu"])).msg
    r, p, y = quat_to_rpy(
        imu.orientation.x, imu.orientation.y, imu.orientation.z, imu.orientation.w
    )
    np.testing.assert_allclose([r, p, y], [0.01, -0.02, 1.2], atol=1e-12)
    odo = next(iter_messages(path, ["/odom"])).msg
    assert odo.pose.pose.position.y == 2.0 and odo.twist.twist.linear.x == 5.0


@pytest.mark.parametrize("endian", ["<", ">"])
def test_ros1_bag_round_trip(tmp_path: Path, endian: str) -> None:
    path = tmp_path / "x.bag"
    w = BagWriter(path)
    ts1 = typestore()
    clouds = [_cloud(endian, seed=k) for k in range(3)]
    for k, c in enumerate(clouds):
        t = T0 + k * 100_000_000
        for topic, (mt, msg) in _ros2_msgs(ts1, t, c, ros1=True).items():
            w.write(topic, mt, t, msg)
    w.close()
    _check_read_back(path, clouds)


@pytest.mark.parametrize("plugin", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_ros2_bag_round_trip(tmp_path: Path, plugin: StoragePlugin) -> None:
    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "bag2"
    clouds = [_cloud("<" if k % 2 else ">", seed=k) for k in range(3)]
    with Ros2Writer(path, version=8, storage_plugin=plugin) as w:
        conns: dict[str, Any] = {}
        for k, c in enumerate(clouds):
            t = T0 + k * 100_000_000
            for topic, (mt, msg) in _ros2_msgs(ts2, t, c).items():
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mt, typestore=ts2)
                w.write(conns[topic], t, ts2.serialize_cdr(msg, mt))
    _check_read_back(path, clouds)


def test_missing_topic_lists_the_bag_topics(tmp_path: Path) -> None:
    path = tmp_path / "x.bag"
    w = BagWriter(path)
    w.write(
        "/velodyne_points",
        "sensor_msgs/msg/PointCloud2",
        T0,
        pointcloud2_msg(_cloud("<", 10), T0, "v"),
    )
    w.close()
    with pytest.raises(
        InputError,
        match=r"topic /lidar not in the bag; it has: "
        r"/velodyne_points \(sensor_msgs/msg/PointCloud2\)",
    ):
        list(iter_messages(path, ["/lidar"]))


def test_navsatfix_and_novatel_inspvax_from_text(tmp_path: Path) -> None:
    T = typestore().types
    path = tmp_path / "gt.bag"
    w = BagWriter(path)
    hdr = T["std_msgs/msg/Header"](
        seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=T0 // NS_PER_S, nanosec=0), frame_id="gps"
    )
    fix = T["sensor_msgs/msg/NavSatFix"](
        header=hdr,
        status=T["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
        latitude=22.3,
        longitude=114.17,
        altitude=5.0,
        position_covariance=np.zeros(9),
        position_covariance_type=0,
    )
    w.write("/fix", "sensor_msgs/msg/NavSatFix", T0, fix)
    ch = T["novatel_msgs/msg/CommonHeader"](
        port_address=0,
        sequence=0,
        idle_time=0,
        gps_time_status=0,
        gps_week_number=2051,
        gps_week_milliseconds=45874000,
        receiver_status=0,
        receiver_software_version=0,
    )
    vals = {
        f: 0.0
        for f in (
            "undulation",
            "north_velocity",
            "east_velocity",
            "up_velocity",
            "roll",
            "pitch",
            "latitude_std",
            "longitude_std",
            "altitude_std",
            "north_velocity_std",
            "east_velocity_std",
            "up_velocity_std",
            "roll_std",
            "pitch_std",
            "azimuth_std",
        )
    }
    ins = T["novatel_msgs/msg/INSPVAX"](
        header=hdr,
        novatel_msg_header=ch,
        ins_status=3,
        position_type=56,
        latitude=22.30115538,
        longitude=114.17900033,
        altitude=6.6,
        azimuth=31.5,
        extended_status=0,
        seconds_since_update=0,
        **vals,
    )
    w.write("/novatel_data/inspvax", "novatel_msgs/msg/INSPVAX", T0, ins)
    w.close()
    f = next(iter_messages(path, ["/fix"])).msg
    assert (f.latitude, f.longitude, f.altitude) == (22.3, 114.17, 5.0)
    g = next(iter_messages(path, ["/novatel_data/inspvax"])).msg
    assert (
        g.latitude == 22.30115538
        and g.azimuth == 31.5
        and g.novatel_msg_header.gps_week_number == 2051
    )
    register_msgdefs(NOVATEL_MSGDEFS)  # registering twice is harmless


def test_real_pcd_frames(dataset) -> None:  # type: ignore[no-untyped-def]
    d = dataset("lidar")
    frame = read_pcd(d / "urbannav_hk_hdl32e_frame.pcd")
    assert frame.size == 64672 and np.all(np.isfinite(frame["x"]))
    r = np.hypot(frame["x"], frame["y"])
    assert 1.0 < np.median(r) < 60.0  # metres
    cl = read_pcd(d / "urbannav_pillar_car_cluster.pcd")  # binary, fields intensity _ x y z _
    assert cl.size == 958 and np.all(np.isfinite(cl["z"])) and cl["intensity"].max() > 0
    assert np.ptp(cl["x"]) < 10 and np.ptp(cl["y"]) < 10


def test_pcd_ascii_binary_and_names(tmp_path: Path) -> None:
    pts = _cloud("<", 50)
    hdr = (
        "VERSION 0.7\nFIELDS x y z _ intensity\nSIZE 4 4 4 1 4\nTYPE F F F U F\nCOUNT 1 1 1 4 1\n"
        "WIDTH 50\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\n"
    )
    body = "\n".join(f"{p['x']} {p['y']} {p['z']} 0 0 0 0 {p['intensity']}" for p in pts)
    (tmp_path / "1556426874.500000.pcd").write_text(hdr + "DATA ascii\n" + body + "\n")
    a = read_pcd(tmp_path / "1556426874.500000.pcd")
    np.testing.assert_allclose(a["x"], pts["x"], rtol=1e-6)
    dt = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "u1", (4,)), ("intensity", "<f4")]
    )
    b = np.zeros(50, dt)
    for f in ("x", "y", "z", "intensity"):
        b[f] = pts[f]
    (tmp_path / "1556426874_600000000.pcd").write_bytes(
        (hdr + "DATA binary\n").encode() + b.tobytes()
    )
    c = read_pcd(tmp_path / "1556426874_600000000.pcd")
    assert np.array_equal(c["intensity"], pts["intensity"])
    assert pcd_stamp_ns(tmp_path / "1556426874_600000000.pcd") == 1556426874_600000000
    (tmp_path / "cut.pcd").write_bytes((hdr + "DATA binary\n").encode() + b.tobytes()[:100])
    with pytest.raises(InputError, match="truncated"):
        read_pcd(tmp_path / "cut.pcd")


def test_yaw_csv_conventions_and_circular_interpolation(tmp_path: Path) -> None:
    p = tmp_path / "yaw.csv"
    p.write_text("gps_week,tow_s,yaw_deg\n2051,100.0,359.0\n2051,101.0,1.0\n")
    y = read_yaw_csv(p)
    mid = from_week_tow(np.array([2051]), np.array([100.5]))
    assert abs(np.angle(np.exp(1j * y.at(mid)[0]))) < 1e-9  # through 0, not 180
    h = read_yaw_csv(p, "heading")  # heading 359 deg = yaw 91 deg
    assert abs(np.degrees(h.yaw_rad[0]) - 91.0) < 1e-9
    p.write_text(f"{T0 / 1e9:.3f},30.0\n{T0 / 1e9 + 1:.3f},40.0\n")
    u = read_yaw_csv(p)
    assert int(u.t_ns[0]) == unix_to_gpst_ns(T0)


def test_yaw_csv_units_from_header_or_values(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    p = tmp_path / "yaw.csv"
    tow = np.arange(0.0, 60.0, 0.5)
    yaw_deg = np.degrees(np.angle(np.exp(1j * np.radians(40.0 + 6.0 * tow))))  # turns, wraps

    def write(head: str, values: np.ndarray) -> None:
        body = [f"2051,{t:.1f},{v:.9f}\n" for t, v in zip(tow, values, strict=True)]
        p.write_text(head + "".join(body))

    write("gps_week,tow_s,yaw_deg\n", yaw_deg)
    truth = read_yaw_csv(p).yaw_rad
    for head in ("gps_week,tow_s,yaw\n", "gps_week,tow_s,yaw_rad\n", "gps_week,tow_s,yaw [rad]\n"):
        write(head, np.radians(yaw_deg))
        caplog.clear()
        with caplog.at_level("WARNING"):
            got = read_yaw_csv(p).yaw_rad
        np.testing.assert_allclose(got, truth, atol=1e-9)  # not 1/57 of the attitude
        assert ("read as radians" in caplog.text) == ("rad" not in head), head
    # radians in [0, 2π) on a drive that turns less than a wrap: still radians
    write("gps_week,tow_s,yaw\n", np.radians(np.linspace(10.0, 120.0, tow.size)))
    assert np.degrees(read_yaw_csv(p).yaw_rad).max() == pytest.approx(120.0)
    # a straight drive within ±π: degrees or radians cannot be told apart
    write("gps_week,tow_s,yaw\n", np.full(tow.size, 1.2))
    with pytest.raises(InputError, match="yaw_deg or yaw_rad"):
        read_yaw_csv(p)
    write("gps_week,tow_s,yaw_deg\n", np.full(tow.size, 1.2))  # the header says: degrees
    assert np.degrees(read_yaw_csv(p).yaw_rad[0]) == pytest.approx(1.2)
    write("gps_week,tow_s,yaw_deg\n", np.radians(yaw_deg))  # a header the values contradict
    with pytest.raises(InputError, match="wrap at ±π like radians"):
        read_yaw_csv(p)


def test_span_truth_with_dms(tmp_path: Path) -> None:
    assert abs(dms_to_deg("22 18 4.15937") - (22 + 18 / 60 + 4.15937 / 3600)) < 1e-12
    assert abs(dms_to_deg("-114 10 44.4") + (114 + 10 / 60 + 44.4 / 3600)) < 1e-12
    p = tmp_path / "span.txt"
    p.write_text(
        "UrbanNav SPAN export\n"
        "Week,  GPSTime,  Latitude,  Longitude,  H-Ell\n"
        "2051, 46701.00, 22 18 4.15937, 114 10 44.40119, 6.596\n"
        "2051, 46702.00, 22 18 4.15908, 114 10 44.40122, 6.585\n"
    )
    t = read_span_truth(p)
    assert t.t_ns is not None and len(t.t_ns) == 2 and t.has_height
    np.testing.assert_allclose(
        t.llh[0], [22 + 18 / 60 + 4.15937 / 3600, 114 + 10 / 60 + 44.40119 / 3600, 6.596]
    )


def test_drive_pairing_nearest_within_tolerance_and_offset() -> None:
    epochs = np.array([10, 11, 12, 13], dtype=np.int64) * NS_PER_S
    scan_t = [9.98, 10.50, 11.04, 12.90, 13.02]
    loaded: list[float] = []

    def scans():  # type: ignore[no-untyped-def]
        for s in scan_t:
            yield round(s * NS_PER_S), (lambda s=s: loaded.append(s) or np.array([s]))

    att = Attitude(
        np.array([9000, 11500, 12500, 14000], dtype=np.int64) * 1_000_000,
        np.zeros(4),
        np.zeros(4),
        np.radians([350.0, 350.0, 10.0, 10.0]),
    )
    frames = list(iter_frames(epochs, scans(), att, 0.05))
    assert [f.scan_t_ns for f in frames] == [round(9.98e9), round(11.04e9), None, round(13.02e9)]
    assert frames[2].status == "no_scan"
    assert loaded == [9.98, 11.04, 13.02]  # only paired scans are decoded
    assert abs(frames[2].yaw_rad) < 1e-9  # halfway from 350 to 10 deg, through north


def test_frames_hand_out_every_scan_since_the_last_once_and_bounded() -> None:
    """`since_s`: each frame carries the scans since the last frame (10 Hz here), each
    once, the paired one (just after the epoch) included and not handed out again; across
    a 60 s gap in the epochs only the last `since_s` of scans are kept."""
    epochs = np.array([10.0, 11.0, 12.0, 72.0], dtype=np.float64)
    scan_t = np.round(np.arange(9.0, 72.5, 0.1) + 0.02, 3)

    def scans():  # type: ignore[no-untyped-def]
        for s in scan_t:
            yield round(s * NS_PER_S), (lambda s=s: np.array([s]))

    t_ns = np.round(epochs * NS_PER_S).astype(np.int64)
    frames = list(iter_frames(t_ns, scans(), None, 0.05, since_s=5.0))
    got = [[round(t * 1e-9, 3) for t, *_ in f.scans_since] for f in frames]
    assert got[0][-1] == 10.02 and got[1] == [round(10.12 + 0.1 * i, 2) for i in range(10)]
    assert frames[1].scan_t_ns == round(11.02 * NS_PER_S)  # paired: the last handed out
    flat = [t for g in got for t in g]
    assert len(flat) == len(set(flat))  # never twice
    assert 50 <= len(got[3]) <= 51 and min(got[3]) >= 72.0 - 5.0  # the gap: 5 s kept
    assert all(np.isnan(f.scans_since[0][4]) for f in frames)  # no attitude: NaN yaw


def test_truth_from_bag_navsatfix_and_inspvax(tmp_path: Path) -> None:
    from fgnss.sources.drive import truth_from_bag

    test_navsatfix_and_novatel_inspvax_from_text(tmp_path)
    fix = truth_from_bag(tmp_path / "gt.bag", "/fix")
    assert fix.t_ns is not None and int(fix.t_ns[0]) == unix_to_gpst_ns(T0)
    ins = truth_from_bag(tmp_path / "gt.bag", "/novatel_data/inspvax")
    assert ins.t_ns is not None and int(ins.t_ns[0]) == int(from_week_tow(2051, 45874.0))
    np.testing.assert_allclose(ins.llh[0], [22.30115538, 114.17900033, 6.6])


def test_read_truth_detects_span_text(tmp_path: Path) -> None:
    from fgnss.io.truth import read_truth

    test_span_truth_with_dms(tmp_path)
    assert read_truth(tmp_path / "span.txt").has_height
