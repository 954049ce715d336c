"""Where a batch's phantoms run: in this process, in local worker processes, or on a Dask cluster.

Each executor calls ``on_done(job, outcome, error)`` in the parent as each phantom finishes, in
completion order; the parent is the only writer of files.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import re
import signal
import socket
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed

from planner.batch.jobs import safe_name
from planner.batch.worker import ONE_THREAD, plan_phantom
from planner.core import interrupt
from planner.core.errors import ConfigError


def _env_one_thread() -> dict:
    """Set one BLAS/OpenMP thread for worker processes started from now on; returns what to restore."""
    old = {}
    for var in ONE_THREAD:
        old[var] = os.environ.get(var)
        os.environ[var] = "1"
    return old


def _restore_env(old: dict) -> None:
    for var, v in old.items():
        if v is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = v


def run_serial(jobs, on_done):
    for job in jobs:
        try:
            on_done(job, plan_phantom(job), err=None)
        except Exception as e:  # pragma: no cover - plan_phantom catches what it can
            on_done(job, outcome=None, err=e)


PR_SET_PDEATHSIG = 1
"""Linux prctl option: the signal this process gets when its parent ends."""


def _ignore_interrupts(parent_pid: int | None = None) -> None:
    """Worker initializer: Ctrl-C reaches the whole process group; only the parent acts on it (it
    stops the workers), so no worker prints a traceback or interrupts the NLP solver mid-solve.
    A worker ends with its parent however the parent ends (SIGTERM, SIGKILL, a crash): Linux sends
    it SIGTERM then (elsewhere the parent's own stop ends its workers)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: no prctl
        return
    if parent_pid is not None and os.getppid() != parent_pid:  # the parent ended before prctl took effect
        os._exit(0)


def _stop_workers(ex: ProcessPoolExecutor) -> None:
    """Drop the queued phantoms and end the running ones now (their files are not written, so a
    --resume plans them again); shutdown(wait=False) alone would still wait for them at exit."""
    procs = list((getattr(ex, "_processes", None) or {}).values())  # private, but the only handle on them
    for proc in procs:
        proc.terminate()
    ex.shutdown(wait=False, cancel_futures=True)


def run_processes(jobs, workers: int, on_done):
    old = _env_one_thread()
    try:
        # spawn: a clean interpreter per worker (no threads or CasADi state inherited from the parent)
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_ignore_interrupts, initargs=(os.getpid(),))
        try:
            # submit() starts the workers: a stop that cut one start in two would leave a worker the
            # pool does not know, bootstrapping from a parent that is gone (a traceback on the
            # user's terminal). So a stop there is held until every worker has started.
            with interrupt.deferred():
                futs = {ex.submit(plan_phantom, j): j for j in jobs}
            interrupt.check()
            for fut in as_completed(futs):
                try:
                    out, err = fut.result(), None
                except Exception as e:  # a worker died (segfault, out of memory): its phantom gets a row
                    out, err = None, e
                on_done(futs[fut], out, err)
        except BaseException:
            # Ctrl-C or a failing write: stop instead of waiting for every phantom; what was
            # written so far stays valid for --resume.
            _stop_workers(ex)
            raise
        ex.shutdown(wait=True)
    finally:
        _restore_env(old)


def run_dask(jobs, scheduler: str, on_done):
    try:  # Dask is imported only for --scheduler: it costs ~1 s and most batches run locally
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError as e:
        raise ConfigError(f"--scheduler needs Dask distributed ({e}); install it with pip install 'dask[distributed]'") from None

    def unreachable(e: BaseException) -> ConfigError:
        return ConfigError(f"cannot reach the Dask scheduler at {scheduler} ({type(e).__name__}: {e}); start one with "
                           f"'dask scheduler' and workers with 'OMP_NUM_THREADS=1 dask worker {scheduler} --nthreads 1'")

    m = re.fullmatch(r"tcp://([^:/]+):(\d+)/?", scheduler.strip())
    if m:  # a closed port is refused at once; Client() would wait for its whole timeout first
        try:
            socket.create_connection((m.group(1), int(m.group(2))), timeout=5).close()
        except OSError as e:
            raise unreachable(e) from None
    try:
        client = Client(scheduler, timeout=20, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise unreachable(e) from None
    try:
        with client.as_current():
            # pure=False and a fresh key: the same job twice must run twice; one future per phantom.
            run_id = uuid.uuid4().hex[:8]
            futs = {client.submit(plan_phantom, j, pure=False, key=f"espin-batch-{run_id}-{safe_name(j.name)}"): j
                    for j in jobs}
            for fut in dask_completed(list(futs)):
                try:
                    out, err = fut.result(), None
                except Exception as e:
                    out, err = None, e
                on_done(futs[fut], out, err)
    finally:
        client.close()
