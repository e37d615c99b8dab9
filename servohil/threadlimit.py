"""One thread for the BLAS and OpenMP pools of every servohil process, unless the user asks.

A servohil process does small linear algebra (3×3 solves in the observer design, 2×2
products in planning) next to loops that want a core each: a BLAS pool per process,
each as wide as the machine, only spins against the other process of a run and
everything else on the machine.  So the command-line entry points call
`limit_environment` before numpy is first imported (the variables are read when a
library loads; the children `servohil run` starts inherit them), and library code that
may run where that did not happen (a sweep's workers, the design) wraps its work in
`limited` (threadpoolctl, for the pools already loaded).

The user's word wins: a pool variable already set (``OPENBLAS_NUM_THREADS``,
``OMP_NUM_THREADS``, …) is left alone, and ``SERVOHIL_THREADS=N`` gives every pool N
threads.  This module imports nothing heavy; threadpoolctl is loaded when used.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, MutableMapping

THREADS_ENV = "SERVOHIL_THREADS"
POOL_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                  "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def threads(environ: MutableMapping[str, str] = os.environ) -> int:
    """The pool size servohil asks for: ``$SERVOHIL_THREADS`` if a positive integer, else 1."""
    try:
        n = int(environ.get(THREADS_ENV, "1"))
    except ValueError:
        return 1
    return n if n > 0 else 1


def limit_environment(environ: MutableMapping[str, str] = os.environ) -> None:
    """Set every pool variable the user did not set to `threads` (before numpy loads)."""
    n = str(threads(environ))
    for name in POOL_VARIABLES:
        environ.setdefault(name, n)


@contextlib.contextmanager
def limited() -> Iterator[None]:
    """The loaded pools held to `threads` within the block, unless the environment sized them."""
    if any(name in os.environ for name in POOL_VARIABLES):
        yield  # `limit_environment` or the user already decided
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=threads()):
        yield


def report() -> list[dict]:
    """The thread pools loaded in this process and their sizes, for a run's summary."""
    from threadpoolctl import threadpool_info

    return [{"library": os.path.basename(p.get("filepath") or ""), "api": p.get("internal_api"),
             "threads": p.get("num_threads")} for p in threadpool_info()]
