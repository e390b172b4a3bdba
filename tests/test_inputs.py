"""Inputs as users have them and output folders that hold one run: made here from the
embedded GEONET hour, checked through the command line."""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
from pathlib import Path

import hatanaka
import numpy as np
import pytest
from typer.testing import CliRunner

from fgnss.cli import app
from fgnss.gnss.files import sniff
from fgnss.gnss.rinex import read_obs
from fgnss.gnss.rinex_nav import read_nav
from fgnss.io.results import RUN_INCOMPLETE, RUN_LOCK, RUN_MARKER

REPO = Path(__file__).resolve().parent.parent
G = REPO / "datasets" / "geonet0759"
OBS, NAV = G / "07590920.05o", G / "07590920.05n"
runner = CliRunner()


def solve(out: Path, *extra: str, obs: Path = OBS, nav: Path = NAV) -> tuple[int, str]:
    args = ["solve", "--obs", str(obs), "--nav", str(nav), "--out", str(out)]
    r = runner.invoke(app, [*args, "--set", "gnss.systems=[G]", "--methods", "wls-ef", *extra])
    return r.exit_code, str(r.output)


# ------------------------------------------------------------------------- compressed RINEX
@pytest.mark.parametrize(
    "name,make",
    [
        ("a.05o.gz", lambda b: gzip.compress(b)),
        ("a.05d", lambda b: hatanaka.compress(b, compression="none")),
        ("a.crx.gz", lambda b: hatanaka.compress(b, compression="gz")),
        ("a.05d.Z", lambda b: hatanaka.compress(b, compression="Z")),
        ("renamed.txt", lambda b: hatanaka.compress(b, compression="gz")),  # content decides
    ],
)
def test_compressed_observations_read_as_the_plain_file(tmp_path: Path, name: str, make) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / name
    p.write_bytes(make(OBS.read_bytes()))
    a, b = read_obs(p), read_obs(OBS)
    assert a.n_epochs == b.n_epochs == 120
    assert np.array_equal(np.nan_to_num(a.values), np.nan_to_num(b.values))


def test_compressed_nav_and_a_gzip_through_the_cli(tmp_path: Path) -> None:
    obs = tmp_path / "o.gz"
    obs.write_bytes(gzip.compress(OBS.read_bytes()))
    nav = tmp_path / "n.Z"
    nav.write_bytes(hatanaka.compress(NAV.read_bytes(), compression="Z"))
    assert len(read_nav(nav).kepler) == len(read_nav(NAV).kepler)
    code, out = solve(tmp_path / "o", obs=obs, nav=nav)
    assert code == 0, out
    plain = tmp_path / "p"
    assert solve(plain)[0] == 0
    assert (tmp_path / "o" / "wls-ef.csv").read_text() == (plain / "wls-ef.csv").read_text()


# ------------------------------------------------------------------------- named for what they are
@pytest.mark.parametrize(
    "content,where,message",
    [
        (b"", "obs", "file is empty"),
        (b"\0" * 5000, "obs", "all zero bytes"),
        (b"$GPGGA,1,2,3*00\r\n$GPRMC,1,2*00\r\n" * 50, "obs", "an NMEA log"),
        (None, "obs_is_nav", "RINEX navigation data; --obs takes"),
        (None, "nav_is_obs", "RINEX observations; --nav takes"),
        (None, "obs_is_folder", "a folder, not a file"),
        (bytes(range(256)) * 20, "obs", "a binary file"),
        (gzip.compress(b"not rinex at all\n" * 20), "obs", "a text file, not RINEX"),
    ],
)
def test_inputs_are_named_for_what_they_are(
    tmp_path: Path, content: bytes | None, where: str, message: str
) -> None:
    p = tmp_path / "input.obs"
    obs, nav = p, NAV
    if where == "obs_is_nav":
        obs = NAV
    elif where == "nav_is_obs":
        obs, nav = OBS, OBS
    elif where == "obs_is_folder":
        obs = tmp_path
    else:
        assert content is not None
        p.write_bytes(content)
    code, out = solve(tmp_path / "o", obs=obs, nav=nav)
    assert code == 2 and message in out, out
    assert len(out.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


@pytest.mark.parametrize("option", ["--truth", "--obstacles", "--rtklib-pos"])
def test_binary_side_files_are_refused_by_name(tmp_path: Path, option: str) -> None:
    bad = tmp_path / "side.csv"
    bad.write_bytes(bytes(range(256)) * 40)
    code, out = solve(tmp_path / "o", option, str(bad))
    assert code == 2 and "side.csv: a binary file" in out, out
    assert not (tmp_path / "o").exists()


def test_sniff_kinds() -> None:
    assert sniff(OBS) == "rinex_obs" and sniff(NAV) == "rinex_nav" and sniff(G) == "folder"


# ------------------------------------------------------------------------- obstacles, strictly
def test_obstacle_rows_are_parsed_strictly(tmp_path: Path) -> None:
    ok = tmp_path / "boxes.csv"
    ok.write_text("e_m,n_m,u_m,length_m,width_m,height_m,yaw_deg\n1.2e1,0,0,12,2.5,4.4,90\n")
    code, out = solve(tmp_path / "o", "--obstacles", str(ok), "--methods", "wls-ef,wls-ef-ne")
    assert code == 0, out
    bad = tmp_path / "bad.csv"
    bad.write_text(
        "e_m,n_m,u_m,length_m,width_m,height_m,yaw_deg\n12,0,0,12,2.5,4.4,90\n6O,1,0,12,2.5,4,0\n"
    )
    code, out = solve(tmp_path / "o2", "--obstacles", str(bad), "--methods", "wls-ef-ne")
    assert code == 2 and "bad.csv:3: expected numbers" in out and "6O" in out, out
    short = tmp_path / "short.csv"
    short.write_text("12,0,0,12,2.5\n")
    code, out = solve(tmp_path / "o3", "--obstacles", str(short), "--methods", "wls-ef-ne")
    assert code == 2 and "short.csv:1: expected 7 finite numbers" in out


# ------------------------------------------------------------------------- one run per folder
def test_a_rerun_replaces_the_previous_run_and_never_mixes(tmp_path: Path) -> None:
    out = tmp_path / "o"
    code, _ = solve(out, "--truth-ecef=-3976219.5082,3382372.5671,3652512.9849", "--methods",
                    "ls,wls-ef")  # fmt: skip
    assert code == 0
    assert (out / "metrics.json").exists() and (out / "ls.csv").exists()
    assert not (out / RUN_INCOMPLETE).exists() and not (out / RUN_LOCK).exists()
    assert (out / RUN_MARKER).read_text().split()[2] == "complete"
    (out / "notes.txt").write_text("mine")  # a user's file beside the results (with --force)
    code, _ = solve(out, "--force")  # no truth, one method
    assert code == 0
    names = {p.name for p in out.iterdir()}
    assert "metrics.json" not in names and "ls.csv" not in names and "truth.tum" not in names
    assert "wls-ef.csv" in names and (out / "notes.txt").read_text() == "mine"
    assert not (out / "plots").exists() or all(
        p.name in (out / RUN_MARKER).read_text() for p in (out / "plots").iterdir()
    )


def test_a_run_killed_leaves_nothing_complete_looking_and_the_next_cleans_up(
    tmp_path: Path,
) -> None:
    out = tmp_path / "o"
    code = (
        "import os, sys, fgnss.pipeline as p\n"
        "orig = p.write_satellites_csv\n"
        "def die(*a, **k): os.kill(os.getpid(), 9)\n"
        "p.write_satellites_csv = die\n"
        "from fgnss.cli import main\n"
        "sys.argv = ['fgnss', 'solve', '--obs', sys.argv[1], '--nav', sys.argv[2], '--out',"
        " sys.argv[3], '--set', 'gnss.systems=[G]', '--methods', 'ls,wls-ef',"
        " '--truth-ecef=-3976219.5082,3382372.5671,3652512.9849']\n"
        "main()\n"
    )
    r = subprocess.run([sys.executable, "-c", code, str(OBS), str(NAV), str(out)], timeout=300)
    assert r.returncode == -9
    assert (out / RUN_INCOMPLETE).exists() and not (out / "metrics.json").exists()
    assert (out / RUN_MARKER).read_text().split()[2] == "running"
    assert (out / "ls.csv").exists()  # what was done is kept
    code2, msg = solve(out)  # the stale lock (dead pid) is taken over, the old files removed
    assert code2 == 0, msg
    assert not (out / "ls.csv").exists() and not (out / RUN_INCOMPLETE).exists()


def test_a_folder_in_use_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert solve(out)[0] == 0
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / RUN_LOCK).write_text(f"{sleeper.pid}\n")
        code, msg = solve(out)
        assert code == 2 and f"in use by another fgnss run (pid {sleeper.pid})" in msg
    finally:
        sleeper.kill()
        sleeper.wait()


def test_simulate_never_overwrites_a_users_files(tmp_path: Path) -> None:
    (tmp_path / "rover.obs").write_text("my own recording\n")
    r = runner.invoke(app, ["simulate", "--scenario", "static_busstop", "--duration", "2",
                            "--out", str(tmp_path)])  # fmt: skip
    assert r.exit_code == 2 and "holds files fgnss did not write" in r.output
    assert (tmp_path / "rover.obs").read_text() == "my own recording\n"


def _contents(d: Path) -> dict[str, bytes]:
    files = (p for p in sorted(d.rglob("*")) if p.is_file())
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in files}


def test_a_simulated_drive_is_an_input_folder_never_written_over(tmp_path: Path) -> None:
    d = tmp_path / "drive"
    r = runner.invoke(app, ["simulate", "--scenario", "static_busstop", "--duration", "2",
                            "--out", str(d)])  # fmt: skip
    assert r.exit_code == 0, r.output
    before = _contents(d)
    assert {"rover.obs", "rover.nav", "truth.csv", ".fgnss-drive"} <= set(before)
    for out, force in ((d, []), (d, ["--force"]), (tmp_path, ["--force"])):
        code, msg = solve(out, *force, obs=d / "rover.obs", nav=d / "rover.nav")
        assert code == 2, msg
        assert "input" in msg and str(out.name) in msg, msg
    # a solve's folder is not a drive's either way round
    code, msg = solve(tmp_path / "run", obs=d / "rover.obs", nav=d / "rover.nav")
    assert code == 0, msg
    r = runner.invoke(app, ["simulate", "--scenario", "static_busstop", "--duration", "2",
                            "--out", str(tmp_path / "run"), "--force"])  # fmt: skip
    assert r.exit_code == 2 and "a fgnss run's outputs" in r.output, r.output
    assert _contents(d) == before  # not a byte of the drive changed
    # beside the inputs is fine: a new folder below the drive's
    code, msg = solve(d / "results", obs=d / "rover.obs", nav=d / "rover.nav")
    assert code == 0, msg
    assert {k: v for k, v in _contents(d).items() if not k.startswith("results/")} == before


def test_no_output_folder_holds_or_is_an_input(tmp_path: Path) -> None:
    from fgnss.errors import OutputError
    from fgnss.io.results import check_apart

    (tmp_path / "in" / "scans").mkdir(parents=True)
    obs = tmp_path / "in" / "a.obs"
    obs.write_text("x")
    for out, why in (
        (tmp_path / "in", "holds an input"),
        (tmp_path, "holds an input"),
        (tmp_path / "in" / "scans", "is an input"),
        (tmp_path / "in" / "scans" / "out", "inside the input folder"),
    ):
        with pytest.raises(OutputError, match=why):
            check_apart(out, [obs, tmp_path / "in" / "scans"])
    check_apart(tmp_path / "in" / "out", [obs, tmp_path / "in" / "scans"])  # beside: fine
    # a user's file among the inputs is refused even with --force
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.yaml").write_text("solver: {}\n")
    code, msg = solve(mine, "--force", "--config", str(mine / "config.yaml"))
    assert code == 2 and "holds an input" in msg, msg
    assert (mine / "config.yaml").read_text() == "solver: {}\n"


def test_a_run_may_read_its_own_previous_outputs(tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert solve(out)[0] == 0
    code, msg = solve(out, "--config", str(out / "config.yaml"))  # the re-run users do
    assert code == 0, msg


# ------------------------------------------------------------------------- failed writes
def test_unwritable_or_overlong_out_is_one_line(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    code, msg = solve(f / "sub")
    assert code == 2 and "cannot" in msg and len(msg.strip().splitlines()) == 1, msg
    code, msg = solve(tmp_path / ("n" * 300))
    assert code == 2 and "name too long" in msg.lower(), msg


def test_a_file_size_limit_is_a_fatal_error(tmp_path: Path) -> None:
    out = tmp_path / "o"
    code = (
        "import resource, sys\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))\n"
        "from fgnss.cli import main\n"
        "sys.argv = ['fgnss', 'solve', '--obs', sys.argv[1], '--nav', sys.argv[2], '--out',"
        " sys.argv[3], '--set', 'gnss.systems=[G]', '--methods', 'wls-ef']\n"
        "main()\n"
    )
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-c", code, str(OBS), str(NAV), str(out)],
                       capture_output=True, text=True, timeout=300, env=env)  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "cannot write" in r.stderr and "File too large" in r.stderr
    assert "Traceback" not in r.stderr
    assert not list(out.glob("*.part"))
    assert (out / RUN_INCOMPLETE).exists()
    assert "failed" in (out / RUN_MARKER).read_text().splitlines()[0]
    json.loads((out / "run.json").read_text())  # what was written whole is whole
