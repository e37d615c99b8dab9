"""Map a function over many tasks: a local process pool, or a Dask distributed scheduler.

`run_all(fn, tasks)` calls ``fn(task)`` for every task and returns one `Outcome` per
task, in task order, whatever order they finished in.  ``fn`` is a module-level
function (it is pickled by name, and a Dask worker imports it), and a task a picklable
value.  An exception in ``fn`` becomes that task's error text; a worker process that
dies (a crash, the OOM killer) is replaced and the tasks it held are tried again, and a
task that takes a second worker down with it gets the error instead: the sweep always
ends with every task accounted for.

Locally the pool has a process per core (``workers``), started by spawning (no state
forked from a process with threads), each process's BLAS/OpenMP pools at one thread
(`threadlimit`).  With ``scheduler="tcp://HOST:8786"`` the tasks go to that Dask
cluster instead (``pip install 'servohil[dask]'``; the workers need servohil installed).
Any job that fits "one function, many inputs" can use it: the offline runs of
`servohil sweep`, or diagnosing each log of a directory of runs.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import connection, get_context
from typing import Any

from servohil import threadlimit
from servohil.errors import ServohilError

TRIES = 2  # workers a task may take down before it is given up


@dataclass(frozen=True)
class Outcome:
    """What one task gave: ``value`` if it returned, else ``error`` (one line)."""

    index: int
    value: Any = None
    error: str | None = None


def guarded(fn: Callable[[Any], Any], task: Any, cache: bool = True) -> tuple[Any, str | None]:
    """``(fn(task), None)``, or ``(None, error text)``; runs in the worker, the design cache
    on or off for this task only."""
    from servohil.controller import design_cache

    was = design_cache.set_enabled(cache)
    try:
        with threadlimit.limited():
            return fn(task), None
    except Exception as exc:  # the task's failure, reported in its row
        text = " ".join(str(exc).split()) or "no message"
        return None, f"{type(exc).__name__}: {text}"
    finally:
        design_cache.set_enabled(was)


def _worker(conn: connection.Connection) -> None:
    """A local worker: run each (fn, task, cache) it is sent, send back (value, error)."""
    threadlimit.limit_environment()
    while True:
        job = conn.recv()
        if job is None:
            return
        conn.send(guarded(*job))


def run_all(fn: Callable[[Any], Any], tasks: Sequence[Any], *, workers: int | None = None,
            scheduler: str | None = None, cache: bool = True,
            progress: Callable[[int, int], None] | None = None) -> list[Outcome]:
    """``fn`` over ``tasks``: one `Outcome` per task, in task order."""
    if scheduler:
        results = _dask(fn, tasks, scheduler, cache, progress)
    else:
        results = _local(fn, tasks, workers or os.cpu_count() or 1, cache, progress)
    return [results[i] for i in range(len(tasks))]


def _local(fn: Callable[[Any], Any], tasks: Sequence[Any], workers: int, cache: bool,
           progress: Callable[[int, int], None] | None) -> dict[int, Outcome]:
    """A pool of our own: each worker is handed one task at a time, so a worker that dies
    is known to have died of that task (concurrent.futures breaks the whole pool)."""
    ctx = get_context("spawn")
    done: dict[int, Outcome] = {}
    deaths = dict.fromkeys(range(len(tasks)), 0)
    todo = list(range(len(tasks)))[::-1]  # popped from the end: in task order
    procs: dict[Any, Any] = {}  # connection -> its worker process
    busy: dict[Any, int] = {}  # connection -> the task its worker runs
    idle: list[Any] = []

    def start() -> None:
        ours, theirs = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(theirs,), daemon=True)
        proc.start()
        theirs.close()
        procs[ours] = proc
        idle.append(ours)

    def finish(i: int, outcome: Outcome) -> None:
        done[i] = outcome
        if progress:
            progress(len(done), len(tasks))

    for _ in range(min(workers, len(tasks))):
        start()
    try:
        while todo or busy:
            while todo and idle:
                conn = idle.pop()
                i = todo.pop()
                conn.send((fn, tasks[i], cache))
                busy[conn] = i
            ready = set(connection.wait([*busy, *(procs[c].sentinel for c in busy)]))
            for conn in [c for c in busy if c in ready or procs[c].sentinel in ready]:
                i = busy.pop(conn)
                try:
                    value, error = conn.recv()  # a worker that died has sent nothing
                except (EOFError, OSError):
                    proc = procs.pop(conn)
                    proc.join()
                    conn.close()
                    deaths[i] += 1
                    if deaths[i] < TRIES:
                        todo.append(i)
                    else:
                        finish(i, Outcome(i, None, "the worker process died running it "
                                                   f"(exit code {proc.exitcode})"))
                    start()
                    continue
                idle.append(conn)
                finish(i, Outcome(i, value, error))
    finally:
        for conn in procs:
            with contextlib.suppress(OSError):
                conn.send(None)
        for conn, proc in procs.items():
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()
    return done


def _dask(fn: Callable[[Any], Any], tasks: Sequence[Any], scheduler: str, cache: bool,
          progress: Callable[[int, int], None] | None) -> dict[int, Outcome]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ServohilError("--scheduler needs dask.distributed: pip install "
                            "'servohil[dask]'") from None
    try:
        client = Client(scheduler, timeout=30)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ServohilError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
    done: dict[int, Outcome] = {}
    with client:
        futures = {client.submit(guarded, fn, task, cache, pure=False): i
                   for i, task in enumerate(tasks)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                value, error = fut.result()
            except Exception as exc:  # the task never returned: its worker was lost
                value, error = None, f"{type(exc).__name__}: {exc}"
            done[i] = Outcome(i, value, error)
            fut.release()
            if progress:
                progress(len(done), len(tasks))
    return done

