"""Figures drawn in a background process. Importing matplotlib costs more than reading and
solving a drive with the epoch methods (tst2019: ~0.5 s of a 1.3 s `fgnss solve`); within
`background_figures()` one worker process, started at once, imports it while the caller
reads and solves, and `draw` hands it the figures. Without the context (or where no process
can be started) `draw` draws in this process. `wait_figures` returns when every figure handed
over is written, raising the first figure's error."""

from __future__ import annotations

import logging
import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fgnss.io.results import note_written

log = logging.getLogger(__name__)
_POOL: list[ProcessPoolExecutor] = []  # the active worker (at most one)
_PENDING: list[Future[None]] = []


def _warm_up() -> None:
    """The worker's start: matplotlib (Agg) and the figure modules, before any figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot


def _ready() -> None:
    """A first job: makes the pool start its process now (it starts them on submit)."""


@contextmanager
def background_figures(enabled: bool = True) -> Iterator[None]:
    """Within: `draw` hands figures to a worker process started here. On leaving, waits for
    them (an error of theirs is raised unless one is already on its way); on an interrupt
    the pending ones are cancelled."""
    if not enabled or _POOL:
        yield
        return
    try:
        pool = ProcessPoolExecutor(1, multiprocessing.get_context("spawn"), _warm_up)
        pool.submit(_ready)
    except (OSError, RuntimeError) as err:  # no processes here (sandbox, limits)
        log.debug("figures drawn in this process: %s", err)
        yield
        return
    _POOL.append(pool)
    done = False
    try:
        yield
        done = True
    finally:
        _POOL.clear()
        try:
            if done:
                wait_figures()
        finally:
            _PENDING.clear()
            procs = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=done, cancel_futures=True)
            if not done:  # an error or an interrupt: no figure of this run is wanted any more
                for proc in procs:
                    proc.terminate()


def draw(plot: Callable[..., None], path: Path, *args: Any, **kwargs: Any) -> None:
    """`plot(path, *args, **kwargs)`, a module-level function writing one figure to `path`:
    in the background worker when one is running, else here. `path` goes into the run
    folder's manifest here (the worker has none)."""
    note_written(path)
    if not _POOL:
        plot(path, *args, **kwargs)
        return
    _PENDING.append(_POOL[0].submit(plot, path, *args, **kwargs))


def wait_figures() -> None:
    """Block until every figure handed to the worker is written; the first error raised."""
    pending = list(_PENDING)
    _PENDING.clear()
    for f in pending:
        f.result()
