"""Start-up (issue 29): a process imports only what its run uses.

Each check runs in a fresh interpreter (``sys.modules`` of this pytest process holds everything
the other tests imported). The numbers behind these guarantees: docs/performance.md, "Start-up".
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Never needed by a FALCON minefield run with logger.tensorboard false: PettingZoo/gymnasium
# (the PettingZoo envs, env.kind gym), TensorBoard (logger.tensorboard), matplotlib
# (scripts/reproduce.py, compare.py, bench_falcon.py figures), rliable (scripts/compare.py).
OPTIONAL = ["pettingzoo", "gymnasium", "tensorboard", "torch.utils.tensorboard", "matplotlib", "rliable"]
# TorchRL and what it drags in (tensordict imports torch._dynamo; torchrl.data imports Ray when installed).
TORCHRL = ["torchrl", "tensordict", "torch._dynamo", "ray"]


def _loaded(code: str, watch: list[str], timeout: float = 240) -> tuple[list[str], str]:
    """Run ``code`` in a fresh interpreter at the repository root; return which of ``watch`` it imported, and its stdout."""
    probe = f"\nimport json as _j, sys as _s\nprint('LOADED=' + _j.dumps([m for m in {watch!r} if m in _s.modules]))\n"
    out = subprocess.run([sys.executable, "-c", code + probe], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                         env=_env())
    assert out.returncode == 0, out.stderr[-3000:]
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("LOADED=")][-1]
    return json.loads(line[len("LOADED="):]), out.stdout


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def test_config_layer_and_train_script_import_no_torchrl() -> None:
    """scripts/train.py's module-level imports (config, checks, TrainConfig) and torchrl_falcon.envs load no TorchRL."""
    code = """
import runpy, sys
runpy.run_path("scripts/train.py", run_name="train_script")  # its imports, not main()
import torchrl_falcon.envs
from torchrl_falcon.envs import MinefieldConfig, MinefieldDynamics, render_text
"""
    loaded, _ = _loaded(code, TORCHRL + OPTIONAL)
    assert loaded == [], f"imported at start-up without being used: {loaded}"


@pytest.mark.parametrize("argv", [["--describe"], ["--config", "configs/quick.yaml", "--set", "falcon.rhoo=0.5"]],
                         ids=["describe", "config-error"])
def test_describe_and_config_errors_exit_without_torchrl(argv: list[str]) -> None:
    """--describe (exit 0) and a mistyped key (exit 2, with the suggestion) finish before TorchRL is imported."""
    code = f"""
import sys
sys.argv = ["scripts/train.py", *{argv!r}]
sys.path.insert(0, "scripts")
import train
status = train.main(sys.argv[1:])
print("STATUS", status)
"""
    loaded, stdout = _loaded(code, TORCHRL + OPTIONAL)
    assert loaded == [], f"imported before exiting: {loaded}"
    assert ("STATUS 0" if argv == ["--describe"] else "STATUS 2") in stdout


def test_lazy_envs_names_still_import() -> None:
    """The names torchrl_falcon.envs defers are the same objects as their modules' (PEP 562), in __all__ and dir()."""
    import torchrl_falcon.envs as envs
    from torchrl_falcon.envs import (
        MinefieldAECEnv,
        MinefieldEnv,
        MinefieldParallelEnv,
        masked_random_action,
    )
    from torchrl_falcon.envs.minefield import MinefieldEnv as direct
    from torchrl_falcon.envs.pettingzoo_aec_env import MinefieldAECEnv as direct_aec
    from torchrl_falcon.envs.pettingzoo_env import MinefieldParallelEnv as direct_par

    assert MinefieldEnv is direct and MinefieldAECEnv is direct_aec and MinefieldParallelEnv is direct_par
    assert callable(masked_random_action)
    assert {"MinefieldEnv", "MinefieldAECEnv", "MinefieldParallelEnv"} <= set(dir(envs)) & set(envs.__all__)
    with pytest.raises(AttributeError, match="has no attribute 'MinefieldEnvv'"):
        envs.MinefieldEnvv  # noqa: B018


def test_trainer_import_skips_optional_packages() -> None:
    """``import torchrl_falcon.trainer`` imports none of OPTIONAL, nor numba (loaded when a numba backend is built)."""
    loaded, _ = _loaded("import torchrl_falcon.trainer", [*OPTIONAL, "numba"])
    assert loaded == [], f"importing the trainer imported {loaded}"


@pytest.mark.slow
def test_falcon_run_without_tensorboard_skips_optional_packages(tmp_path: Path) -> None:
    """A FALCON minefield run (logger.tensorboard false) through scripts/train.py imports none of OPTIONAL.

    Torch backends: numba stays out too (provenance reads its version without importing it),
    and a fresh clone compiles no kernels here. ~8 s on 2 loaded cores, hence slow.
    """
    code = f"""
import sys
sys.path.insert(0, "scripts")
import train
status = train.main(["--config", "configs/quick.yaml", "--quiet", "--logdir", {str(tmp_path)!r},
                     "--set", "run.trials=2", "--set", "logger.tensorboard=false", "--set", "env.backend=torch",
                     "--set", "falcon.backend=torch", "--set", "eval.episodes=4", "--set", "checkpoint.every_trials=1"])
assert status == 0, status
"""
    loaded, _ = _loaded(code, [*OPTIONAL, "numba"])
    assert loaded == [], f"a FALCON minefield run without TensorBoard imported {loaded}"
    [run_dir] = tmp_path.glob("quick/*")
    assert (run_dir / "metrics.csv").is_file() and not list(run_dir.rglob("events.out.tfevents*"))
    [entry] = json.loads((run_dir / "provenance.json").read_text())
    from importlib import metadata

    assert entry["versions"]["numba"] == metadata.version("numba")  # still recorded, numba not imported


def test_train_script_pauses_gc_only_as_a_script_and_turns_it_back_on() -> None:
    """As ``__main__``: gc off through the imports, on again with the start-up objects frozen once the
    trainer has imported; imported by another program (``import train``): its gc untouched."""
    code = """
import gc, runpy, sys
sys.path.insert(0, "scripts")
import train
assert gc.isenabled() and gc.get_freeze_count() == 0 and not train._GC_PAUSED
train._end_startup()  # what _main calls once the config has loaded
assert gc.isenabled() and gc.get_freeze_count() == 0, "imported, train.py must leave the caller's gc alone"
gc.disable()  # a caller's own choice survives too
train._end_startup()
assert not gc.isenabled()
gc.enable()
# as a script, stopped at a config error (exit 2) before _end_startup: gc still paused
sys.argv = ["scripts/train.py", "--config", "configs/quick.yaml", "--set", "falcon.rhoo=0.5"]
try:
    runpy.run_path("scripts/train.py", run_name="__main__")
except SystemExit as exc:
    assert exc.code == 2, exc.code
assert not gc.isenabled() and gc.get_freeze_count() == 0
"""
    loaded, _ = _loaded(code, [])
    assert loaded == []


def test_train_script_freezes_startup_objects_then_collects_again() -> None:
    """``_end_startup`` of a script run: the trainer imported, >100 k start-up objects frozen, gc on."""
    code = """
import gc, runpy, sys
sys.argv = ["scripts/train.py", "--describe"]
g = runpy.run_path("scripts/train.py", run_name="not_main")  # load the functions without running main
g["_end_startup"].__globals__["_GC_PAUSED"] = True  # as __main__ sets it
gc.disable()
g["_end_startup"]()
assert "torchrl_falcon.trainer" in sys.modules
assert gc.isenabled() and gc.get_freeze_count() > 100_000, (gc.isenabled(), gc.get_freeze_count())
assert not g["_end_startup"].__globals__["_GC_PAUSED"]
"""
    loaded, _ = _loaded(code, [])
    assert loaded == []
