"""`fgnss sweep`: the manifest's validation, setting ids, the table and "best", and a sweep on a
LocalCluster of 2 workers whose run folders are byte-identical to one-by-one runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from fgnss.errors import ConfigError
from fgnss.sweep.manifest import expand, load_manifest, setting_id, settings_of
from fgnss.sweep.table import best_settings, build_table

REPO = Path(__file__).resolve().parent.parent
GEONET = REPO / "datasets" / "geonet0759"


def _manifest(tmp: Path, doc: dict) -> Path:  # type: ignore[type-arg]
    p = tmp / "sweep.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def _geonet_drive(**kw: object) -> dict:  # type: ignore[type-arg]
    return {"name": "geonet", "obs": str(GEONET / "07590920.05o"),
            "nav": [str(GEONET / "07590920.05n")], **kw}  # fmt: skip


def test_grid_and_settings_expand_to_their_product(tmp_path: Path) -> None:
    doc = {
        "drives": [_geonet_drive(set=["gnss.systems=[G]"])],
        "methods": ["wls-ef"],
        "grid": {"gnss.elevation_mask_deg": [10, 15], "gating.policy": ["drop", "inflate"]},
        "settings": [{"gnss.weighting": "paper"}, {"gnss.weighting": "unit"}],
    }
    m, root = load_manifest(_manifest(tmp_path, doc))
    runs = expand(m, root, tmp_path / "out")
    assert len(runs) == 8
    assert len({r.setting_id for r in runs}) == 8
    r = runs[0]
    assert r.swept == {"gnss.weighting": "paper", "gnss.elevation_mask_deg": 10,
                       "gating.policy": "drop"}  # fmt: skip
    assert "elevation_mask_deg: 10.0" in r.config_yaml  # the value reached the config
    assert r.out_dir == str(tmp_path / "out" / "geonet" / r.setting_id)
    assert setting_id({}) == "default"
    assert setting_id({"gnss.systems": ["G", "C"]}) == "systems=G,C"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"grid": {"gnss.elevation_mask": [10]}}, "elevation_mask"),
        ({"grid": {"gnss.elevation_mask_deg": [120]}}, "elevation_mask_deg"),
        ({"methods": ["wls-xx"]}, "unknown method"),
        ({"methods": ["wls-ef-ne"]}, "gate with a LiDAR"),
        ({"drives": [_geonet_drive(obs="missing.obs")]}, "missing.obs not found"),
        ({"drives": [_geonet_drive(), _geonet_drive()]}, "unique"),
        ({"drives": [{"name": "x", "dataset": "nope"}]}, "unknown dataset"),
        ({"colour": "red"}, "colour"),
        ({"grid": {"gnss.elevation_mask_deg": []}}, "no values"),
    ],
)
def test_a_bad_manifest_is_refused_before_anything_runs(
    tmp_path: Path,
    change: dict,
    message: str,  # type: ignore[type-arg]
) -> None:
    doc = {"drives": [_geonet_drive()], "methods": ["wls-ef"], **change}
    with pytest.raises(ConfigError, match=message):
        m, root = load_manifest(_manifest(tmp_path, doc))
        expand(m, root, tmp_path / "out")


def test_settings_and_grid_may_not_sweep_one_key_twice(tmp_path: Path) -> None:
    doc = {
        "drives": [_geonet_drive()],
        "methods": ["wls-ef"],
        "grid": {"gnss.weighting": ["unit"]},
        "settings": [{"gnss.weighting": "paper"}],
    }
    m, _ = load_manifest(_manifest(tmp_path, doc))
    with pytest.raises(ConfigError, match="both grid and settings"):
        settings_of(m)


def test_table_rows_and_best_settings() -> None:
    recs = []
    for drive, maes in (("a", [3.0, 1.0]), ("b", [2.0, 4.0]), ("c", [None, 5.0])):
        for sid, mae in zip(("s1", "s2"), maes, strict=True):
            if mae is None:
                continue
            recs.append({
                "drive": drive, "setting_id": sid, "swept": {"k": sid}, "methods": ["m"],
                "status": "ok", "error": "", "wall_s": 1.0, "n_epochs": 10, "n_fixes": {"m": 10},
                "metrics": {"m": {"mae_3d_m": mae, "availability": 1.0}},
            })  # fmt: skip
    recs.insert(4, {"drive": "c", "setting_id": "s1", "swept": {"k": "s1"}, "methods": ["m"],
                 "status": "failed", "error": "InputError: x", "wall_s": 0.1, "n_epochs": 0,
                 "n_fixes": {}, "metrics": {}})  # fmt: skip
    df = build_table(recs, ["k"])
    assert list(df.columns[:9]) == ["drive", "setting_id", "k", "method", "status", "error",
                                    "wall_s", "n_epochs", "n_fixes"]  # fmt: skip
    assert len(df) == 6 and df["status"].tolist()[4] == "failed"
    per_drive, overall = best_settings(df, "mae_3d_m")
    assert per_drive.set_index("drive")["setting_id"].to_dict() == {"a": "s2", "b": "s1",
                                                                    "c": "s2"}  # fmt: skip
    # a failed run ranks last on its drive: s1 ranks 2, 1, 2; s2 1, 2, 1
    assert overall["setting_id"].tolist() == ["s2"]
    assert overall["mean_rank"].iloc[0] == pytest.approx(4 / 3)


def _write_drive(out: Path, seed: int) -> Path:
    from fgnss.sim.run import simulate
    from fgnss.sim.scenario import load_scenario

    simulate(load_scenario("dynamic_drive", duration_s=20.0), seed, out, progress=False)
    return out


@pytest.mark.slow
def test_sweep_on_two_workers_matches_serial_runs_and_survives_a_failure(tmp_path: Path) -> None:
    """2 simulated drives × 3 settings on a LocalCluster of 2 processes: every run folder holds
    the files of a one-by-one `run_solve` byte for byte; a run whose folder holds a user's
    file fails with its error in the table while the other five complete; the re-run after
    the fix solves only that one."""
    from fgnss.config import load_config
    from fgnss.io.results import RUN_LOCK, RUN_MARKER
    from fgnss.io.truth import read_truth
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import open_files
    from fgnss.sweep import run_sweep
    from fgnss.sweep.runner import SWEEP_MARKER

    drives = [_write_drive(tmp_path / f"sim{i}", 10 + i) for i in (1, 2)]
    doc = {
        "drives": [
            {"name": d.name, "obs": f"{d.name}/rover.obs", "nav": [f"{d.name}/rover.nav"],
             "bag": f"{d.name}/drive.bag", "truth": f"{d.name}/truth.csv"}
            for d in drives
        ],
        "methods": ["wls-ef", "wls-ef-ne"],
        "grid": {"gnss.elevation_mask_deg": [10, 15, 20]},
        "settings": [{"gating.policy": "drop"}],
    }  # fmt: skip
    man = _manifest(tmp_path, doc)
    out = tmp_path / "sweep"
    m, root = load_manifest(man)
    runs = expand(m, root, out.resolve())
    assert len(runs) == 6
    victim = Path(runs[4].out_dir)  # in a sweep folder, a run folder holding a user's file
    victim.mkdir(parents=True)
    (victim / "notes.txt").write_text("a user's file")
    (out / SWEEP_MARKER).write_text("fgnss sweep\n")

    res = run_sweep(man, out, workers=2)
    table = res.table
    assert len(table) == 12  # 2 drives x 3 settings x 2 methods
    bad = table[table["status"] == "failed"]
    assert len(bad) == 2 and set(bad["setting_id"]) == {runs[4].setting_id}
    assert "did not write" in bad["error"].iloc[0]
    good = table[table["status"] == "ok"]
    assert len(good) == 10 and good["mae_3d_m"].notna().all()
    assert set(table["gnss.elevation_mask_deg"]) == {10, 15, 20}
    csv_rows = (out / "results.csv").read_text().splitlines()
    assert len(csv_rows) == 13 and csv_rows[0].startswith("drive,setting_id,gnss.elevation")
    import pandas as pd

    assert len(pd.read_parquet(out / "results.parquet")) == 12
    assert "Best setting per drive" in (out / "report.md").read_text()
    assert len(list((out / "plots").glob("*.png"))) == 4  # 2 drives x 2 swept keys

    for r in runs:
        if r is runs[4]:
            continue
        serial = tmp_path / "serial" / r.drive / r.setting_id
        truth = read_truth(r.inputs["truth"])
        d = open_files(r.inputs["obs"], r.inputs["nav"], bag=r.inputs["bag"], truth=truth)
        run_solve(d, load_config(r.config, r.sets), r.methods, serial)
        names = sorted(p.relative_to(serial) for p in serial.rglob("*") if p.is_file())
        names = [n for n in names if n.name not in (RUN_MARKER, RUN_LOCK)]
        swept = Path(r.out_dir)
        assert names == sorted(
            n for n in (p.relative_to(swept) for p in swept.rglob("*") if p.is_file())
            if n.name not in (RUN_MARKER, RUN_LOCK)
        )  # fmt: skip
        for n in names:
            assert (serial / n).read_bytes() == (swept / n).read_bytes(), n

    (victim / "notes.txt").unlink()
    again = run_sweep(man, out, workers=2)
    assert again.skipped == 5
    assert (again.table["status"] == "ok").all()
    log = [json.loads(x) for x in (out / "runs.jsonl").read_text().splitlines()]
    assert len(log) == 7  # six from the first sweep, the repaired one from the second


def test_cli_sweep_refuses_a_bad_manifest_in_one_line(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgnss.cli import app

    man = _manifest(tmp_path, {"drives": [_geonet_drive()], "methods": ["wls-ef"],
                               "grid": {"gnss.elevation_mask_deg": [10, 95]}})  # fmt: skip
    r = CliRunner().invoke(app, ["sweep", str(man), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    assert "setting elevation_mask_deg=95" in r.output and "elevation_mask_deg" in r.output
    assert not (tmp_path / "o").exists()  # nothing written before the manifest is valid
    r = CliRunner().invoke(app, ["sweep", str(man), "--out", "o", "--workers", "2",
                                 "--scheduler", "tcp://x:8786"])  # fmt: skip
    assert r.exit_code == 2 and "not both" in r.output


def test_sweep_on_a_running_cluster_by_address(tmp_path: Path) -> None:
    """`--scheduler tcp://...`: the runs go to a cluster someone else started (here a
    one-worker LocalCluster), and land in the same folders and table."""
    from dask.distributed import LocalCluster

    from fgnss.sweep import run_sweep

    doc = {"drives": [_geonet_drive(set=["gnss.systems=[G]"],
                                    truth_ecef=[-3976219.5082, 3382372.5671, 3652512.9849])],
           "methods": ["wls-ef"], "grid": {"gnss.elevation_mask_deg": [10, 15]}}  # fmt: skip
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=":0") as cluster:
        res = run_sweep(
            _manifest(tmp_path, doc), tmp_path / "out", scheduler=cluster.scheduler_address
        )
    assert [r["status"] for r in res.records] == ["ok", "ok"]
    assert (res.table["mae_3d_m"] < 5).all()
    for sid in ("elevation_mask_deg=10", "elevation_mask_deg=15"):
        assert (tmp_path / "out" / "geonet" / sid / "wls-ef.csv").exists()
