"""Running a sweep on Dask distributed: one task per (drive, setting), each a whole
`run_solve` into `DIR/<drive>/<setting-id>/` on a worker (a LocalCluster of processes by
default, or a running cluster by address). Tasks carry paths, never data; a worker runs one
task at a time (one thread), so its memory is one run's. Finished runs (a complete run folder
with the same resolved config and every method's file) are skipped on a re-run; a failing
run becomes a record with its error and the rest go on; records are appended to
`DIR/runs.jsonl` as they arrive, so an interrupted sweep keeps what finished."""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from fgnss.errors import FgnssError, OutputError
from fgnss.io.results import RUN_MARKER, write_text
from fgnss.sweep.manifest import Manifest, RunSpec, expand, load_manifest
from fgnss.sweep.table import SweepResult, build_table, write_sweep_report

log = logging.getLogger(__name__)

SWEEP_MARKER = ".fgnss-sweep"  # in DIR: this folder holds a sweep's runs
RUNS_LOG = "runs.jsonl"


def _truth(inputs: dict[str, Any]) -> Any:
    from fgnss.io.truth import read_truth, static_truth_ecef, static_truth_llh

    if inputs.get("truth"):
        return read_truth(inputs["truth"])
    if inputs.get("truth_ecef"):
        x, y, z = inputs["truth_ecef"]
        return static_truth_ecef((x, y, z))
    if inputs.get("truth_llh"):
        return static_truth_llh(tuple(inputs["truth_llh"]))
    return None


def drive_of(inputs: dict[str, Any]) -> Any:
    """The `Drive` of a manifest entry (absolute paths), read where this runs."""
    from fgnss.sources.drive import open_files, simulated

    if inputs.get("dataset"):
        from fgnss.datasets import ensure_dataset

        return simulated(ensure_dataset(inputs["dataset"]), inputs["name"])
    return open_files(
        inputs["obs"], inputs["nav"], truth=_truth(inputs), bag=inputs["bag"],
        lidar_topic=inputs["lidar_topic"], imu_topic=inputs["imu_topic"],
        pcd_dir=inputs["pcd_dir"], yaw_csv=inputs["yaw_csv"], obstacles=inputs["obstacles"],
        rtklib_pos=inputs["rtklib_pos"], name=inputs["name"],
    )  # fmt: skip


class _Warnings(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _restore_malloc() -> None:
    """On a worker started with MALLOC_TRIM_THRESHOLD_ (a `dask worker` with Dask's default
    config), raise glibc's mmap and trim thresholds to what its adaptive rule reaches for
    our arrays (32 MB), so that arrays are not mmapped and unmapped one by one."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ or getattr(_restore_malloc, "done", False):
        return
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        libc.mallopt(m_mmap_threshold, 32 << 20)
        libc.mallopt(m_trim_threshold, 64 << 20)
    except (OSError, AttributeError):
        return  # not glibc: nothing to undo
    _restore_malloc.done = True  # type: ignore[attr-defined]


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Solve one (drive, setting) into its folder: the task a worker runs. Never raises: a
    failure is a record with `status: failed` and the error."""
    from fgnss.config import load_config
    from fgnss.methods import fixes
    from fgnss.pipeline import run_solve

    t0 = time.perf_counter()
    _restore_malloc()
    rec: dict[str, Any] = {
        "drive": spec["drive"], "setting_id": spec["setting_id"], "swept": spec["swept"],
        "methods": spec["methods"], "out_dir": spec["out_dir"], "status": "ok", "error": "",
        "metrics": {}, "n_fixes": {}, "n_epochs": 0, "warnings": [], "host": os.uname().nodename,
        "pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }  # fmt: skip
    catcher = _Warnings()
    root = logging.getLogger("fgnss")
    root.addHandler(catcher)
    try:
        cfg = load_config(spec["config"], spec["sets"])
        res = run_solve(drive_of(spec["inputs"]), cfg, spec["methods"], spec["out_dir"])
        rec["metrics"] = res.metrics
        rec["n_fixes"] = {m: int(fixes(r.sol).sum()) for m, r in res.methods.items()}
        rec["n_epochs"] = int(res.batch.n_epochs)
    except Exception as err:  # every failure is the run's record, never the sweep's end
        rec["status"] = "failed"
        rec["error"] = f"{type(err).__name__}: {err}"
    finally:
        root.removeHandler(catcher)
    rec["warnings"] = catcher.messages
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def finished(spec: RunSpec) -> bool:
    """The run folder holds this run, complete: its marker says so, its config.yaml is the one
    this run resolves to, and every method's CSV is there."""
    d = Path(spec.out_dir)
    try:
        head = (d / RUN_MARKER).read_text().split("\n", 1)[0].split()
        if len(head) < 3 or head[2] != "complete":
            return False
        if (d / "config.yaml").read_text() != spec.config_yaml:
            return False
    except OSError:
        return False
    return all((d / f"{m}.csv").exists() for m in spec.methods)


def _record_from_folder(spec: RunSpec, old: dict[str, Any] | None) -> dict[str, Any]:
    """The record of a run finished before (its metrics from metrics.json)."""
    import numpy as np

    d = Path(spec.out_dir)
    metrics: dict[str, Any] = {}
    if (d / "metrics.json").exists():
        metrics = json.loads((d / "metrics.json").read_text()).get("methods", {})
    n_fixes, n_epochs = {}, 0
    for m in spec.methods:
        a = np.genfromtxt(d / f"{m}.csv", delimiter=",", names=True, dtype=None, encoding=None)
        a = np.atleast_1d(a)
        n_epochs = len(a)
        n_fixes[m] = int(np.sum(np.isfinite(a["x_ecef_m"]))) if len(a) else 0
    return {
        "drive": spec.drive, "setting_id": spec.setting_id, "swept": spec.swept,
        "methods": spec.methods, "out_dir": spec.out_dir, "status": "ok", "error": "",
        "metrics": metrics, "n_fixes": n_fixes, "n_epochs": n_epochs,
        "warnings": (old or {}).get("warnings", []),
        "wall_s": (old or {}).get("wall_s", float("nan")), "skipped": True,
    }  # fmt: skip


def _prepare(out: Path, manifest_text: str, force: bool) -> None:
    """DIR is new, empty, a sweep's (a re-run, or an extended manifest) or `force`d."""
    if out.exists() and not out.is_dir():
        raise OutputError(out, "output path exists and is not a folder")
    if out.is_dir() and not (out / SWEEP_MARKER).exists() and any(out.iterdir()) and not force:
        raise OutputError(
            out,
            "folder already exists and holds files that are not a sweep's; choose a new "
            "--out or pass --force",
        )
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / SWEEP_MARKER, f"fgnss sweep {time.strftime('%Y-%m-%dT%H:%M:%SZ')}\n")
    write_text(out / "manifest.yaml", manifest_text)


def _old_records(out: Path) -> dict[tuple[str, str], dict[str, Any]]:
    recs: dict[tuple[str, str], dict[str, Any]] = {}
    p = out / RUNS_LOG
    if not p.exists():
        return recs
    for line in p.read_text().splitlines():
        try:
            r = json.loads(line)
            recs[(r["drive"], r["setting_id"])] = r
        except (ValueError, KeyError):
            continue  # a line cut by a kill
    return recs


def _client(workers: int | None, scheduler: str | None, n_tasks: int) -> Any:
    from dask.distributed import Client, LocalCluster

    for name in ("distributed", "dask"):  # the cluster's own chatter is not the user's news
        logging.getLogger(name).setLevel(logging.WARNING)
    if scheduler is not None:
        return Client(scheduler, timeout="30s")
    import dask

    # Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 in their workers, which turns glibc's
    # adaptive mmap threshold off: every numpy array above 128 kB becomes an mmap/munmap
    # pair, and a run takes 1.7x as long (hk_drive_dynamic: 27.9 s instead of 16.6 s, 7 s of
    # it in the kernel). Keep one thread per library (OMP etc.), drop the trim setting.
    n = workers or min(os.cpu_count() or 1, max(n_tasks, 1))
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
            silence_logs=logging.ERROR,
        )  # fmt: skip
    return Client(cluster)


def run_sweep(
    manifest_path: str | Path,
    out: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = False,
) -> SweepResult:
    """Run every (drive, setting) of the manifest not finished before; write results.csv,
    results.parquet and the report page to `out`."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    out = Path(out)
    m, root = load_manifest(manifest_path)
    runs = expand(m, root, out.resolve(), str(manifest_path))
    _prepare(out, Path(manifest_path).read_text(), force)
    old = _old_records(out)
    records: dict[tuple[str, str], dict[str, Any]] = {}
    todo: list[RunSpec] = []
    for r in runs:
        if finished(r):
            records[(r.drive, r.setting_id)] = _record_from_folder(
                r, old.get((r.drive, r.setting_id))
            )
        else:
            todo.append(r)
    skipped = len(runs) - len(todo)
    if todo:
        if scheduler is None:  # one generator: the workers find the datasets in the cache
            from fgnss.datasets import ensure_dataset

            for name in sorted({r.inputs["dataset"] for r in todo if r.inputs.get("dataset")}):
                ensure_dataset(name, progress=progress)
        bar = tqdm(total=len(runs), initial=skipped, desc="sweep", unit="run", disable=not progress)
        try:
            _submit(todo, workers, scheduler, records, out / RUNS_LOG, bar)
        except KeyboardInterrupt:  # the table of what finished, then stop
            _write_results(out, m, runs, records, skipped, t_start)
            raise
        finally:
            bar.close()
    res = _write_results(out, m, runs, records, skipped, t_start)
    _warn_stale(out, runs)
    return res


def _write_results(
    out: Path,
    m: Manifest,
    runs: list[RunSpec],
    records: dict[tuple[str, str], dict[str, Any]],
    skipped: int,
    t_start: float,
) -> SweepResult:
    """results.csv, results.parquet and the report of the runs with a record, in manifest
    order."""
    ordered = [records[(r.drive, r.setting_id)] for r in runs if (r.drive, r.setting_id) in records]
    table = build_table(ordered, list(m.grid) + sorted({k for s in m.settings for k in s}))
    table.to_csv(out / "results.csv", index=False)
    table.to_parquet(out / "results.parquet", index=False)
    res = SweepResult(ordered, table, out, skipped, time.perf_counter() - t_start)
    write_sweep_report(out, res, m)
    return res


def _submit(
    todo: list[RunSpec],
    workers: int | None,
    scheduler: str | None,
    records: dict[tuple[str, str], dict[str, Any]],
    log_path: Path,
    bar: Any,
) -> None:
    """The runs on the cluster; each record appended to the log as it arrives."""
    from dask.distributed import as_completed

    with _client(workers, scheduler, len(todo)) as client, log_path.open("a") as logf:
        specs = {f"fgnss-run-{r.drive}-{r.setting_id}-{time.time_ns()}": r for r in todo}
        futures = client.map(run_one, [asdict(r) for r in specs.values()], key=list(specs))
        by_key = {f.key: specs[k] for f, k in zip(futures, specs, strict=True)}
        for fut in as_completed(futures):
            spec = by_key[fut.key]
            try:
                rec = fut.result()
            except Exception as err:  # the worker died (killed, out of memory)
                rec = {
                    "drive": spec.drive, "setting_id": spec.setting_id, "swept": spec.swept,
                    "methods": spec.methods, "out_dir": spec.out_dir, "status": "failed",
                    "error": f"{type(err).__name__}: {err}", "metrics": {}, "n_fixes": {},
                    "n_epochs": 0, "warnings": [], "wall_s": float("nan"),
                }  # fmt: skip
            records[(spec.drive, spec.setting_id)] = rec
            logf.write(json.dumps(rec, default=str) + "\n")
            logf.flush()
            bar.set_postfix_str(f"{spec.drive}/{spec.setting_id}: {rec['status']}")
            bar.update()
            fut.release()


def _warn_stale(out: Path, runs: list[RunSpec]) -> None:
    """Run folders in DIR from an earlier manifest are left alone, and named."""
    current = {Path(r.out_dir).resolve() for r in runs}
    stale = [
        p.parent for p in sorted(out.glob(f"*/*/{RUN_MARKER}")) if p.parent.resolve() not in current
    ]
    if stale:
        names = ", ".join(str(p.relative_to(out)) for p in stale[:5])
        more = f" and {len(stale) - 5} more" if len(stale) > 5 else ""
        log.warning(
            "%d run folder(s) in %s are not in this manifest (not in results.csv): %s%s",
            len(stale), out, names, more,
        )  # fmt: skip


def check_sweep_args(workers: int | None, scheduler: str | None) -> None:
    if workers is not None and scheduler is not None:
        raise FgnssError(
            "give --workers (a local cluster) or --scheduler (a running one), not both"
        )
    if workers is not None and workers < 1:
        raise FgnssError("--workers must be at least 1")
