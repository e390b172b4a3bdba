"""The product surface: report folder and figures, exports (KML, GeoJSON, TUM), and the
user-mistake tour (one-line errors, non-zero exit, nothing half-written)."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from conftest import sim_solve_args
from typer.testing import CliRunner

from fgnss.cli import app
from fgnss.gnss.frames import enu_to_ecef


def _solve(args: list[str]) -> tuple[int, str]:
    r = CliRunner().invoke(app, ["solve", *args])
    return r.exit_code, r.output


def _figure_ok(path: Path) -> None:
    """A figure exists and is not blank: > 10 kB, many colours, ink on the page."""
    import matplotlib.image as mpimg

    assert path.exists(), path
    assert path.stat().st_size > 10_000, path
    img = mpimg.imread(path)[..., :3]
    colours = np.unique((img.reshape(-1, 3) * 255).astype(np.uint8), axis=0)
    assert len(colours) > 50, path
    assert (img.mean(axis=2) < 0.9).mean() > 0.01, path  # > 1 % non-white pixels


@pytest.fixture(scope="module")
def geonet_run(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    g = data_dir / "geonet0759"
    if not g.exists():
        pytest.skip(f"{g} not found")
    out = tmp_path_factory.mktemp("geonet") / "out"
    code, text = _solve(
        [
            "--obs",
            str(g / "07590920.05o"),
            "--nav",
            str(g / "07590920.05n"),
            "--truth-ecef",
            "-3976219.5082,3382372.5671,3652512.9849",
            "--methods",
            "ls,wls-ef,fgo",
            "--out",
            str(out),
        ]
    )
    assert code == 0, text
    return out


def test_report_folder_with_figures(geonet_run: Path) -> None:
    out = geonet_run
    md = (out / "report.md").read_text()
    html = (out / "report.html").read_text()
    figs = [line.split("](")[1].rstrip(")") for line in md.splitlines() if line.startswith("![")]
    assert {Path(f).name for f in figs} >= {
        "error_time.png",
        "error_cdf.png",
        "trajectory.png",
        "dop.png",
    }
    for f in figs:
        _figure_ok(out / f)
    assert html.count("data:image/png;base64,") == len(figs)  # self-contained
    m = json.loads((out / "metrics.json").read_text())["methods"]
    assert f"| fgo | {m['fgo']['mae_3d_m']:.2f} |" in md  # the table is the metrics


def test_exports_round_trip(geonet_run: Path) -> None:
    out = geonet_run
    csv = np.genfromtxt(out / "fgo.csv", delimiter=",", names=True, dtype=None, encoding=None)
    ok = csv["status"] == "ok"
    assert ok.sum() > 100
    # KML: the track's coordinates are the solutions
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    root = ET.parse(out / "fgo.kml").getroot()
    line = root.find(".//k:LineString/k:coordinates", ns)
    assert line is not None and line.text is not None
    pts = np.array([[float(v) for v in c.split(",")] for c in line.text.split()])
    assert len(pts) == ok.sum()
    assert np.allclose(pts[:, 0], csv["lon_deg"][ok], atol=1e-9)
    assert np.allclose(pts[:, 1], csv["lat_deg"][ok], atol=1e-9)
    assert len(root.findall(".//k:TimeStamp", ns)) == ok.sum()
    # GeoJSON: one point per solved epoch with its time and status
    gj = json.loads((out / "fgo.geojson").read_text())
    points = [f for f in gj["features"] if f["geometry"]["type"] == "Point"]
    assert len(points) == ok.sum()
    assert points[0]["properties"]["tow_s"] == pytest.approx(float(csv["tow_s"][ok][0]))
    assert np.allclose([p["geometry"]["coordinates"][1] for p in points], csv["lat_deg"][ok])
    # TUM: ENU about the truth point; back to ECEF it is the solution, truth.tum is zero
    tum = np.loadtxt(out / "fgo.tum")
    assert tum.shape == (ok.sum(), 8)
    from fgnss.gnss.frames import ecef_to_geodetic

    origin = ecef_to_geodetic(np.array([-3976219.5082, 3382372.5671, 3652512.9849]))
    x = enu_to_ecef(tum[:, 1:4], origin)
    xyz = np.stack([csv["x_ecef_m"], csv["y_ecef_m"], csv["z_ecef_m"]], axis=1)[ok]
    assert np.max(np.abs(x - xyz)) < 1e-3
    assert np.allclose(tum[:, 7], 1.0)
    truth = np.loadtxt(out / "truth.tum")
    assert np.max(np.abs(truth[:, 1:4])) < 1e-3
    assert np.allclose(np.diff(tum[:, 0]).min(), 30.0)  # GPST seconds, 30 s epochs


def _kml_schema():  # type: ignore[no-untyped-def]
    from importlib import resources

    from lxml import etree

    xsd = Path(str(resources.files("fastkml") / "schema" / "ogckml22.xsd"))
    return etree.XMLSchema(etree.parse(str(xsd)))


def test_kml_is_valid_ogc_kml22_and_read_by_fastkml(geonet_run: Path, tmp_path: Path) -> None:
    from fastkml import kml
    from lxml import etree

    from fgnss.io.exports import write_geojson, write_kml

    schema = _kml_schema()
    doc = etree.parse(str(geonet_run / "fgo.kml"))
    assert schema.validate(doc), schema.error_log
    k = kml.KML.parse(geonet_run / "fgo.kml")
    placemarks = list(k.features[0].features[0].features)  # Document > Folder > Placemarks
    assert len(placemarks) > 100 and placemarks[0].times is not None
    # no fix at all, one fix, control characters and markup in the name: still valid
    for n, name in ((0, "empty"), (1, "one\x07<b>&")):
        x = np.full((3, 3), np.nan)
        x[:n] = [-3976219.5, 3382372.6, 3652513.0]
        p = tmp_path / f"k{n}.kml"
        write_kml(p, name, np.full(3, 1316), np.arange(3.0), x)
        assert schema.validate(etree.parse(str(p))), (name, schema.error_log)
        g = tmp_path / f"g{n}.geojson"
        write_geojson(g, name, np.full(3, 1316), np.arange(3.0), x, np.full(3, "ok"), np.zeros(3))
        gj = json.loads(g.read_text())
        assert gj["type"] == "FeatureCollection" and len(gj["features"]) == n
        for f in gj["features"]:
            assert f["geometry"]["type"] != "LineString" or len(f["geometry"]["coordinates"]) >= 2


def test_user_mistake_tour(data_dir: Path, tmp_path: Path) -> None:
    """Each mistake: exit code 2, one line starting 'error:' that names the problem, and
    no output folder left behind."""
    g = data_dir / "geonet0759"
    if not g.exists():
        pytest.skip(f"{g} not found")
    obs, nav = str(g / "07590920.05o"), str(g / "07590920.05n")
    bad_truth = tmp_path / "truth_other_layout.csv"
    bad_truth.write_text("1,2\n3,4\n")
    cases = [
        (["--obs", str(tmp_path / "nope.obs"), "--nav", nav], "observation file not found"),
        (["--obs", obs, "--nav", str(tmp_path / "nope.nav")], "nope.nav"),
        (["--obs", obs, "--nav", nav, "--truth", str(tmp_path / "t.csv")], "t.csv"),
        (["--obs", obs, "--nav", nav, "--truth", str(bad_truth)], "known truth layout"),
        (
            ["--obs", obs, "--nav", nav, "--set", "gnss.elevaton_mask_deg=10"],
            "did you mean 'gnss.elevation_mask_deg'",
        ),
        (["--obs", obs, "--nav", nav, "--methods", "fgo-nee"], "did you mean 'fgo-ne'"),
    ]
    for i, (args, needle) in enumerate(cases):
        out = tmp_path / f"out{i}"
        code, text = _solve([*args, "--out", str(out)])
        lines = [ln for ln in text.strip().splitlines() if ln.strip()]
        assert code == 2, (args, text)
        assert len(lines) == 1 and lines[0].startswith("error:"), text
        assert needle in lines[0], (needle, text)
        assert not out.exists()
    # an output folder holding someone else's files is refused and left untouched
    other = tmp_path / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("x")
    code, text = _solve(["--obs", obs, "--nav", nav, "--out", str(other)])
    assert code == 2 and "--force" in text and text.strip().count("\n") == 0
    assert [p.name for p in other.iterdir()] == ["thesis.tex"]
    # an existing empty folder, and a folder of an earlier run, are written into
    empty = tmp_path / "empty"
    empty.mkdir()
    for _ in range(2):
        code, text = _solve(["--obs", obs, "--nav", nav, "--methods", "ls", "--out", str(empty)])
        assert code == 0, text
    assert (empty / "ls.csv").exists()


@pytest.mark.slow
def test_bag_without_the_named_topic(tmp_path: Path) -> None:
    from fgnss.datasets import ensure_dataset

    d = ensure_dataset("busstop_static")
    out = tmp_path / "o"
    code, text = _solve(sim_solve_args(d, out, "--lidar-topic", "/points_raw")[1:])
    assert code == 2 and text.strip().count("\n") == 0
    assert "/points_raw not in the bag" in text and "/velodyne_points" in text
    assert not out.exists()


@pytest.mark.slow
def test_demo_reports_both_drives(tmp_path: Path) -> None:
    """`fgnss demo`: every method on both embedded drives, a report per drive with the
    paper's figures (error/buses/satellites panels, CDF, map, skyplots, DOP)."""
    out = tmp_path / "demo"
    r = CliRunner().invoke(app, ["demo", "--out", str(out)])
    assert r.exit_code == 0, r.output
    for name in ("busstop_static", "hk_drive_dynamic"):
        d = out / name
        m = json.loads((d / "metrics.json").read_text())["methods"]
        assert list(m) == ["ls", "ls-ef", "wls-ef", "wls-ef-ne", "fgo", "fgo-ne", "isam2-ne"]
        assert m["wls-ef-ne"]["mean_excluded"] > 0.5
        md = (d / "report.md").read_text()
        figs = [ln.split("](")[1].rstrip(")") for ln in md.splitlines() if ln.startswith("![")]
        names = {Path(f).name for f in figs}
        assert {"error_time.png", "error_cdf.png", "trajectory.png", "dop.png"} <= names
        assert any(n.startswith("skyplot_") for n in names)
        for f in figs:
            _figure_ok(d / f)
        assert "paper (m)" in md and "IEEE T-ITS 2019" in md
        assert f"Accuracy against the truth ({m['fgo']['n_epochs']} epochs with truth)" in md
        online = [ln for ln in md.splitlines() if ln.startswith("| isam2-ne |")]
        assert online and "| - |" not in online[-1], online  # every number is there
        assert len(names & {n for n in names if n.startswith("skyplot_")}) >= 2
        for ext in ("kml", "geojson", "tum", "pos", "csv"):
            assert (d / f"fgo-ne.{ext}").exists()
    assert "hk_drive_dynamic" in r.output and "isam2-ne" in r.output


@pytest.mark.slow
def test_urbannav_preset_on_the_2019_tst_drive(dataset, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """`--config urbannav` on UrbanNav-HK-Data20190428 (RINEX + SatRef nav + truth, no bag):
    the LiDAR-free methods run and the graph beats the epoch WLS."""
    d = dataset("tst2019")
    out = tmp_path / "u"
    code, text = _solve(
        [
            "--config",
            "urbannav",
            "--obs",
            str(d / "COM3_190428_124409.obs"),
            "--nav",
            str(d / "hksc1180.19n"),
            "--nav",
            str(d / "hksc1180.19b"),
            "--truth",
            str(d / "groundTruth_TST.csv"),
            "--methods",
            "wls-ef,fgo",
            "--out",
            str(out),
        ]
    )
    assert code == 0, text
    m = json.loads((out / "metrics.json").read_text())["methods"]
    assert m["fgo"]["rmse_h_m"] < 0.7 * m["wls-ef"]["rmse_h_m"]
    assert (out / "report.html").exists() and (out / "fgo.kml").exists()


def test_pos_has_rtklib_header_lines_and_q7_for_bridged(geonet_run: Path, tmp_path: Path) -> None:
    from fgnss.io.results import PosHeader, write_pos
    from fgnss.io.rtklib import read_rtklib_pos

    head = [ln for ln in (geonet_run / "fgo.pos").read_text().splitlines() if ln.startswith("%")]
    text = "\n".join(head)
    for key in ("% obs start : 2005/04/02 00:00:00.0 GPST (week1316 518400.0s)", "% obs end   :",
                "% elev mask : 20.0 deg", "% ionos opt : Broadcast", "% tropo opt : Saastamoinen",
                "% navi sys  : GPS"):  # fmt: skip
        assert key in text, key
    x = np.tile([-3976219.5, 3382372.6, 3652513.0], (4, 1))
    x[2] = np.nan
    st = np.array(["ok", "bridged", "too_few_sats", "chi2_fail"])
    p = tmp_path / "b.pos"
    h = PosHeader(15.0, "Broadcast", "Saastamoinen", ("G", "C"))
    wk, tow, cov = np.full(4, 1316), np.arange(4.0), np.zeros((4, 3, 3))
    write_pos(p, wk, tow, x, cov, np.full(4, 7), "m\x07", ["in\nput"], st, h)
    r = read_rtklib_pos(p)
    assert r.q.tolist() == [5, 7, 5] and len(r.t_ns) == 3
    assert "\x07" not in p.read_text() and "% inp file  : in\\x0aput" in p.read_text()
    assert "% navi sys  : GPS BDS" in p.read_text()


def test_tum_carries_the_attitude_and_either_time_scale(tmp_path: Path) -> None:
    import datetime as dt

    from fgnss.gnss.frames import enu_rotation, geodetic_to_ecef, rot_rpy, rotation_to_quat_xyzw
    from fgnss.io.exports import write_tum

    origin = np.array([22.3, 114.18, 5.0])
    x = geodetic_to_ecef(np.array([[22.3, 114.18, 5.0], [22.3001, 114.18, 5.0]]))
    yaw = np.radians([30.0, -120.0])
    q = np.array([rotation_to_quat_xyzw(rot_rpy(0.0, 0.0, y)) for y in yaw])
    ecef_r_nav = enu_rotation(np.array([22.3]), np.array([114.18]))[0].T  # nav = ENU here
    wk, tow = np.array([2051, 2051]), np.array([45874.0, 45875.0])
    p = tmp_path / "a.tum"
    write_tum(p, wk, tow, x, origin, q, ecef_r_nav, "unix")
    rows = np.loadtxt(p)
    for k in range(2):  # the attitude comes back: yaw about Up
        qx, qy, qz, qw = rows[k, 4:]
        assert abs(qx) < 1e-9 and abs(qy) < 1e-9
        assert np.degrees(2 * np.arctan2(qz, qw)) == pytest.approx(np.degrees(yaw[k]), abs=1e-6)
    gps = dt.datetime(1980, 1, 6) + dt.timedelta(weeks=2051, seconds=45874)
    unix = (gps - dt.timedelta(seconds=18) - dt.datetime(1970, 1, 1)).total_seconds()
    assert rows[0, 0] == pytest.approx(unix, abs=1e-3)  # UTC: GPST - 18 leap seconds
    write_tum(p, wk, tow, x, origin)
    assert np.loadtxt(p)[0, 0] == pytest.approx(2051 * 604800 + 45874.0)
    assert np.allclose(np.loadtxt(p)[:, 4:], [0, 0, 0, 1])


def _pid_figure(path: Path, fail: bool = False) -> None:
    """A stand-in figure: the drawing process's pid (for fgnss.io.figures)."""
    import os

    if fail:
        raise ValueError(f"cannot draw {path.name}")
    path.write_text(str(os.getpid()))


def test_figures_are_drawn_in_the_background_and_their_errors_surface(tmp_path: Path) -> None:
    import os

    from fgnss.io.figures import background_figures, draw, wait_figures
    from fgnss.io.results import RUN_MARKER, prepare_out_dir

    draw(_pid_figure, tmp_path / "here.txt")  # no worker: drawn in this process
    assert (tmp_path / "here.txt").read_text() == str(os.getpid())
    out = tmp_path / "run"
    with prepare_out_dir(out), background_figures():
        draw(_pid_figure, out / "a.txt")
        draw(_pid_figure, out / "b.txt")
        wait_figures()
        pids = {(out / n).read_text() for n in ("a.txt", "b.txt")}
        assert len(pids) == 1 and str(os.getpid()) not in pids  # one worker, not this process
        draw(_pid_figure, out / "c.txt", fail=True)
        with pytest.raises(ValueError, match=r"cannot draw c\.txt"):
            wait_figures()
        draw(_pid_figure, out / "d.txt")  # left to the context's exit to wait for
    assert (out / "d.txt").exists()
    manifest = (out / RUN_MARKER).read_text().splitlines()
    assert {"a.txt", "b.txt", "c.txt", "d.txt"} <= set(manifest)  # noted in this process
    with pytest.raises(RuntimeError, match="stop"), background_figures():
        draw(_pid_figure, tmp_path / "e.txt")
        raise RuntimeError("stop")  # an error in the run: the worker is stopped, no wait


def _figure_module(tmp_path: Path) -> dict[str, str]:
    """figmod.pid_figure (a stand-in figure: the drawing process's pid) in `tmp_path`, and an
    environment where a script there imports it and fgnss."""
    (tmp_path / "figmod.py").write_text(
        "import os\ndef pid_figure(path):\n    path.write_text(str(os.getpid()))\n"
    )
    repo = Path(__file__).resolve().parent.parent
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(repo), str(tmp_path)])}


def test_the_figure_worker_does_not_import_the_callers_main(tmp_path: Path) -> None:
    """multiprocessing's spawn re-imports the caller's `__main__` in the worker (for
    `fgnss solve`: the whole CLI); the figures worker skips it, and the caller's `__main__`
    is the same after."""
    import subprocess
    import sys

    env = _figure_module(tmp_path)
    script = tmp_path / "caller.py"
    script.write_text(
        "import os, sys\n"
        "from pathlib import Path\n"
        "out = Path(sys.argv[1])\n"
        "if __name__ != '__main__':  # imported again, in the worker\n"
        "    (out / 'main_imported.txt').write_text(str(os.getpid()))\n"
        "else:\n"
        "    from fgnss.io.figures import background_figures, draw\n"
        "    from figmod import pid_figure\n"
        "    spec, file = __spec__, __file__\n"
        "    with background_figures():\n"
        "        draw(pid_figure, out / 'fig.txt')\n"
        "    assert (__spec__, __file__) == (spec, file)\n"
        "    assert (out / 'fig.txt').read_text() != str(os.getpid())\n"
    )
    r = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True,
                       text=True, timeout=120, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "fig.txt").exists()
    assert not (tmp_path / "main_imported.txt").exists()


def _gone(pid: int) -> bool:
    """No such process, or only its zombie (exited, not yet reaped)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_the_figure_worker_ends_when_its_caller_is_killed(tmp_path: Path) -> None:
    """A `fgnss solve` killed outright (SIGKILL, the OOM killer) runs no cleanup; its figure
    worker notices its parent is gone and ends within seconds instead of waiting forever."""
    import subprocess
    import sys
    import time

    env = _figure_module(tmp_path)
    script = tmp_path / "caller.py"
    script.write_text(
        "import os, signal, sys\n"
        "from pathlib import Path\n"
        "from fgnss.io.figures import background_figures, draw, wait_figures\n"
        "from figmod import pid_figure\n"
        "if __name__ == '__main__':\n"
        "    with background_figures():\n"
        "        draw(pid_figure, Path(sys.argv[1]) / 'worker.txt')\n"
        "        wait_figures()\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    r = subprocess.run([sys.executable, str(script), str(tmp_path)], timeout=120, env=env)
    assert r.returncode == -9
    worker = int((tmp_path / "worker.txt").read_text())
    deadline = time.monotonic() + 10
    while not _gone(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _gone(worker), f"figure worker {worker} outlived its killed caller"


def test_compare_runs_masks_the_clock_and_nothing_else(geonet_run: Path, tmp_path: Path) -> None:
    """tools/compare_runs.py (the refactors' check): a run folder and its copy are the same
    run even with other latencies, timestamps and report times; one changed fix is not."""
    import shutil
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
    from compare_runs import differences

    b = tmp_path / "b"
    shutil.copytree(geonet_run, b)
    assert differences(geonet_run, b) == []
    marker = b / ".fgnss-run"
    marker.write_text(marker.read_text().replace("20", "19", 1))  # the stamp's year
    md = b / "report.md"
    text = md.read_text()
    assert "| time (s) |" in text
    lines = text.splitlines()
    head = next(i for i, ln in enumerate(lines) if "| time (s) |" in ln)
    row = head + 2  # the first method under the header and its |---| line
    cells = lines[row].split("|")
    cells[3] = " 99.99 "  # the method's run time
    lines[row] = "|".join(cells)
    md.write_text("\n".join(lines) + "\n")
    assert differences(geonet_run, b) == [], "a run's clock is not its behaviour"
    pos = next(b.glob("*.pos"))
    body = pos.read_text().splitlines()
    k = next(i for i, ln in enumerate(body) if not ln.startswith("%"))
    body[k] = body[k].replace("2", "3", 3)
    pos.write_text("\n".join(body) + "\n")
    diff = differences(geonet_run, b)
    assert len(diff) == 1 and diff[0].startswith(f"{pos.name}:{k + 1}:"), diff
