"""A content-addressed cache of controller designs on disk, shared by every run of a user.

An entry is one ``.npz`` file of arrays named by the SHA-256 of everything the design
depends on: the caller's parameters (axis parameters, Ts, weights, discretisation, gain
kind), the source of the modules that compute it, and the versions of the numerical
libraries it calls.  Changing any of them misses the cache; a hit returns the arrays
bit for bit as computed.  Entries are written to a temporary file in the cache
directory and renamed into place (atomic on POSIX and Windows), so concurrent runs
never read half an entry; an unreadable or inconsistent entry is ignored and rewritten.
A process keeps the entries it used last and reads one again only if its file changed;
the arrays it hands out are shared: read only.

Where: ``$SERVOHIL_CACHE_DIR`` if set, else the user's cache directory
(``platformdirs.user_cache_dir("servohil")``).  `disable` (the commands' ``--no-cache``)
neither reads nor writes.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import sys
import tempfile
import zipfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

CACHE_ENV = "SERVOHIL_CACHE_DIR"
FORMAT = 1
_KEY = "__key__"

_enabled = True


def disable() -> None:
    """Neither read nor write the cache in this process (``--no-cache``)."""
    set_enabled(False)


def set_enabled(flag: bool) -> bool:
    """Use the cache (or not) from now on in this process; returns what was in force."""
    global _enabled
    previous, _enabled = _enabled, flag
    return previous


def directory() -> Path:
    """The cache directory (not created here)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("servohil", appauthor=False))


def _package_version(name: str) -> bytes:
    """A package's version file, found without importing it (importlib.metadata is slow)."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        return b"absent"
    version = Path(spec.origin).with_name("version.py")
    return version.read_bytes() if version.is_file() else spec.origin.encode()


@functools.cache
def code_version(modules: tuple[str, ...],
                 packages: tuple[str, ...] = ("numpy", "scipy", "numba")) -> bytes:
    """Source of ``modules`` and the versions of ``packages``: what a design's bits depend on."""
    h = hashlib.sha256(f"format {FORMAT}; python {sys.version}".encode())
    for name in modules:
        module = sys.modules[name]
        h.update(name.encode() + b"\0" + Path(module.__file__ or "").read_bytes())
    for name in packages:
        h.update(name.encode() + b"\0" + _package_version(name))
    return h.digest()


def digest(parts: Iterable) -> str:
    """SHA-256 of a sequence of arrays, numbers, strings and bytes, each typed and delimited."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(f"a{part.dtype.str}{part.shape}".encode())
            h.update(np.ascontiguousarray(part).tobytes())
        elif isinstance(part, bool | int):
            h.update(f"i{int(part)}".encode())
        elif isinstance(part, float):
            h.update(f"f{part.hex()}".encode())
        elif isinstance(part, str):
            h.update(b"s" + part.encode() + b"\0")
        elif isinstance(part, bytes):
            h.update(b"b%d:" % len(part) + part)
        else:
            raise TypeError(f"cannot key a design on {type(part).__name__}")
        h.update(b";")
    return h.hexdigest()


def _read(path: Path, key: str, names: frozenset[str]) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if set(z.files) != names | {_KEY} or str(z[_KEY]) != key:
                return None
            return {name: z[name] for name in names}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def _write(path: Path, key: str, arrays: dict[str, np.ndarray]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".tmp")
    except OSError:
        return  # an unwritable cache only costs the next run the design again
    try:
        with os.fdopen(fd, "wb") as f:
            entries: dict[str, Any] = {**arrays, _KEY: np.array(key)}
            np.savez(f, **entries)
        os.replace(tmp, path)
    except OSError:
        Path(tmp).unlink(missing_ok=True)


def cached(kind: str, parts: Iterable, names: frozenset[str],
           compute: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The arrays ``compute()`` returns for these ``parts``, from the cache when there.

    ``kind`` names the entry's files (``kind-<digest>.npz``); ``names`` are the arrays
    an entry must hold (anything else is an inconsistent entry, recomputed).
    """
    if not _enabled:
        return compute()
    key = digest(parts)
    path = directory() / f"{kind}-{key}.npz"
    stamp = _stamp(path)
    seen = _recent.get(str(path))
    hit = seen[1] if seen is not None and stamp is not None and seen[0] == stamp else None
    if hit is None and stamp is not None:
        hit = _read(path, key, names)
    if hit is None:
        hit = compute()
        if set(hit) != names:
            raise ValueError(f"{kind}: computed {sorted(hit)}, expected {sorted(names)}")
        _write(path, key, hit)
        stamp = _stamp(path)
    if stamp is not None:
        _recent[str(path)] = (stamp, hit)
        while len(_recent) > _RECENT:
            _recent.pop(next(iter(_recent)))
    return hit


_recent: dict[str, tuple[tuple[int, int, int], dict[str, np.ndarray]]] = {}  # file -> use
_RECENT = 16


def _stamp(path: Path) -> tuple[int, int, int] | None:
    """What changes when the file is replaced or rewritten (None: no such file)."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns
