"""Where numba caches this package's compiled kernels: a user cache folder, not the package.

``@numba.njit(cache=True)`` writes its compiled code next to the source by default
(``__pycache__`` inside the installed package, numba's ``InTreeCacheLocator``), which puts
files into ``site-packages`` (or fails over to ``~/.cache/numba`` when that is read-only).
Importing this module (``kernels.py`` and ``envs/fast_dynamics.py`` do it first, before
any decoration: numba picks a function's cache locator when it is decorated) sends the
caches of this package's functions to :func:`cache_dir` instead:

1. ``NUMBA_CACHE_DIR`` set: numba's own rule (``numba.config.CACHE_DIR``) is kept;
2. ``NUMBA_CACHE_LOCATOR_CLASSES`` set: the user's locator list is kept;
3. else ``$XDG_CACHE_HOME/torchrl_falcon/numba`` (``~/.cache/torchrl_falcon/numba``).

Only functions defined in this package's files are redirected (a locator placed first in
numba's list that declines every other file), so the user's own numba functions keep
numba's defaults. Each source folder gets its own subfolder (numba's path hash), so two
installs or checkouts do not overwrite each other's entries. If the folder cannot be
created or written, numba's defaults apply.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["cache_dir", "install", "notice_first_compile"]

_PACKAGE_DIR = Path(__file__).resolve().parent


def cache_dir() -> Path:
    """The folder this package's numba caches go to (see the module doc)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "torchrl_falcon" / "numba"


def _in_package(py_file: str) -> bool:
    try:
        Path(py_file).resolve().relative_to(_PACKAGE_DIR)
    except ValueError:
        return False
    return True


def install() -> bool:
    """Put the package locator first in numba's list (idempotent); False if numba is missing."""
    try:
        from numba.core import caching, config
    except ImportError:
        return False
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    base = getattr(caching, "UserWideCacheLocator", None) or getattr(caching, "_UserWideCacheLocator", None)
    if impl is None or base is None:  # an unknown numba layout: fall back to the global setting
        if not config.CACHE_DIR:
            config.CACHE_DIR = str(cache_dir())
        return True
    if any(getattr(cls, "_torchrl_falcon", False) for cls in impl._locator_classes):
        return True

    class FalconCacheLocator(base):  # type: ignore[misc, valid-type]
        """numba's user-wide locator with this package's cache folder, for this package's files."""

        _torchrl_falcon = True

        def __init__(self, py_func, py_file) -> None:
            super().__init__(py_func, py_file)
            self._cache_path = os.path.join(str(cache_dir()), self.get_suitable_cache_subpath(py_file))

        @classmethod
        def from_function(cls, py_func, py_file):
            if config.CACHE_DIR or not _in_package(py_file):
                return None  # NUMBA_CACHE_DIR (numba's own locator) or not our file: numba decides
            return super().from_function(py_func, py_file)  # None if the folder is not writable

    impl._locator_classes.insert(0, FalconCacheLocator)
    return True


install()


def _source_cached(py_file: str) -> bool:
    """Whether numba's cache folder for ``py_file`` holds an index at least as new as the file
    (numba recompiles a function whose index predates its source)."""
    try:
        from numba.core import caching
    except ImportError:
        return True  # no numba: nothing will compile
    base = getattr(caching, "_CacheLocator", None)
    if base is None or not hasattr(base, "get_suitable_cache_subpath"):
        return True  # an unknown numba layout: say nothing rather than guess
    folder = cache_dir() / base.get_suitable_cache_subpath(py_file)
    try:
        source_mtime = os.stat(py_file).st_mtime
        return any(p.stat().st_mtime >= source_mtime for p in folder.glob(f"{Path(py_file).stem}.*.nbi"))
    except OSError:
        return False


def notice_first_compile(py_file: str, what: str) -> None:
    """One line on stderr before numba compiles ``py_file``'s functions for the first time (a fresh
    install, or an edited source), so a first run that sits still for half a minute says why."""
    if not _source_cached(py_file):
        print(f"torchrl_falcon: compiling {what} once (about 30 s, minutes on a loaded machine); "
              f"later runs load them from {cache_dir()}", file=sys.stderr, flush=True)
