"""numba caches go to a user cache folder, never into the (installed) package (torchrl_falcon.numba_cache)."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Prints where numba caches a kernel of each module and a function of a file outside the
# package, then (numba.config.CACHE_DIR set, what NUMBA_CACHE_DIR does) where a new cache of
# the same functions would go: numba picks the locator when a function is decorated.
_WHERE = textwrap.dedent(
    """
    import sys
    import numba
    from numba.core.caching import FunctionCache
    from numba.core.registry import CPUDispatcher
    import torchrl_falcon.kernels as k
    import torchrl_falcon.envs.fast_dynamics as f
    sys.path.insert(0, sys.argv[1])
    import user_mod
    funcs = [next(v for v in vars(mod).values() if isinstance(v, CPUDispatcher)) for mod in (k, f)] + [user_mod.g]
    for d in funcs:
        print(d._cache._cache_path)
    numba.config.CACHE_DIR = sys.argv[2]
    for d in funcs:
        print(FunctionCache(d.py_func)._cache_path)
    """
)


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CACHE") and k != "XDG_CACHE_HOME"}
    env.update(PYTHONDONTWRITEBYTECODE="1", **extra)
    return env


def test_kernels_cache_in_the_user_cache_folder(tmp_path: Path) -> None:
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "user_mod.py").write_text("import numba\n\n@numba.njit(cache=True)\ndef g(x):\n    return x + 1\n")
    env = _clean_env(XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONPATH=str(REPO))
    mine = tmp_path / "mine"
    out = subprocess.run([sys.executable, "-c", _WHERE, str(tmp_path / "user"), str(mine)],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    paths = out.stdout.split()
    assert len(paths) == 6, out.stdout
    root = str(tmp_path / "xdg" / "torchrl_falcon" / "numba") + os.sep
    # the kernels: $XDG_CACHE_HOME/torchrl_falcon/numba/<one folder per source folder>
    assert paths[0].startswith(root) and paths[1].startswith(root) and paths[0] != paths[1]
    # a user's own numba function keeps numba's default (next to its file)
    assert paths[2] == str(tmp_path / "user" / "__pycache__")
    # NUMBA_CACHE_DIR (numba.config.CACHE_DIR) wins, for every function
    assert all(p.startswith(str(mine) + os.sep) for p in paths[3:])


_TRAIN = textwrap.dedent(
    """
    import torchrl_falcon
    from torchrl_falcon import FalconCollector, FalconLoss, FalconPolicy, TDFalconConfig
    from torchrl_falcon.envs import MinefieldEnv
    print(torchrl_falcon.__file__)
    # numba compiles the env's step kernels (the FALCON kernels would take minutes to compile cold)
    env = MinefieldEnv(num_envs=1, n_agents=1, grid_size=8, n_mines=3, max_steps=30, seed=0, backend="numba")
    policy = FalconPolicy.from_env(env, TDFalconConfig(backend="torch"), epsilon=0.1, seed=0)
    loss = FalconLoss(policy)
    updates = 0
    for batch in FalconCollector(env, policy, total_frames=300):
        updates += int(loss(batch)["num_updates"])
    print(updates)
    """
)


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.slow
def test_non_editable_install_trains_without_writing_into_it(tmp_path: Path) -> None:
    """pip install --target (not editable), read-only; train from another cwd; caches land in XDG_CACHE_HOME."""
    src = tmp_path / "src"  # a copy: pip builds in the source tree, which must not be the repo
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__", "runs", ".*cache*", "tests", "docs"))
    site = tmp_path / "site"
    pip = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index", "--target", str(site), str(src)],
        capture_output=True, text=True, timeout=300,
    )
    assert pip.returncode == 0, pip.stderr[-2000:]
    before = _files(site)
    for p in [site, *site.rglob("*")]:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    work = tmp_path / "work"
    work.mkdir()
    env = _clean_env(XDG_CACHE_HOME=str(tmp_path / "xdg"), PYTHONPATH=str(site))
    try:
        out = subprocess.run([sys.executable, "-c", _TRAIN], capture_output=True, text=True, env=env, cwd=work, timeout=600)
    finally:
        for p in [site, *site.rglob("*")]:
            p.chmod(p.stat().st_mode | stat.S_IWUSR)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.split()
    assert lines[0].startswith(str(site)), lines  # the installed copy, not the repo
    assert int(lines[-1]) >= 250  # it trained (one update per step of the active agent)
    assert _files(site) == before  # nothing written into the install
    cached = list((tmp_path / "xdg" / "torchrl_falcon" / "numba").rglob("*.nbi"))
    assert cached, "no numba index files in $XDG_CACHE_HOME/torchrl_falcon/numba"
    assert not list(work.rglob("*")), "files written into the cwd"
