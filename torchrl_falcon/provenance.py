"""Where a run's numbers come from: the code's commit and the library versions, saved in its run dir.

``provenance.json`` (next to ``config.yaml``) holds one entry per start of the run (the
first start, then each resume): the commit of the checkout the package was imported from
(``git rev-parse HEAD`` in its source folder; None for an installed wheel), whether that
checkout had uncommitted changes to tracked files, the package and library versions, the
command line and the time. So a report built from run dirs (``scripts/benchmarks.py
--collect``, ``scripts/compare.py``) names the commit that produced each run, not the one
checked out when the report is written.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

PROVENANCE_NAME = "provenance.json"
_SOURCE = Path(__file__).resolve().parent


def source_commit(folder: Path = _SOURCE) -> tuple[str | None, bool]:
    """``(commit, dirty)`` of the git checkout holding ``folder``; ``(None, False)`` outside one."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=folder, check=True, timeout=10).stdout.strip()

    try:
        # the folder's files must be tracked: a wheel installed into a venv inside some
        # checkout (an ignored folder) is not that checkout's code
        git("ls-files", "--error-unmatch", ".")
        head = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None, False
    return head, dirty


def current() -> dict[str, Any]:
    """This process's provenance entry."""
    import numpy
    import tensordict
    import torch
    import torchrl

    import torchrl_falcon

    head, dirty = source_commit()
    versions = {"torchrl_falcon": torchrl_falcon.__version__, "torch": torch.__version__, "torchrl": torchrl.__version__,
                "tensordict": tensordict.__version__, "numpy": numpy.__version__, "python": platform.python_version()}
    numba = sys.modules.get("numba")
    if numba is not None:  # the numba backends are in use: the version they run on
        versions["numba"] = numba.__version__
    else:  # a torch-backend run: the installed version, without importing numba (~0.1-0.2 s)
        from importlib import metadata

        with contextlib.suppress(metadata.PackageNotFoundError):
            versions["numba"] = metadata.version("numba")
    return {
        "commit": head,
        "dirty": dirty,
        "versions": versions,
        "argv": list(sys.argv),
        "time": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def record(run_dir: Path) -> dict[str, Any]:
    """Append this process's entry to ``run_dir/provenance.json`` (created on the first start)."""
    path = Path(run_dir) / PROVENANCE_NAME
    entries = read(run_dir)
    entry = current()
    entries.append(entry)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(entries, indent=1) + "\n")
    tmp.replace(path)  # atomic: a crash never leaves half a file
    return entry


def read(run_dir: Path) -> list[dict[str, Any]]:
    """The entries of ``run_dir/provenance.json`` (empty when the run predates the file)."""
    path = Path(run_dir) / PROVENANCE_NAME
    if not path.exists():
        return []
    try:
        entries = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); delete it or restore it from a backup") from e
    if not isinstance(entries, list):
        raise ValueError(f"{path} must hold a list of entries, got {type(entries).__name__}; delete it to start a new one")
    return entries


def run_commit(run_dir: Path) -> str | None:
    """The short commit that started the run (``"abc1234 (with uncommitted changes)"``), None if not recorded."""
    entries = read(run_dir)
    if not entries or not entries[0].get("commit"):
        return None
    first = entries[0]
    return first["commit"][:7] + (" (with uncommitted changes)" if first.get("dirty") else "")
