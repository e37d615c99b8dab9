"""numba for servohil's kernels, without loading scipy.linalg: kernel modules import
`njit` from here.

At a process's first kernel call numba sets up its CPU target, and with it probes for a
BLAS by importing ``scipy.linalg.cython_blas``; that import runs the whole scipy.linalg
package (the largest part of a short command's start-up), though no servohil kernel
calls BLAS.  On import this module loads that one extension module under its own name
first, so that numba's probe finds it and passes as it would have; whatever imports
scipy.linalg later gets that same module.  Where it cannot (another scipy layout), it
leaves everything as it was and numba imports scipy.linalg itself.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

from numba import njit

__all__ = ["njit", "njit_no_refcount"]

F = TypeVar("F", bound=Callable[..., Any])


def njit_no_refcount(**options: Any) -> Callable[[F], F]:
    """`njit` for a kernel that allocates nothing: without numba's reference counting
    (its ``_nrt`` option, an underscore one), which spares the atomic count updates of
    every array argument of every call."""
    options["_nrt"] = False  # not in numba's typed signature: passed as a plain option
    return cast(Callable[[F], F], njit(**options))


_BLAS = "scipy.linalg.cython_blas"


def preload_blas() -> bool:
    """Load ``scipy.linalg.cython_blas`` without the scipy.linalg package; whether it is
    loaded (by this or anything before)."""
    if _BLAS in sys.modules:
        return True
    try:
        scipy = importlib.util.find_spec("scipy")
        if scipy is None or not scipy.submodule_search_locations:
            return False
        folder = Path(next(iter(scipy.submodule_search_locations))) / "linalg"
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = folder / f"cython_blas{suffix}"
            if path.is_file():
                break
        else:
            return False
        import scipy as _scipy  # noqa: F401 - the package the extension belongs to

        loader = importlib.machinery.ExtensionFileLoader(_BLAS, str(path))
        spec = importlib.util.spec_from_file_location(_BLAS, path, loader=loader)
        if spec is None:
            return False
        module = importlib.util.module_from_spec(spec)
        loader.exec_module(module)
    except Exception:  # any surprise: numba's own import does it the slow way
        return False
    sys.modules[_BLAS] = module
    return True


preload_blas()
