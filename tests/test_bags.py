"""Bags and scans users get wrong or damaged: wrong topic types, PointCloud2 messages whose
geometry does not fit their data, damaged records, PCD headers with negative sizes. Made
here from a short simulated drive."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import sim_solve_args
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from fgnss.cli import app
from fgnss.errors import InputError
from fgnss.io.pcd import read_pcd
from fgnss.io.rosbag import BagWriter, iter_messages, pointcloud2_to_array, typestore
from fgnss.sim.run import simulate
from fgnss.sim.scenario import load_scenario

runner = CliRunner()


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("bag") / "drive"
    simulate(load_scenario("dynamic_drive", 6.0), 3, d, progress=False)
    return d


def _cloud(width: int, height: int, row_step: int, n_bytes: int, names=("x", "y", "z")):  # type: ignore[no-untyped-def]
    fields = [
        SimpleNamespace(name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate(names)
    ]
    return SimpleNamespace(
        fields=fields, is_bigendian=False, point_step=16, width=width, height=height,
        row_step=row_step, data=np.zeros(n_bytes, np.uint8),
    )  # fmt: skip


def test_pointcloud2_geometry_must_fit_its_data() -> None:
    assert pointcloud2_to_array(_cloud(10, 2, 160, 320)).shape == (20,)
    with pytest.raises(InputError, match="needs 320 bytes; its data has 200"):
        pointcloud2_to_array(_cloud(10, 2, 160, 200))
    with pytest.raises(InputError, match="row_step 100 < width x point_step 160"):
        pointcloud2_to_array(_cloud(10, 2, 100, 400))
    with pytest.raises(InputError, match="without x/y/z fields"):
        pointcloud2_to_array(_cloud(10, 1, 160, 160, names=("intensity", "ring")))


@pytest.mark.parametrize(
    "lidar,imu,message",
    [
        ("/imu/data", "/imu/data", "topic /imu/data carries sensor_msgs/msg/Imu, not a LiDAR"),
        (
            "/velodyne_points",
            "/velodyne_points",
            "carries sensor_msgs/msg/PointCloud2, not an attitude",
        ),
    ],
)
def test_a_topic_of_the_wrong_type_is_one_line(
    drive: Path, tmp_path: Path, lidar: str, imu: str, message: str
) -> None:
    out = tmp_path / "o"
    args = sim_solve_args(
        drive, out, "--lidar-topic", lidar, "--imu-topic", imu, "--methods", "wls-ef"
    )
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and message in r.output, r.output
    assert not out.exists()


def _rewrite(src: Path, dst: Path, edit) -> None:  # type: ignore[no-untyped-def]
    """Copy a bag message by message, `edit(k, topic, msg)` changing the k-th cloud."""
    w = BagWriter(dst)
    k = 0
    with AnyReader([src], default_typestore=typestore()) as r:
        for conn, t, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            if conn.msgtype.endswith("PointCloud2"):
                msg = edit(k, msg)
                k += 1
            w.write(conn.topic, conn.msgtype, t, msg)
    w.close()


def test_a_bad_scan_is_a_status_and_the_drive_goes_on(drive: Path, tmp_path: Path) -> None:
    bag = tmp_path / "d" / "drive.bag"
    bag.parent.mkdir()
    for name in ("rover.obs", "rover.nav"):
        (bag.parent / name).write_bytes((drive / name).read_bytes())

    def widen(k: int, msg):  # type: ignore[no-untyped-def]
        if k == 20:  # width beyond its data, as a truncated driver message
            msg.width = msg.width * 3
        if k == 30:  # no coordinates at all
            msg.fields = [f for f in msg.fields if f.name not in ("x", "y", "z")]
        return msg

    _rewrite(drive / "drive.bag", bag, widen)
    out = tmp_path / "o"
    r = runner.invoke(app, sim_solve_args(bag.parent, out, "--methods", "wls-ef,wls-ef-ne"))
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((out / "frames.csv").open()))
    bad = [x for x in rows if x["status"].startswith("bad_scan")]
    assert len(bad) == 2 and len(rows) == 7  # 6 s at 1 Hz; scans at 10 Hz
    good = sum(1 for x in rows if x["status"] == "ok")
    assert good == len(rows) - 2


def test_damaged_records_are_skipped_and_counted(drive: Path, tmp_path: Path, caplog) -> None:  # type: ignore[no-untyped-def]
    src = drive / "drive.bag"
    with AnyReader([src], default_typestore=typestore()) as r:
        rd = r.readers[0]
        chunk = rd.chunks[rd.chunk_infos[2].pos]
        n_all = sum(1 for _ in r.messages())
    data = bytearray(src.read_bytes())
    for k in range(40):  # the first record header of the third chunk
        data[chunk.datapos + k] ^= 0x5A
    bad = tmp_path / "damaged.bag"
    bad.write_bytes(bytes(data))
    with caplog.at_level("WARNING"):
        got = list(iter_messages(bad, ["/velodyne_points", "/imu/data"]))
    assert n_all - 60 < len(got) < n_all
    assert any("damaged message(s)" in m for m in caplog.messages)
    t = [m.t_ns for m in got]
    assert t == sorted(t) or len(set(t)) == len(t)


@pytest.mark.parametrize("field,value", [("WIDTH", "-5"), ("POINTS", "-1"), ("HEIGHT", "-2")])
def test_pcd_with_negative_sizes_is_refused(tmp_path: Path, field: str, value: str) -> None:
    head = {"VERSION": "0.7", "FIELDS": "x y z", "SIZE": "4 4 4", "TYPE": "F F F",
            "COUNT": "1 1 1", "WIDTH": "2", "HEIGHT": "1", "VIEWPOINT": "0 0 0 1 0 0 0",
            "POINTS": "2", "DATA": "ascii"}  # fmt: skip
    head[field] = value
    p = tmp_path / "x.pcd"
    p.write_text("".join(f"{k} {v}\n" for k, v in head.items()) + "1 2 3\n4 5 6\n")
    with pytest.raises(InputError, match="negative or zero"):
        read_pcd(p)
