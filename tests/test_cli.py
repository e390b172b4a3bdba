"""End to end through the command line: output contract of DESIGN.md."""

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fgnss.cli import app
from fgnss.io.results import SOLUTION_COLUMNS

REPO = Path(__file__).resolve().parent.parent
G = REPO / "datasets" / "geonet0759"
runner = CliRunner()


def _solve(out: Path, *extra: str, exit_code: int = 0) -> str:
    res = runner.invoke(
        app,
        [
            "solve",
            "--obs",
            str(G / "07590920.05o"),
            "--nav",
            str(G / "07590920.05n"),
            "--truth-ecef=-3976219.5082,3382372.5671,3652512.9849",
            "--out",
            str(out),
            "--set",
            "gnss.systems=[G]",
            *extra,
        ],
    )
    assert res.exit_code == exit_code, res.output
    return str(res.output)


def test_solve_writes_the_output_contract(tmp_path: Path) -> None:
    out = tmp_path / "o"
    _solve(out, "--methods", "ls,ls-ef,wls-ef")
    for m in ("ls", "ls-ef", "wls-ef"):
        rows = list(csv.reader((out / f"{m}.csv").open()))
        assert tuple(rows[0]) == SOLUTION_COLUMNS
        assert len(rows) == 121  # one row per input epoch
        pos = [ln for ln in (out / f"{m}.pos").read_text().splitlines() if not ln.startswith("%")]
        n_ok = sum(r[-1] == "ok" for r in rows[1:])
        assert len(pos) == n_ok and pos[0].split()[0] == "1316"
    sat = list(csv.DictReader((out / "satellites.csv").open()))
    assert list(sat[0])[:7] == ["gps_week", "tow_s", "sys", "prn", "az_deg", "el_deg", "cn0_dbhz"]
    assert {"residual_m", "label", "reason", "used_ls", "used_wls-ef"} <= set(sat[0])
    assert sat[0]["sys"] == "G" and sat[0]["prn"] == "3"
    run = json.loads((out / "run.json").read_text())
    iono = run["ionosphere"]["G"]
    assert (
        iono["model"] == "klobuchar_gps"
        and "07590920.05n:8: header ION ALPHA/BETA" in iono["source"]
    )
    assert iono["coefficients"][0] == pytest.approx(1.118e-08)
    assert run["ephemerides"] == {"G": 162} and run["epochs"] == 120
    report = (out / "report.md").read_text()
    assert "Ionosphere for G: klobuchar_gps from" in report
    metrics = json.loads((out / "metrics.json").read_text())["methods"]
    for key in (
        "n_epochs",
        "n_solved",
        "availability",
        "mae_3d_m",
        "std_3d_m",
        "rmse_3d_m",
        "rmse_h_m",
        "rmse_v_m",
        "p50_h_m",
        "p95_h_m",
        "pct_3d_lt_5m",
        "pct_3d_lt_10m",
        "pct_3d_gt_15m",
        "mean_excluded",
    ):
        assert key in metrics["wls-ef"]
    assert metrics["ls"]["n_epochs"] == 120
    assert "gnss:" in (out / "config.yaml").read_text()


def test_exclude_counts_and_removes_satellites(tmp_path: Path) -> None:
    out = tmp_path / "o"
    _solve(out, "--methods", "wls-ef", "--exclude", "G28,g11")
    sat = list(csv.DictReader((out / "satellites.csv").open()))
    excl = [r for r in sat if r["prn"] in ("28", "11")]
    assert excl and all(r["reason"] == "user_excluded" and r["used_wls-ef"] == "0" for r in excl)
    rows = list(csv.DictReader((out / "wls-ef.csv").open()))
    assert rows[0]["n_excluded"] == "2"


def test_failed_epochs_are_rows_with_status(tmp_path: Path) -> None:
    out = tmp_path / "o"
    # too few satellites left in every epoch: every row written, and the run fails loudly
    msg = _solve(out, "--methods", "wls-ef", "--exclude", "G07,G08,G11,G19,G20", exit_code=2)
    assert "no epoch could be solved (too_few_sats: 120; unused observations: user_excluded" in msg
    rows = list(csv.DictReader((out / "wls-ef.csv").open()))
    assert len(rows) == 120
    bad = [r for r in rows if r["status"] != "ok"]
    assert len(bad) == 120 and all(r["x_ecef_m"] == "nan" for r in bad)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--methods", "wls-ef-ne"], "needs obstacles: a LiDAR drive"),
        (["--methods", "magic"], "unknown method 'magic'"),
        (["--set", "gnss.elevation_mask=5"], "did you mean 'gnss.elevation_mask_deg'"),
        (
            ["--methods", "wls-ef-ne,fgo", "--set", "gating.detector=none"],
            "wls-ef-ne gate NLOS satellites but gating.detector is none",
        ),
        (["--exclude", "G05,Z9"], "--exclude 'Z9': not a satellite"),
        (["--truth-llh", "95,114"], "latitude within ±90"),
        (["--truth-llh", "22,114,1e9"], "height 1000000000.0 m out of range"),
        (["--truth-ecef", "1,2,3"], "not on the ground"),
        (["--set", "gnss.systems=[]"], "'gnss.systems': List should have at least 1 item"),
        (["--config", "rtklibb"], "presets: default, kumar, online, paper, rtklib, urbannav"),
    ],
)
def test_user_mistakes_are_one_line_errors(tmp_path: Path, args: list[str], message: str) -> None:
    res = runner.invoke(
        app,
        [
            "solve",
            "--obs",
            str(G / "07590920.05o"),
            "--nav",
            str(G / "07590920.05n"),
            "--out",
            str(tmp_path / "o"),
            *args,
        ],
    )
    assert res.exit_code == 2 and message in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()  # nothing written before the inputs are validated


def test_exclude_names_are_normalised(tmp_path: Path) -> None:
    out = tmp_path / "o"
    _solve(out, "--methods", "wls-ef", "--exclude", "g7, G011")
    cfg = (out / "config.yaml").read_text()
    assert "- G07" in cfg and "- G11" in cfg


def test_truth_in_milliseconds_is_named(tmp_path: Path) -> None:
    t = tmp_path / "truth.csv"
    t.write_text("".join(f"1316,{(518400 + k) * 1000},36.1,139.2,50.0\n" for k in range(10)))
    res = runner.invoke(
        app,
        ["solve", "--obs", str(G / "07590920.05o"), "--nav", str(G / "07590920.05n"),
         "--truth", str(t), "--out", str(tmp_path / "o")],
    )  # fmt: skip
    assert res.exit_code == 2 and "milliseconds?" in res.output


def test_truth_covering_no_epoch_fails_the_run_after_writing(tmp_path: Path) -> None:
    t = tmp_path / "truth.csv"
    t.write_text("".join(f"1316,{100 + k},36.1,139.2,50.0\n" for k in range(10)))
    out = tmp_path / "o"
    res = runner.invoke(
        app,
        ["solve", "--obs", str(G / "07590920.05o"), "--nav", str(G / "07590920.05n"),
         "--truth", str(t), "--methods", "wls-ef", "--set", "gnss.systems=[G]",
         "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 2 and "nothing was scored" in res.output
    assert len((out / "wls-ef.csv").read_text().splitlines()) == 121  # the results are kept


def test_an_error_exit_ends_with_its_message(tmp_path: Path) -> None:
    """Nothing after the error line: the figure worker's queues are released before the
    entry point's os._exit (else multiprocessing's resource tracker warns of leaked
    semaphores)."""
    import subprocess
    import sys

    t = tmp_path / "truth.csv"
    t.write_text("".join(f"1316,{100 + k},36.1,139.2,50.0\n" for k in range(10)))
    args = ["solve", "--obs", str(G / "07590920.05o"), "--nav", str(G / "07590920.05n"),
            "--truth", str(t), "--methods", "wls-ef", "--out", str(tmp_path / "o")]  # fmt: skip
    r = subprocess.run([sys.executable, "-m", "fgnss.cli", *args], capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.rstrip().splitlines()[-1].startswith("error: nothing was scored"), r.stderr
    assert "resource_tracker" not in r.stderr and "leaked" not in r.stderr


def test_an_unexpected_error_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import subprocess
    import sys

    code = (
        "import sys, fgnss.inputs as p\n"
        "def boom(*a, **k): raise ZeroDivisionError('deep inside')\n"
        "p.prepare_epochs = boom\n"
        "from fgnss.cli import main\n"
        "a = sys.argv\n"
        "sys.argv = ['fgnss', 'solve', '--obs', a[1], '--nav', a[2], '--out', a[3], *a[4:]]\n"
        "main()\n"
    )
    args = [sys.executable, "-c", code, str(G / "07590920.05o"), str(G / "07590920.05n"),
            str(tmp_path / "o")]  # fmt: skip
    r = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "ZeroDivisionError: deep inside" in r.stderr and "rerun with --debug" in r.stderr
    r = subprocess.run([*args, "--debug"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_the_entry_point_ends_without_teardown_but_loses_no_output(tmp_path: Path) -> None:
    """`fgnss` exits with os._exit once the command is done (fgnss.cli._exit): its exit
    code, every line it printed to a pipe and every file it wrote are all there."""
    import subprocess
    import sys

    exe = [sys.executable, "-m", "fgnss.cli"]
    out = tmp_path / "o"
    args = ["solve", "--obs", str(G / "07590920.05o"), "--nav", str(G / "07590920.05n"),
            "--out", str(out), "--methods", "ls,wls-ef",
            "--set", "output.report=false"]  # fmt: skip
    r = subprocess.run([*exe, *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.rstrip().endswith(f"results in {out}")
    assert "ls: 120/120 epochs solved" in r.stdout
    rows = (out / "wls-ef.csv").read_text().splitlines()
    assert len(rows) == 121 and rows[-1].count(",") == len(SOLUTION_COLUMNS) - 1
    r = subprocess.run([*exe, *args, "--methods", "nope"], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2 and "unknown method 'nope'" in r.stdout + r.stderr


def test_missing_file_names_it(tmp_path: Path) -> None:
    res = runner.invoke(
        app,
        [
            "solve",
            "--obs",
            str(tmp_path / "nope.obs"),
            "--nav",
            str(G / "07590920.05n"),
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert res.exit_code == 2 and "nope.obs: observation file not found" in res.output


@pytest.mark.slow
def test_demo_runs_on_the_embedded_drives(tmp_path: Path) -> None:
    res = runner.invoke(app, ["demo", "--out", str(tmp_path / "d")])
    assert res.exit_code == 0, res.output
    for name in ("busstop_static", "hk_drive_dynamic"):
        m = json.loads((tmp_path / "d" / name / "metrics.json").read_text())["methods"]
        assert m["wls-ef"]["availability"] > 0.95
        assert 10.0 <= m["wls-ef"]["mae_3d_m"] <= 50.0
        assert m["wls-ef-ne"]["mae_3d_m"] <= 0.5 * m["wls-ef"]["mae_3d_m"]


def test_version() -> None:
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.startswith("fgnss ")


def test_the_readme_api_example_runs(monkeypatch: pytest.MonkeyPatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """The README's Python example, as written, from the repository root."""
    text = (REPO / "README.md").read_text()
    block = text.split("<!-- api-example -->", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(REPO)
    exec(compile(block, "README.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "gps_week" in printed and "status" in printed
    rmse = float(printed.split()[-1])
    assert 0.0 < rmse < 2.0  # geonet fgo horizontal RMS against the marker


def test_api_results_equal_the_cli_files(tmp_path: Path) -> None:
    import fgnss

    out = tmp_path / "o"
    res = fgnss.solve(G / "07590920.05o", nav=G / "07590920.05n", methods=["wls-ef"],
                      sets=["gnss.systems=[G]"], out=out)  # fmt: skip
    df = res["wls-ef"].to_pandas()
    rows = list(csv.DictReader((out / "wls-ef.csv").open()))
    assert list(df.columns) == list(SOLUTION_COLUMNS) and len(df) == len(rows) == 120
    assert abs(float(rows[5]["x_ecef_m"]) - df.x_ecef_m[5]) < 1e-3
    assert [r["status"] for r in rows] == df.status.tolist()


def test_tum_time_scale_reaches_every_tum(tmp_path: Path) -> None:
    import datetime as dt

    out = tmp_path / "o"
    _solve(out, "--methods", "wls-ef,fgo", "--set", "output.tum_time=unix")
    gps = dt.datetime(1980, 1, 6) + dt.timedelta(weeks=1316, seconds=518400)
    unix = (gps - dt.timedelta(seconds=13) - dt.datetime(1970, 1, 1)).total_seconds()  # 2005
    for name in ("wls-ef.tum", "fgo.tum", "truth.tum"):
        first = float((out / name).read_text().split()[0])
        assert abs(first - unix) < 1e-3, name
