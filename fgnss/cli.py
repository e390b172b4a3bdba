"""The `fgnss` command line (typer). Library errors become one-line messages, exit code 2."""

from __future__ import annotations

import functools
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from fgnss import __version__
from fgnss.errors import FgnssError
from fgnss.sim.scenario import PRESETS

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table

    from fgnss.methods import SolveResult

# plain (click) help and usage errors: rich's formatting costs 0.15 s on every `--help`
HELP = (
    "fgnss: factor-graph GNSS positioning for urban canyons, with LiDAR NLOS gating. "
    "Run `fgnss COMMAND --help` for a command's options; docs/ has the details."
)
app = typer.Typer(add_completion=False, no_args_is_help=True, help=HELP, rich_markup_mode=None)


@functools.cache
def _console(stderr: bool) -> Console:
    """The rich console for tables and messages, made on first use (rich costs 40 ms)."""
    from rich.console import Console

    if stderr:
        return Console(stderr=True)
    return Console(width=None if sys.stdout.isatty() else 132)


def _print(*args: Any) -> None:
    """Text as it is (print); rich objects (tables) through rich."""
    if all(isinstance(a, str) for a in args):
        print(*args, flush=True)
    else:
        _console(False).print(*args)


DATASETS = Path(__file__).resolve().parent.parent / "datasets"


def _fail(err: Exception) -> None:
    """One line on stderr, exit code 2."""
    typer.echo(f"error: {err}", err=True)
    raise typer.Exit(2) from err


def _version(value: bool) -> None:
    if value:
        print(f"fgnss {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show version.")
    ] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log warnings in full.")] = False,
) -> None:
    """fgnss: factor-graph GNSS positioning for urban canyons."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )
    for h in logging.getLogger().handlers:
        h.addFilter(_OnceFilter())


class _OnceFilter(logging.Filter):
    """Each distinct warning once per run (the same message from several methods or files)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if msg in self.seen:
            return False
        self.seen.add(msg)
        return True


def metrics_table(title: str, metrics: dict[str, dict[str, Any]]) -> Table:
    """The paper's table (MAE, Std, RMSE, % < 5 m, % < 10 m, % > 15 m) plus availability;
    compact headers so that it reads at 80 columns."""
    from rich.table import Table

    t = Table(title=title, caption="m; % of epochs with truth; excl = mean satellites excluded",
              padding=(0, 1), collapse_padding=True)  # fmt: skip
    for col in ("method", "MAE", "Std", "RMSE", "RMS H", "RMS V", "<5m", "<10m", ">15m", "avail",
                "excl"):  # fmt: skip
        t.add_column(col, justify="right", no_wrap=True)

    def f(v: Any, spec: str = ".2f") -> str:
        return "-" if v is None else format(v, spec)

    for m, d in metrics.items():
        t.add_row(
            m,
            f(d["mae_3d_m"]),
            f(d["std_3d_m"]),
            f(d["rmse_3d_m"]),
            f(d["rmse_h_m"]),
            f(d["rmse_v_m"]),
            f(d["pct_3d_lt_5m"], ".1f"),
            f(d["pct_3d_lt_10m"], ".1f"),
            f(d["pct_3d_gt_15m"], ".1f"),
            f(d["availability"] * 100 if d["availability"] is not None else None, ".1f"),
            f(d["mean_excluded"], ".2f"),
        )
    return t


def _satellite_name(text: str) -> str:
    """'g5' -> 'G05'; anything that is not a system letter and a PRN is an error."""
    import re

    m = re.fullmatch(r"\s*([GRECJgrecj])\s*0*([1-9][0-9]?)\s*", text)
    if m is None:
        raise FgnssError(
            f"--exclude {text.strip()[:20]!r}: not a satellite (a RINEX letter G R E C J and a "
            "PRN, e.g. G05,C06)"
        )
    return f"{m.group(1).upper()}{int(m.group(2)):02d}"


def _truth(truth: Path | None, truth_ecef: str | None, truth_llh: str | None) -> Any:
    from fgnss.io.truth import parse_triplet, read_truth, static_truth_ecef, static_truth_llh

    given = [x for x in (truth, truth_ecef, truth_llh) if x is not None]
    if len(given) > 1:
        raise FgnssError("give only one of --truth, --truth-ecef, --truth-llh")
    if truth is not None:
        return read_truth(truth)
    if truth_ecef is not None:
        x, y, z = parse_triplet(truth_ecef, "--truth-ecef")
        return static_truth_ecef((x, y, z))
    if truth_llh is not None:
        return static_truth_llh(parse_triplet(truth_llh, "--truth-llh"))
    return None


@app.command()
def solve(
    obs: Annotated[Path, typer.Option("--obs", help="RINEX 2.11/3.x observation file.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    nav: Annotated[
        list[Path] | None, typer.Option("--nav", help="RINEX nav file (repeatable).")
    ] = None,
    truth: Annotated[Path | None, typer.Option("--truth", help="Truth file.")] = None,
    truth_ecef: Annotated[str | None, typer.Option("--truth-ecef", help="X,Y,Z (m).")] = None,
    truth_llh: Annotated[str | None, typer.Option("--truth-llh", help="LAT,LON[,H].")] = None,
    exclude: Annotated[
        str | None, typer.Option("--exclude", help="Satellites, e.g. G23,C07.")
    ] = None,
    config: Annotated[
        str | None, typer.Option("--config", help="YAML file or preset name.")
    ] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="key=value (YAML value).")] = None,
    methods: Annotated[
        str | None, typer.Option("--methods", help="Comma-separated methods.")
    ] = None,
    rtklib_pos: Annotated[
        Path | None,
        typer.Option("--rtklib-pos", help="Also score on the epochs of this RTKLIB .pos."),
    ] = None,
    bag: Annotated[Path | None, typer.Option("--bag", help="ROS1 .bag or ROS2 bag folder.")] = None,
    lidar_topic: Annotated[str, typer.Option("--lidar-topic")] = "/velodyne_points",
    imu_topic: Annotated[str, typer.Option("--imu-topic")] = "/imu/data",
    pcd_dir: Annotated[
        Path | None, typer.Option("--pcd-dir", help="Timestamped .pcd scans.")
    ] = None,
    yaw_csv: Annotated[Path | None, typer.Option("--yaw-csv", help="CSV of yaw.")] = None,
    obstacles: Annotated[
        Path | None,
        typer.Option("--obstacles", help="Static boxes (ENU at the antenna) to gate with."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Write into an --out folder holding other files.")
    ] = False,
) -> None:
    """Position every epoch of a drive with the chosen methods and write the results."""
    from fgnss.config import load_config, resolve_config_path
    from fgnss.pipeline import run_solve

    try:
        sets = list(set_ or [])
        if exclude:
            sats = [_satellite_name(s) for s in exclude.split(",") if s.strip()]
            sets.append(f"gnss.exclude=[{','.join(sats)}]")
        cfg = load_config(config, sets)
        meths = [m.strip() for m in methods.split(",")] if methods else cfg.output.methods
        from fgnss.sources.drive import open_files

        drive = open_files(
            obs, list(nav or []), truth=_truth(truth, truth_ecef, truth_llh), bag=bag,
            lidar_topic=lidar_topic, imu_topic=imu_topic, pcd_dir=pcd_dir, yaw_csv=yaw_csv,
            obstacles=obstacles, rtklib_pos=rtklib_pos,
        )  # fmt: skip
        res = run_solve(
            drive, cfg, meths, out, force=force, progress=sys.stderr.isatty(),
            inputs=[resolve_config_path(config)] if config else [],
        )  # fmt: skip
    except FgnssError as err:
        _fail(err)
    n = res.batch.n_epochs
    solved_any = _print_solved(res)
    if not solved_any:
        _fail(FgnssError(f"no epoch could be solved ({_status_summary(res)}); results in {out}"))
    if res.metrics:
        _print(metrics_table(f"{obs.name} vs truth ({n} epochs)", res.metrics))
    if res.metrics_rtklib_subset:
        _print(metrics_table("on the epochs RTKLIB solves", res.metrics_rtklib_subset))
    _print(f"results in {out}")


def _status_summary(res: SolveResult) -> str:
    from collections import Counter

    c: Counter[str] = Counter()
    for r in res.methods.values():
        c.update(str(s) for s in r.sol.status if s != "ok")
    b = res.batch
    why: Counter[str] = Counter(str(x) for x in b.reason[(b.obs_row >= 0) & ~b.valid])
    text = ", ".join(f"{k}: {v}" for k, v in c.most_common(4)) or "no epochs"
    if why:
        text += "; unused observations: " + ", ".join(f"{k} {v}" for k, v in why.most_common(3))
    return text


def _print_solved(res: SolveResult) -> bool:
    """One line per method: fixes (and flagged fixes by status); whether any was solved."""
    from collections import Counter

    from fgnss.methods import fixes

    n = res.batch.n_epochs
    any_fix = False
    for m, r in res.methods.items():
        fixed = fixes(r.sol)
        any_fix |= bool(fixed.any())
        flagged = Counter(str(s) for s in r.sol.status[fixed] if s != "ok")
        note = "".join(f", {v} {k}" for k, v in flagged.most_common())
        _print(f"{m}: {int(fixed.sum())}/{n} epochs solved{note} ({r.seconds:.2f} s)")
    return any_fix


DEMO_METHODS = ["ls", "ls-ef", "wls-ef", "wls-ef-ne", "fgo", "fgo-ne", "isam2-ne"]


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("out/demo"),
    force: Annotated[
        bool, typer.Option("--force", help="Write into an --out folder holding other files.")
    ] = False,
) -> None:
    """The paper's comparison on the embedded simulated drives (generated on first use):
    every method, the paper's table, and a report folder per drive (report.md/.html)."""
    from fgnss.io.results import prepare_out_dir

    index = ["# fgnss demo", ""]
    try:
        root = prepare_out_dir(out, force)
    except FgnssError as err:
        _fail(err)
    try:
        with root:
            _demo_drives(out, index)
    except FgnssError as err:
        _fail(err)
    _print(f"results and reports in {out}")


def _demo_drives(out: Path, index: list[str]) -> None:
    """Solve each embedded drive into out/<drive> and write the index report."""
    from fgnss.config import load_config
    from fgnss.datasets import DATASETS, ensure_dataset
    from fgnss.eval.report import PAPER_MAE_M
    from fgnss.io.results import write_text
    from fgnss.pipeline import run_solve
    from fgnss.sources.drive import simulated

    for name, spec in ((n, s) for n, s in DATASETS.items() if s.demo):
        cfg = load_config(None, ["gating.detector=bus-ray", *spec.solve_sets])
        d = ensure_dataset(name, progress=sys.stderr.isatty())
        res = run_solve(
            simulated(d, name),
            cfg,
            DEMO_METHODS,
            out / name,
            report_title=f"{name}: {spec.description}",
            paper_mae_m=PAPER_MAE_M.get(name),
            progress=sys.stderr.isatty(),
        )
        _print(metrics_table(f"{name}: {spec.description}", res.metrics))
        index += [f"- [{name}]({name}/report.html): {spec.description}", ""]
    write_text(out / "report.md", "\n".join(index))


@app.command()
def simulate(
    scenario: Annotated[
        str,
        typer.Option("--scenario", help=f"{' | '.join(PRESETS)} | FILE.yaml"),
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    seed: Annotated[int, typer.Option("--seed", help="Random seed (same seed, same files).")] = 0,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Seconds (default: the scenario's).")
    ] = None,
    nav: Annotated[
        list[Path] | None, typer.Option("--nav", help="Real RINEX nav for the constellation.")
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Write into an --out folder holding other files.")
    ] = False,
) -> None:
    """Simulate an urban drive with buses: RINEX + ROS bag + truth + NLOS labels."""
    from fgnss.io.results import prepare_out_dir
    from fgnss.sim.run import simulate as run_sim
    from fgnss.sim.scenario import load_scenario

    try:
        sc = load_scenario(scenario, duration)
        inputs = [*(nav or []), *([Path(scenario)] if Path(scenario).is_file() else [])]
        with prepare_out_dir(out, force, inputs, kind="drive"):  # a folder of inputs
            res = run_sim(sc, seed, out, list(nav) if nav else None, progress=sys.stderr.isatty())
    except FgnssError as err:
        _fail(err)
    _print(
        f"{sc.name}: {res.n_epochs} GNSS epochs, {res.n_scans} scans, {res.n_obs} observations "
        f"({', '.join(f'{k} {v}' for k, v in sorted(res.label_counts.items()))}) "
        f"in {res.seconds:.1f} s -> {out}"
    )


@app.command()
def live(
    obs: Annotated[
        str, typer.Option("--obs", help="tcp://HOST:PORT (u-blox stream), UBX log or RINEX obs.")
    ],
    nav: Annotated[
        list[Path] | None, typer.Option("--nav", help="RINEX nav file (repeatable).")
    ] = None,
    mode: Annotated[str, typer.Option("--mode", help="isam2 | fixed-lag")] = "isam2",
    pace: Annotated[
        float, typer.Option("--pace", help="Replay speed for files (1 = real time, 0 = max).")
    ] = 1.0,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for live-<mode>.csv and .json.")
    ] = None,
    max_epochs: Annotated[
        int | None, typer.Option("--max-epochs", help="Stop after N epochs (N >= 1).")
    ] = None,
    config: Annotated[str | None, typer.Option("--config", help="YAML file or preset.")] = None,
    sets: Annotated[list[str] | None, typer.Option("--set", help="key=value (YAML value).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No line per fix.")] = False,
    bag: Annotated[
        Path | None, typer.Option("--bag", help="Replay a RINEX drive with its ROS bag (gated).")
    ] = None,
    lidar_topic: Annotated[str, typer.Option("--lidar-topic")] = "/velodyne_points",
    imu_topic: Annotated[str, typer.Option("--imu-topic")] = "/imu/data",
) -> None:
    """Online positioning as epochs arrive (iSAM2 or fixed-lag): a live u-blox stream over
    TCP or a file replayed at real-time pace (with --bag: LiDAR detection and the NLOS gate
    per epoch too, i.e. isam2-ne / fixed-lag-ne); one line per fix with its latency."""
    from fgnss.config import load_config
    from fgnss.gating.detectors import detector_of
    from fgnss.live import LivePositioner, run_live
    from fgnss.sources.stream import iter_epochs

    try:
        if max_epochs is not None and max_epochs < 1:
            raise FgnssError(f"--max-epochs {max_epochs}: give 1 or more (or leave it out)")
        cfg = load_config(config, list(sets or []))
        pos = LivePositioner(cfg, mode)
        drive = None
        if bag is not None:
            from fgnss.sources.drive import BagDrive
            from fgnss.sources.stream import check_bag_source

            check_bag_source(obs)
            drive = BagDrive(Path(obs), list(nav or []), bag, lidar_topic, imu_topic)
            drive.validate()
            if detector_of(cfg).label is None:
                raise FgnssError("--bag: set a detector, e.g. --set gating.detector=bus-ray")
        summary = run_live(
            pos,
            iter_epochs(obs, list(nav or []), pace, drive=drive),
            out,
            max_epochs or 0,
            None if quiet else _print,
            name=mode + ("-ne" if drive is not None else ""),
            inputs=[*(nav or []), *([] if "://" in obs else [Path(obs)]), *([bag] if bag else [])],
        )
    except FgnssError as err:
        _fail(err)
    if summary["n_epochs"] == 0:
        _fail(FgnssError(f"{obs}: the stream delivered no epoch (no RXM-RAWX / observations)"))
    lat = summary["latency_ms"]
    _print(
        f"{summary['n_epochs']} epochs, {summary['n_fixes']} fixes; latency per epoch "
        f"median {lat['median']:.1f} ms, p99 {lat['p99']:.1f} ms"
    )


@app.command()
def sweep(
    manifest: Annotated[Path, typer.Argument(help="The sweep manifest (docs/sweep.md).")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the runs and the table.")],
    workers: Annotated[
        int | None, typer.Option("--workers", help="Local worker processes (default: cores).")
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="A running Dask scheduler, e.g. tcp://host:8786."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Write into an --out folder holding other files.")
    ] = False,
) -> None:
    """Solve every drive with every setting of a manifest on Dask (a local cluster, or a
    running one by address): DIR/<drive>/<setting>/, results.csv/.parquet, report.html.
    Finished runs are skipped on a re-run; a failing run is recorded and the rest go on."""
    from fgnss.sweep.runner import check_sweep_args, run_sweep

    try:
        check_sweep_args(workers, scheduler)
        res = run_sweep(manifest, out, workers, scheduler, force, progress=sys.stderr.isatty())
    except FgnssError as err:
        _fail(err)
    failed = [r for r in res.records if r["status"] != "ok"]
    _print(
        f"{len(res.records)} runs ({res.skipped} finished before, {len(failed)} failed) in "
        f"{res.wall_s:.1f} s; table in {out / 'results.csv'}, report in {out / 'report.html'}"
    )
    for r in failed[:10]:
        _print(f"failed: {r['drive']}/{r['setting_id']}: {r['error'][:160]}")
    if failed and len(failed) == len(res.records):
        raise typer.Exit(1)


def main() -> None:
    """The `fgnss` entry point: an unexpected error is one line (the traceback with --debug)."""
    debug = "--debug" in sys.argv[1:]
    if debug:
        sys.argv.remove("--debug")
    try:
        app()  # click handles usage errors and exits itself
    except SystemExit as done:
        _exit(done.code)
    except KeyboardInterrupt:
        _console(True).print("interrupted: files already written are complete")
        sys.exit(130)
    except Exception as err:  # the last resort: never a bare traceback for a user
        if debug:
            raise
        msg = str(err).splitlines()[0][:200] if str(err) else ""
        typer.echo(
            f"error: {type(err).__name__}: {msg} (an fgnss bug or an input it does not know; "
            "rerun with --debug for the traceback)",
            err=True,
        )
        sys.exit(2)


def _exit(code: object) -> None:
    """A command's end without the interpreter's teardown (freeing every module's objects:
    ~0.07 s, 6 % of a `fgnss solve` with wls-ef): every output file is closed and every
    worker joined by then; the streams and the log are flushed here."""
    if code is not None and not isinstance(code, int):  # sys.exit("message")
        print(code, file=sys.stderr)
        code = 1
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (BrokenPipeError, ValueError):  # `fgnss ... | head`, or a closed stream
        pass
    logging.shutdown()
    os._exit(code or 0)


if __name__ == "__main__":
    main()
