"""Every code block of README.md and docs/*.md is executed or checked (issue 14).

* ```python blocks run as written (in a temporary directory); slow ones are marked slow.
* Command blocks (```bash, ```sh and untagged): every command must be one this file knows.
  ``python scripts/<script>.py ...`` is parsed by the script's own argument parser (nothing
  runs) and every config it names is loaded with its ``--set``/``--trials`` overrides and
  checked like ``scripts/train.py`` does before training; the ``scripts/train.py`` commands
  also train for a few trials (slow). ``make``/``pip install`` name a Makefile target / a
  pyproject extra that must exist.
* The config reference in docs/training.md must equal ``describe(TrainConfig)``.
* :data:`NOT_CODE` lists the blocks that are output, not code, each with its reason.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from helpers import ROOT, load_script

from torchrl_falcon.config import describe
from torchrl_falcon.run_guard import check_train_config
from torchrl_falcon.train_config import TrainConfig
from torchrl_falcon.trainer import load_train_config

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
#: Pages whose python blocks run in order as one script (a tutorial builds on its earlier steps).
TUTORIALS = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs" / "tutorials").glob("*.md"))
#: Tutorials that take more than a few seconds.
SLOW_TUTORIALS = {"docs/tutorials/minefield_falcon_vs_dqn.md"}
FENCE = re.compile(r"^```([\w-]*)\n(.*?)^```", re.S | re.M)

#: Blocks that are not code: (file, a line of the block) -> why.
NOT_CODE = {
    ("docs/training.md", "runs/<run.name>/<YYYYmmdd-HHMMSS>/"): "the layout of a run directory (output)",
    ("docs/extending.md", "class ExpectedSarsa(TDRule):"): "torchrl_falcon/rules.py's source as it is (tests/test_rules.py checks it)",
}
#: The block that is ``describe(TrainConfig)``'s output: (file, its first line's start).
DESCRIBE_BLOCK = ("docs/training.md", "algo: one of")
#: Python blocks that take more than a few seconds: (file, a line of the block).
SLOW_PYTHON = {
    ("README.md", 'GymEnv("CliffWalking-v1"'),
    ("docs/training.md", "FalconCollector(env, policy, total_frames="),
}
#: What a python block must print: (file, a line of the block) -> a substring of its output.
PRINTS = {
    ("README.md", 'GymEnv("CliffWalking-v1"'): "-13.",
    ("docs/tutorials/torchrl_loop.md", "greedy return:"): "greedy return: 1.0 in 6 steps",
    ("docs/tutorials/torchrl_loop.md", "same Q values after loading"): "same Q values after loading: True",
    ("docs/tutorials/minefield_falcon_vs_dqn.md", 'print([t for t in events.Tags()'): "'eval/success_rate'",
    # docs/your_env.md: one example per observation kind, each printing what FalconInputs / the preset made of it
    ("docs/your_env.md", "FalconInputs(low=[-2.4"): "blocks=0, one_hot_dims=0, scaled_dims=4",
    ("docs/your_env.md", '"FrozenLake-v1", is_slippery=False'): "blocks=1, one_hot_dims=16",
    ("docs/your_env.md", "MultiDiscrete([5, 5, 5, 4])"): "rho: (0.875, 0.2, 0.0)",
    ("docs/your_env.md", 'FlattenSpaces(gym.make("Blackjack-v1"))'): "blocks=3, one_hot_dims=45",
    ("docs/your_env.md", 'Path("blackjack.yaml")'): "rho: (0.8333",
    ("docs/your_env.md", '{"row": int(s) // 12'): "rho: (0.75, 0.2, 0.0)",
    ("docs/your_env.md", "TinyGrid-v0"): "scaled_dims=9, integer_dims=9",
}
#: Commands of other programs: their first word -> why they are not run.
EXTERNAL = {"tensorboard": "TensorBoard's own viewer (a server)"}


@dataclass(frozen=True)
class Block:
    path: str  # relative to the repository root
    line: int  # of the opening fence
    lang: str
    text: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}"

    def has(self, key: tuple[str, str]) -> bool:
        return key[0] == self.path and key[1] in self.text


def doc_blocks() -> list[Block]:
    out = []
    for path in DOCS:
        text = path.read_text(encoding="utf-8")
        for m in FENCE.finditer(text):
            rel = str(path.relative_to(ROOT))
            out.append(Block(rel, text[: m.start()].count("\n") + 1, m.group(1), m.group(2)))
    return out


BLOCKS = doc_blocks()


def kind(block: Block) -> str:
    if block.lang == "python":
        return "tutorial" if block.path in TUTORIALS else "python"
    if block.lang not in ("", "bash", "sh", "shell", "console"):
        raise AssertionError(f"{block}: code block of language {block.lang!r}: teach tests/test_docs.py to check it")
    if any(block.has(k) for k in NOT_CODE):
        return "not_code"
    if block.path == DESCRIBE_BLOCK[0] and block.text.startswith(DESCRIBE_BLOCK[1]):
        return "describe"
    return "commands"


def of_kind(name: str, slow: set[tuple[str, str]] | None = None) -> list[Any]:
    params = []
    for b in BLOCKS:
        if kind(b) == name:
            marks = [pytest.mark.slow] if slow and any(b.has(k) for k in slow) else []
            params.append(pytest.param(b, id=str(b), marks=marks))
    return params


# ---------------------------------------------------------------------------------- commands


def commands(block: Block) -> list[list[str]]:
    """The block's commands as argument lists: continuation lines joined, comments dropped,
    ``for x in a b ...; do ...; done`` loops run once with ``x=a``, and optional ``[--flag v]``
    groups included (so they are checked too)."""
    text = block.text.replace("\\\n", " ")
    out: list[list[str]] = []
    variables: dict[str, str] = {}
    for line in text.splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=";")
        lexer.whitespace_split = True
        lexer.commenters = "#"
        segment: list[str] = []
        for tok in [*lexer, ";"]:
            if tok != ";":
                segment.append(tok)
                continue
            if segment[:1] == ["for"]:  # for VAR in V1 V2 ...
                variables[segment[1]] = segment[3]
            elif segment and segment != ["done"]:
                words = segment[1:] if segment[0] == "do" else segment
                for name, value in variables.items():
                    words = [w.replace(f"${name}", value) for w in words]
                words = [w.strip("[]") if w.startswith("[") or (w.endswith("]") and "[" not in w) else w for w in words]
                if any(words):
                    out.append([w for w in words if w])
            segment = []
    return out


class Parsed(Exception):
    """Raised by the patched parser with what it parsed (to stop the script there)."""

    def __init__(self, namespace: argparse.Namespace) -> None:
        self.namespace = namespace


def parse_script_args(script: str, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> argparse.Namespace:
    """``scripts/<script>``'s own argument parser applied to ``argv``; the script does not run
    (its ``parse_args``, or its ``main`` with ``ArgumentParser.parse_args`` stopping it)."""
    original = argparse.ArgumentParser.parse_args

    def parse_and_stop(self: argparse.ArgumentParser, args: Any = None, namespace: Any = None) -> Any:
        raise Parsed(original(self, args, namespace))

    module = load_script(f"docs_{Path(script).stem}", Path(script).name)
    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", parse_and_stop)
        stderr = io.StringIO()
        try:
            with contextlib.redirect_stderr(stderr):
                getattr(module, "parse_args", module.main)(argv)
        except Parsed as p:
            return p.namespace
        except SystemExit:
            raise AssertionError(f"{script} {shlex.join(argv)}: {stderr.getvalue().strip()}") from None
    raise AssertionError(f"{script} never parsed its arguments")


def config_runs(ns: argparse.Namespace) -> list[tuple[Path, list[str]]]:
    """The (config, overrides) pairs a parsed command would run (as its script builds them)."""
    overrides = [*getattr(ns, "overrides", []), *([f"run.trials={ns.trials}"] if getattr(ns, "trials", None) else [])]
    configs = [ns.configs] if isinstance(getattr(ns, "configs", None), (str, Path)) else list(getattr(ns, "configs", None) or [])
    if getattr(ns, "config", None) is not None:
        configs.append(ns.config)
    grid = [f"{k}={v}" for item in getattr(ns, "grid", []) for k, vs in [item.split("=", 1)] for v in vs.split(",")]
    return [(ROOT / c, [*overrides, g]) for c in configs for g in grid] or [(ROOT / c, overrides) for c in configs]


def check_command(block: Block, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    where = f"{block}: {shlex.join(argv)}"
    if argv[0] in EXTERNAL:
        return
    if argv[0] == "make":
        makefile = (ROOT / "Makefile").read_text()
        for target in argv[1:]:
            assert re.search(rf"^{re.escape(target)}:", makefile, re.M), f"{where}: no Makefile target {target!r}"
        return
    if argv[:3] == ["pip", "install", "-e"]:
        extras = re.fullmatch(r"\.(?:\[(.*)\])?", argv[3]).group(1) or ""
        declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
        for extra in filter(None, extras.split(",")):
            assert extra in declared, f"{where}: pyproject.toml has no extra {extra!r}"
        return
    assert re.fullmatch(r"(\S*/)?python3?", argv[0]) and argv[1].startswith("scripts/"), (
        f"{where}: a command tests/test_docs.py does not know; check it there or list the block in NOT_CODE"
    )
    assert (ROOT / argv[1]).is_file(), f"{where}: no such script"
    ns = parse_script_args(argv[1], argv[2:], monkeypatch)
    if getattr(ns, "resume", None) is not None:
        assert "<" in str(ns.resume) or re.search(r"\d{8}-\d{6}", str(ns.resume)), f"{where}: resume a placeholder run dir"
        return
    for config, overrides in config_runs(ns):
        check_train_config(load_train_config(config, overrides))


@pytest.mark.parametrize("block", of_kind("commands"))
def test_command_block_parses_and_its_configs_are_valid(block: Block, monkeypatch: pytest.MonkeyPatch) -> None:
    cmds = commands(block)
    assert cmds, f"{block}: no command found"
    for argv in cmds:
        check_command(block, argv, monkeypatch)


def train_commands() -> list[Any]:
    out = []
    for b in BLOCKS:
        if kind(b) != "commands":
            continue
        for argv in commands(b):
            if len(argv) > 1 and argv[1] == "scripts/train.py" and "--describe" not in argv:
                out.append(pytest.param(b, argv, id=f"{b}:{shlex.join(argv[2:])[:60]}", marks=pytest.mark.slow))
    return out


@pytest.mark.parametrize(("block", "argv"), train_commands())
def test_train_commands_train_a_few_trials(block: Block, argv: list[str], tmp_path: Path) -> None:
    """The documented ``scripts/train.py`` commands, run with 3 trials (gym: 60 env steps) and
    no evaluation; a ``--resume`` command continues a run of the config named in its path."""
    train = load_script("docs_train", "train.py")
    tiny = ["--quiet", "--set", "logger.tensorboard=false", "--set", "eval.every=0", "--set", "run.trials=3"]
    args = argv[2:]
    if "--resume" in args:  # e.g. runs/quick/<stamp>: train configs/quick.yaml first, then resume it
        name = Path(args[args.index("--resume") + 1]).parts[1]
        assert train.main(["--config", str(ROOT / "configs" / f"{name}.yaml"), "--logdir", str(tmp_path), *tiny]) == 0
        (run_dir,) = (tmp_path / name).iterdir()
        args[args.index("--resume") + 1] = str(run_dir)
        assert train.main([*args, "--quiet", "--set", "run.trials=5"]) == 0
        return
    cfg = load_train_config(ROOT / args[args.index("--config") + 1], [])
    extra = ["--set", "run.env_steps=60"] if cfg.run.env_steps is not None else []
    assert train.main([*args, "--logdir", str(tmp_path), *tiny, *extra]) == 0
    assert list(tmp_path.glob("*/*/config.yaml")), f"{block}: no run directory written"


def test_command_parsing() -> None:
    block = Block("x.md", 1, "bash", "for k in 0 1; do\n  python scripts/train.py --set run.seed=$k \\\n"
                  "    [--set a=1]  # comment\ndone\nmake run    # set up\n")
    assert commands(block) == [["python", "scripts/train.py", "--set", "run.seed=0", "--set", "a=1"], ["make", "run"]]


def test_every_block_is_handled() -> None:
    kinds = [kind(b) for b in BLOCKS]
    assert kinds.count("describe") == 1
    assert kinds.count("python") >= 4 and kinds.count("commands") >= 5
    for key in [*NOT_CODE, *SLOW_PYTHON, *PRINTS]:  # no stale entry
        assert any(b.has(key) for b in BLOCKS), f"no block matches {key}"


# ---------------------------------------------------------------------------------- python


@pytest.mark.parametrize("block", of_kind("python", SLOW_PYTHON))
def test_python_block_runs(block: Block, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.chdir(tmp_path)
    exec(compile(block.text, str(block), "exec"), {"__name__": "__docs__"})
    out = capsys.readouterr().out
    for key, expected in PRINTS.items():
        if block.has(key):
            assert expected in out, f"{block} printed {out!r}, expected {expected!r} in it"


@pytest.mark.parametrize(
    "page", [pytest.param(p, marks=[pytest.mark.slow] if p in SLOW_TUTORIALS else []) for p in TUTORIALS]
)
def test_tutorial_runs_in_order(page: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """A tutorial's python blocks, in order, in one namespace, from a directory that has the
    repository's configs/ (the tutorials run from the repository root) and nothing else."""
    blocks = [b for b in BLOCKS if b.path == page and kind(b) == "tutorial"]
    assert blocks, f"{page}: no python block"
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, Any] = {"__name__": "__docs__"}
    for block in blocks:
        exec(compile(block.text, str(block), "exec"), namespace)
        out = capsys.readouterr().out
        for key, expected in PRINTS.items():
            if block.has(key):
                assert expected in out, f"{block} printed {out!r}, expected {expected!r} in it"


# ---------------------------------------------------------------------------------- describe


def test_config_reference_is_describe_output() -> None:
    (block,) = [b for b in BLOCKS if kind(b) == "describe"]
    assert block.text.rstrip("\n") == describe(TrainConfig), (
        f"{block}: the config reference is stale; regenerate it with `python scripts/train.py --describe`"
    )


def test_a_wrong_documented_command_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    """What the command check catches: a misspelt key, a flag the script lacks, a missing config."""
    from torchrl_falcon.config import ConfigError

    def check(text: str) -> None:
        block = Block("x.md", 1, "bash", text)
        for argv in commands(block):
            check_command(block, argv, monkeypatch)

    with pytest.raises(ConfigError, match=r"unknown key 'falcon\.rhoo'; did you mean 'falcon\.rho'"):
        check("python scripts/train.py --config configs/quick.yaml --set falcon.rhoo=[0.5,0.2,0.5]")
    with pytest.raises(AssertionError, match="unrecognized arguments: --trails 5"):
        check("python scripts/research.py --config configs/quick.yaml --trails 5")
    with pytest.raises(ConfigError, match="config file not found"):
        check("python scripts/compare.py --configs configs/nope.yaml")
    with pytest.raises(AssertionError, match="no Makefile target 'bench'"):
        check("make bench")
    with pytest.raises(AssertionError, match="does not know"):
        check("rm -rf runs")


# ---------------------------------------------------------------------------------- API reference
API_PAGES = sorted((ROOT / "docs" / "api").glob("*.md"))
DIRECTIVE = re.compile(r"^::: ([\w.]+)$", re.M)


def _documented(path: str) -> Any:
    """The object behind a ``::: module.name`` directive, and whether it has its own docstring
    (classes and functions: ``__doc__``; module-level values: a string right after the assignment,
    the attribute docstring the site's generator reads)."""
    import ast
    import importlib
    import inspect

    module_name, name = path.rsplit(".", 1)
    module = importlib.import_module(module_name)
    obj = getattr(module, name)
    if inspect.isclass(obj) or inspect.isfunction(obj):
        return obj, bool(obj.__doc__ and obj.__doc__.strip())
    tree = ast.parse(Path(inspect.getsourcefile(module)).read_text())
    for stmt, after in zip(tree.body, tree.body[1:], strict=False):
        targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target] if isinstance(stmt, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            return obj, isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)
    return obj, False


def test_the_api_reference_lists_every_public_name_with_a_docstring() -> None:
    import torchrl_falcon
    import torchrl_falcon.envs

    directives = [d for page in API_PAGES for d in DIRECTIVE.findall(page.read_text())]
    assert len(directives) == len(set(directives)), "a name documented twice"
    documented = {}
    for d in directives:
        obj, has_doc = _documented(d)
        assert has_doc, f"docs/api: {d} has no docstring of its own"
        documented[id(obj)] = d
    for package in (torchrl_falcon, torchrl_falcon.envs):
        for name in package.__all__:
            obj = getattr(package, name)
            assert id(obj) in documented or any(d.endswith(f".{name}") for d in directives), (
                f"{package.__name__}.{name} is public (__all__) but no docs/api page has a '::: ...{name}' entry"
            )
