"""Figures drawn in a background process. Importing matplotlib costs more than reading and
solving a drive with the epoch methods (tst2019: ~0.5 s of a 1.3 s `fgnss solve`); within
`background_figures()` one worker process, started at once, imports it while the caller
reads and solves, and `draw` hands it the figures. Without the context (or where no process
can be started) `draw` draws in this process. `wait_figures` returns when every figure handed
over is written, raising the first figure's error."""

from __future__ import annotations

import logging
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fgnss.io.results import note_written

log = logging.getLogger(__name__)
_POOL: list[ProcessPoolExecutor] = []  # the active worker (at most one)
_PENDING: list[Future[None]] = []


def _warm_up(parent_pid: int) -> None:
    """The worker's start: a watch on the caller (`parent_pid`), then matplotlib (Agg)
    before any figure."""
    threading.Thread(target=_exit_with, args=(parent_pid,), daemon=True).start()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot


def _exit_with(parent_pid: int, every_s: float = 0.5) -> None:
    """Ends this process once its parent is gone: a caller killed outright (SIGKILL, the OOM
    killer) cannot stop its worker, which would otherwise wait for figures forever."""
    while os.getppid() == parent_pid:
        time.sleep(every_s)
    os._exit(0)


@contextmanager
def _main_hidden() -> Iterator[None]:
    """Within: a spawned process does not import the caller's `__main__` (multiprocessing
    re-imports it by name or path so that its functions unpickle; the figures are module-level
    functions elsewhere). For `fgnss solve` that import is the whole CLI, ~0.45 s of the
    worker's start, spent while it should be importing matplotlib."""
    main = sys.modules.get("__main__")
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if main and k in main.__dict__}
    try:
        if "__spec__" in saved:
            main.__spec__ = None  # type: ignore[union-attr]
        if "__file__" in saved:
            del main.__file__  # type: ignore[union-attr]
        yield
    finally:
        for k, v in saved.items():
            setattr(main, k, v)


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
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(1, ctx, _warm_up, (os.getpid(),))
        with _main_hidden():
            pool.submit(_ready)  # starts the process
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
            # every figure is written, or (an error, an interrupt) none is wanted any more:
            # the worker's own exit (~0.1 s, matplotlib's teardown) is not awaited; its
            # end is (a terminated process is gone at once), so the pool's queues and their
            # semaphores are released before the CLI's os._exit (else the resource tracker
            # warns of "leaked semaphore objects" after the error message)
            for proc in procs:
                proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)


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
