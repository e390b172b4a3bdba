"""Result writers: `<method>.csv`, `<method>.pos` (RTKLIB layout), `satellites.csv`,
`metrics.json`, `config.yaml`. Files are written to a temporary name and renamed, so an
interrupted run never leaves a half-written file."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import numpy.typing as npt

from fgnss import __version__
from fgnss.errors import OutputError
from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation
from fgnss.gnss.time import from_week_tow, ns_to_datetime

SOLUTION_COLUMNS = (
    "gps_week",
    "tow_s",
    "x_ecef_m",
    "y_ecef_m",
    "z_ecef_m",
    "lat_deg",
    "lon_deg",
    "h_m",
    "n_sats",
    "n_excluded",
    "hdop",
    "status",
)


def printable(text: str) -> str:
    """`text` with control characters written as visible escapes (\\x07): safe in file
    headers, XML and one-line messages."""
    return "".join(c if c >= " " or c == "\t" else f"\\x{ord(c):02x}" for c in str(text))


@contextmanager
def atomic_write(path: Path) -> Iterator[IO[str]]:
    """Write `path` through a temporary file renamed on success. A failed write (full
    disk, file-size limit, no permission, a name too long) is an OutputError naming the
    file, and leaves neither the temporary file nor a half-written one."""
    with _atomic(path, "w") as f:
        yield f


@contextmanager
def atomic_write_bytes(path: Path) -> Iterator[IO[bytes]]:
    """`atomic_write` for a binary file."""
    with _atomic(path, "wb") as f:
        yield f


@contextmanager
def _atomic(path: Path, mode: str) -> Iterator[IO[Any]]:
    tmp = path.with_name(path.name + ".part")
    note_written(path)
    try:
        with open(tmp, mode, newline=None if "b" in mode else "\n") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(path, f"cannot write: {err.strerror or err}") from err
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_figure(fig: Any, path: Path) -> None:
    """matplotlib's savefig through a temporary file, noted in the run folder's manifest."""
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    note_written(path)
    try:
        fig.savefig(tmp)
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(path, f"cannot write: {err.strerror or err}") from err


def text_rows(fmt: str, *columns: npt.ArrayLike | list[Any]) -> str:
    """Lines of text, one `fmt % row` per row of `columns` (numpy columns as Python numbers;
    one formatting call a row, 5-10x faster than formatting field by field)."""
    lists = [c if isinstance(c, list) else np.asarray(c).tolist() for c in columns]
    return "".join(map(fmt.__mod__, zip(*lists, strict=True)))


def finite_or_nan(v: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Floats with infinities as NaN (written "nan")."""
    a = np.asarray(v, dtype=np.float64)
    return np.where(np.isfinite(a), a, np.nan)


def write_solution_csv(
    path: Path,
    week: npt.ArrayLike,
    tow_s: npt.ArrayLike,
    x_ecef_m: npt.NDArray[np.float64],
    n_sats: npt.ArrayLike,
    n_excluded: npt.ArrayLike,
    hdop: npt.ArrayLike,
    status: npt.ArrayLike,
) -> None:
    """One row per input epoch, failures included (NaN coordinates, status says why)."""
    llh = ecef_to_geodetic(np.where(np.isfinite(x_ecef_m), x_ecef_m, 0.0))
    llh[~np.all(np.isfinite(x_ecef_m), axis=1)] = np.nan
    x, llh = finite_or_nan(x_ecef_m), finite_or_nan(llh)
    as_int = [np.asarray(a).astype(np.int64) for a in (week, n_sats, n_excluded)]
    with atomic_write(path) as f:
        f.write(",".join(SOLUTION_COLUMNS) + "\n")
        f.write(
            text_rows(
                "%d,%.3f,%.4f,%.4f,%.4f,%.9f,%.9f,%.4f,%d,%d,%.2f,%s\n",
                as_int[0],
                np.asarray(tow_s, dtype=np.float64),
                x[:, 0],
                x[:, 1],
                x[:, 2],
                llh[:, 0],
                llh[:, 1],
                llh[:, 2],
                as_int[1],
                as_int[2],
                finite_or_nan(hdop),
                np.asarray(status).astype(str),
            )
        )


@dataclass
class PosHeader:
    """What RTKLIB's .pos header says about the run (RTKPLOT and scripts read it)."""

    elevation_mask_deg: float | None = None
    iono: str = ""  # "Broadcast" | "OFF"
    tropo: str = ""  # "Saastamoinen" | "OFF"
    systems: tuple[str, ...] = ()  # RINEX letters


_NAVSYS = {"G": "GPS", "R": "GLONASS", "E": "Galileo", "J": "QZSS", "C": "BDS"}


def _rtk_time(week: int, tow_s: float) -> str:
    t = int(from_week_tow(np.array([week]), np.array([tow_s]))[0])
    d = ns_to_datetime(t)
    return (
        f"{d:%Y/%m/%d %H:%M:}{d.second + d.microsecond * 1e-6:04.1f} GPST (week{week} {tow_s:.1f}s)"
    )


def write_pos(
    path: Path,
    week: npt.ArrayLike,
    tow_s: npt.ArrayLike,
    x_ecef_m: npt.NDArray[np.float64],
    cov_ecef_m2: npt.NDArray[np.float64],
    n_sats: npt.ArrayLike,
    method: str,
    inputs: list[str],
    status: npt.ArrayLike | None = None,
    header: PosHeader | None = None,
) -> None:
    """RTKLIB .pos (lat/lon/height, GPST week/TOW) of the epochs with coordinates: Q = 5
    (single) for fixes, 7 (dead reckoning) for epochs the motion model bridged; RTKLIB's
    header lines (inputs, obs start/end, elevation mask, ionosphere/troposphere options,
    navigation systems)."""
    good = np.all(np.isfinite(x_ecef_m), axis=1)
    llh = ecef_to_geodetic(np.where(good[:, None], x_ecef_m, 0.0))
    rot = enu_rotation(llh[:, 0], llh[:, 1])
    cov = np.where(np.isfinite(cov_ecef_m2), cov_ecef_m2, 0.0)
    q = np.einsum("nij,njk,nlk->nil", rot, cov, rot)  # ENU covariance
    wk, tw, ns = np.asarray(week), np.asarray(tow_s), np.asarray(n_sats)
    st = np.full(len(wk), "ok") if status is None else np.asarray(status)
    quality = np.where(st == "bridged", 7, 5)
    h = header or PosHeader()
    with atomic_write(path) as f:
        f.write(f"% program   : fgnss {__version__} ({printable(method)})\n")
        for p in inputs:
            f.write(f"% inp file  : {printable(p)}\n")
        if len(wk):
            f.write(f"% obs start : {_rtk_time(int(wk[0]), float(tw[0]))}\n")
            f.write(f"% obs end   : {_rtk_time(int(wk[-1]), float(tw[-1]))}\n")
        f.write("% pos mode  : Single\n")
        if h.elevation_mask_deg is not None:
            f.write(f"% elev mask : {h.elevation_mask_deg:.1f} deg\n")
        if h.iono:
            f.write(f"% ionos opt : {h.iono}\n")
        if h.tropo:
            f.write(f"% tropo opt : {h.tropo}\n")
        f.write("% ephemeris : Broadcast\n")
        if h.systems:
            f.write(f"% navi sys  : {' '.join(_NAVSYS[s] for s in 'GRECJ' if s in h.systems)}\n")
        f.write(
            "%\n% (lat/lon/height=WGS84/ellipsoidal,Q=1:fix,2:float,3:sbas,4:dgps,5:single,"
            "6:ppp,7:dr,ns=# of satellites)\n"
        )
        f.write(
            "%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   "
            "sdn(m)   sde(m)   sdu(m)  sdne(m)  sdeu(m)  sdun(m) age(s)  ratio\n"
        )
        i = np.flatnonzero(good)
        sd = np.sqrt(np.maximum(np.diagonal(q[i], axis1=1, axis2=2), 0.0))
        off = np.stack([q[i, 1, 0], q[i, 0, 2], q[i, 2, 1]], axis=1)
        sgn = np.sign(off) * np.sqrt(np.abs(off))
        f.write(
            text_rows(
                "%4d %11.3f   %14.9f %14.9f %10.4f   %d %3d "
                "%8.4f %8.4f %8.4f %8.4f %8.4f %8.4f   0.00    0.0\n",
                wk[i].astype(np.int64),
                tw[i].astype(np.float64),
                llh[i, 0],
                llh[i, 1],
                llh[i, 2],
                quality[i],
                ns[i].astype(np.int64),
                sd[:, 1],
                sd[:, 0],
                sd[:, 2],
                sgn[:, 0],
                sgn[:, 1],
                sgn[:, 2],
            )
        )


RUN_MARKER = ".fgnss-run"  # "fgnss <version> <state> <time>", then one line per file written
DRIVE_MARKER = ".fgnss-drive"  # the same, in a folder of inputs `fgnss simulate` wrote
RUN_LOCK = ".fgnss-lock"  # the pid of the run writing into the folder
RUN_INCOMPLETE = "RUN_INCOMPLETE.txt"  # present until the run has finished
_ACTIVE: list[RunFolder] = []  # the run folders being written, innermost last
FolderKind = Literal["run", "drive"]
_KINDS: dict[FolderKind, str] = {"run": RUN_MARKER, "drive": DRIVE_MARKER}


class RunFolder:
    """An output folder holding exactly one run.

    `start()` refuses a folder of someone else's files (unless `force`), a folder another
    live run holds (lock), a folder of the other kind (a solve's outputs never go among a
    simulated drive's files, nor a drive among a solve's), and a folder that is, holds or lies
    in a folder given as one of the run's `inputs`; it removes every file the previous run into
    it wrote (its manifest, kept line by line, so also after a kill -9), and marks the run
    incomplete; every file written through `atomic_write`/`save_figure` below it is noted in
    the manifest; `finish()` marks it complete (or failed) and releases the lock. `kind` is
    "run" (fgnss outputs) or "drive" (`fgnss simulate`'s files: inputs of later runs).
    """

    def __init__(
        self, out: Path, force: bool = False, inputs: Sequence[Path] = (), kind: FolderKind = "run"
    ) -> None:
        self.out = out
        self.force = force
        self.inputs = list(inputs)
        self.marker = _KINDS[kind]
        self.kind = kind
        self.started = False

    def check(self) -> None:
        """Whether the folder may be used (no side effect)."""
        out = self.out
        try:
            # a solve reads every input before it starts: a previous run's output (its
            # config.yaml) may be one; a drive's --nav is read after the folder is emptied
            mine = self._previous() if self.kind == "run" else set()
            check_apart(out, [p for p in self.inputs if p.resolve() not in mine])
            if out.exists() and not out.is_dir():
                raise OutputError(out, "output path exists and is not a folder")
            if out.is_dir():
                self._check_lock()
                if self.kind == "run" and ((out / DRIVE_MARKER).exists() or (
                    (out / "scene.json").exists())):  # fmt: skip  # (drives before the marker)
                    raise OutputError(
                        out, "output folder holds a drive fgnss simulate wrote (the inputs of "
                        "runs); choose another --out (--force does not write among inputs)",
                    )  # fmt: skip
                if self.kind == "drive" and (out / RUN_MARKER).exists():
                    raise OutputError(
                        out, "output folder holds a fgnss run's outputs; choose another --out",
                    )  # fmt: skip
                own = (out / self.marker).exists()
                if not self.force and not own and any(out.iterdir()):
                    raise OutputError(
                        out,
                        "output folder already exists and holds files fgnss did not write; "
                        "choose a new --out or pass --force to write into it",
                    )
        except OSError as err:
            raise OutputError(out, f"cannot use as output folder: {err.strerror or err}") from err

    def _previous(self) -> set[Path]:
        """The files the previous run of this kind into the folder wrote (its manifest)."""
        marker = self.out / self.marker
        if not marker.is_file():
            return set()
        names = marker.read_text(errors="replace").splitlines()[1:]
        return {(self.out / n).resolve() for n in names if n}

    def _check_lock(self) -> None:
        lock = self.out / RUN_LOCK
        if not lock.exists():
            return
        try:
            pid = int(lock.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return  # unreadable: stale
        if pid != os.getpid() and _alive(pid):
            raise OutputError(self.out, f"output folder is in use by another fgnss run (pid {pid})")

    def start(self) -> RunFolder:
        self.check()
        out = self.out
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / RUN_LOCK).write_text(f"{os.getpid()}\n")
            self._remove_previous()
            (out / RUN_INCOMPLETE).write_text(
                "This fgnss run has not finished (or was cut short): the files here are partial.\n"
            )
            (out / self.marker).write_text(f"fgnss {__version__} running {_now()}\n")
        except OSError as err:
            why = err.strerror or str(err)
            raise OutputError(out, f"cannot create the output folder: {why}") from err
        self.started = True
        _ACTIVE.append(self)
        return self

    def _remove_previous(self) -> None:
        root = self.out.resolve()
        previous = self._previous()
        for p in previous:
            if root in p.parents and p.is_file():  # never outside the folder
                p.unlink()
        for d in sorted({p.parent for p in previous}, key=lambda x: -len(x.parts)):
            if d != root and root in d.parents and d.is_dir() and not any(d.iterdir()):
                d.rmdir()

    def note(self, path: Path) -> None:
        try:
            rel = path.resolve().relative_to(self.out.resolve())
        except ValueError:
            return
        with (self.out / self.marker).open("a") as f:
            f.write(f"{rel.as_posix()}\n")
            f.flush()

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: Any
    ) -> None:
        if kind is None:
            self.finish(True)
        else:
            self.finish(False, "interrupted" if kind is KeyboardInterrupt else str(err))

    def finish(self, ok: bool, why: str = "") -> None:
        if not self.started:
            return
        self.started = False
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        try:
            marker = self.out / self.marker
            lines = marker.read_text().splitlines() if marker.exists() else [""]
            state = "complete" if ok else f"failed: {why}"[:200]
            lines[0] = f"fgnss {__version__} {state} {_now()}"
            marker.write_text("\n".join(dict.fromkeys(lines)) + "\n")
            if ok:
                (self.out / RUN_INCOMPLETE).unlink(missing_ok=True)
            (self.out / RUN_LOCK).unlink(missing_ok=True)
        except OSError:
            pass  # the run's own error is the one to report


def note_written(path: Path) -> None:
    """Record `path` in the manifest of the innermost run folder that contains it."""
    for rf in reversed(_ACTIVE):
        if rf.out.resolve() in path.resolve().parents:
            rf.note(path)
            return


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _now() -> str:
    import datetime as dt

    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def prepare_out_dir(
    out: Path, force: bool = False, inputs: Sequence[Path] = (), kind: FolderKind = "run"
) -> RunFolder:
    """Start a run in `out` (see RunFolder); call `.finish()` when the run ends."""
    return RunFolder(out, force, inputs, kind).start()


def check_apart(out: Path, inputs: Sequence[Path]) -> None:
    """Raise OutputError if the output folder `out` is one of `inputs`, holds one (at any
    depth: a run there could write over it or remove it), or lies inside an input folder
    (a PCD folder is read by listing). A subfolder of an input file's folder is fine."""
    o = out.resolve()
    for p in inputs:
        r = p.resolve()
        if r == o:
            raise OutputError(out, f"output folder is an input of this run ({p})")
        if o in r.parents:
            raise OutputError(
                out,
                f"output folder holds an input of this run ({p}); fgnss never writes among "
                "its inputs: choose another --out (a new folder, or one beside the inputs)",
            )
        if r.is_dir() and r in o.parents:
            raise OutputError(out, f"output folder lies inside the input folder {p}")


def write_json(path: Path, data: dict[str, Any]) -> None:
    with atomic_write(path) as f:
        json.dump(data, f, indent=2, allow_nan=False, default=_json_default)
        f.write("\n")


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_text(path: Path, text: str) -> None:
    with atomic_write(path) as f:
        f.write(text)
