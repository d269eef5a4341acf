"""The ``>>>`` examples of the API reference's public names run and give what they show (issue 28).

The names are the ``::: module.name`` directives of docs/api/*.md (what the site documents).
Every public class and function there must carry at least one example (in its own docstring;
the main methods listed in :data:`METHODS` too), so a name added to the reference without an
example fails here. Each docstring's examples run as one doctest (their own imports, no shared
globals) with ELLIPSIS and NORMALIZE_WHITESPACE, as the docstrings are written for.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import re
from typing import Any

import pytest
from helpers import ROOT

API_PAGES = sorted((ROOT / "docs" / "api").glob("*.md"))
DIRECTIVE = re.compile(r"^::: *([\w.]+) *$", re.M)
#: The main public methods whose own docstrings must carry an example too (owner -> methods).
METHODS = {
    "TDFalcon": ("act", "update", "q_values", "update_and_act", "update_sequence", "cycle"),
    "FusionART": ("learn", "predict"),
    "FalconPolicy": ("from_env", "build"),
}
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def reference_names() -> list[str]:
    """The dotted names the API reference documents, in page order."""
    names = [name for page in API_PAGES for name in DIRECTIVE.findall(page.read_text())]
    assert names, f"no '::: module.name' directive in {[p.name for p in API_PAGES]}"
    return names


def resolve(dotted: str) -> Any:
    module, _, attr = dotted.rpartition(".")
    return getattr(importlib.import_module(module), attr)


def documented_objects() -> list[tuple[str, Any]]:
    """The classes and functions of the reference (its constants, e.g. ``PRESETS``, carry no examples)."""
    return [(n, obj) for n in reference_names() if inspect.isclass(obj := resolve(n)) or inspect.isfunction(obj)]


OBJECTS = documented_objects()


def doctests_of(name: str, obj: Any) -> list[doctest.DocTest]:
    """The doctests of ``obj``'s docstring and of the methods it defines, with examples."""
    tests = doctest.DocTestFinder().find(obj, name, globs={})
    return [t for t in tests if t.examples]


def test_reference_lists_the_known_public_names() -> None:
    """The parse finds the pages' names (a broken parse would make every other test vacuous)."""
    short = {n.rsplit(".", 1)[1] for n, _ in OBJECTS}
    assert {"TDFalcon", "FusionART", "FalconPolicy", "FalconLoss", "MinefieldEnv", "epsilon_greedy", "render_text"} <= short
    assert len(OBJECTS) >= 27
    assert set(METHODS) <= short


@pytest.mark.parametrize(("name", "obj"), OBJECTS, ids=[n for n, _ in OBJECTS])
def test_public_name_has_an_example(name: str, obj: Any) -> None:
    """Every public class and function of the reference shows a ``>>>`` example (listed methods too)."""
    own = {t.name for t in doctests_of(name, obj)}
    assert name in own, f"{name}'s docstring has no '>>>' example; add an Examples: section (issue 28)"
    short = name.rsplit(".", 1)[1]
    missing = [m for m in METHODS.get(short, ()) if f"{name}.{m}" not in own]
    assert not missing, f"{name}: these methods' docstrings have no '>>>' example: {missing}"


@pytest.mark.parametrize(("name", "obj"), OBJECTS, ids=[n for n, _ in OBJECTS])
def test_docstring_examples_run(name: str, obj: Any) -> None:
    """Every example of the name (its docstring and its methods') gives the output it shows."""
    tests = doctests_of(name, obj)
    if not tests:
        pytest.skip(f"{name} has no examples (test_public_name_has_an_example reports it)")
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    out: list[str] = []
    for t in tests:
        runner.run(t, out=out.append)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed:\n" + "".join(out)
    assert result.attempted >= 1


ARG_SECTION = re.compile(r"^( *)(?:Args|Attributes):\n((?:\1    .*\n| *\n)*)", re.M)


def documented_parameters(doc: str) -> set[str]:
    """The names of the ``Args:``/``Attributes:`` entries of a (dedented) Google-style docstring."""
    names: set[str] = set()
    for section in ARG_SECTION.finditer(doc + "\n"):
        entry = re.compile(rf"^{section.group(1)}    \*{{0,2}}(\w+)(?: \([^)]*\))?:", re.M)
        names.update(entry.findall(section.group(2)))
    return names


def parameter_owners() -> list[tuple[str, Any, Any]]:
    """(name, the object whose docstring documents them, the callable whose parameters they are)."""
    owners = []
    for name, obj in OBJECTS:
        if inspect.isfunction(obj):
            owners.append((name, obj, obj))
        elif obj.__init__ is not object.__init__ and not issubclass(obj, (BaseException, int)):
            owners.append((name, obj, obj.__init__))  # a class documents its constructor's parameters
        owners += [(f"{name}.{m}", getattr(obj, m), getattr(obj, m)) for m in METHODS.get(name.rsplit(".", 1)[1], ())]
    return owners


OWNERS = parameter_owners()


def test_documented_parameters_parse() -> None:
    """The entry parser reads one name per entry, ``*args``/``**kwargs`` and typed entries included."""
    doc = "Intro.\n\nArgs:\n    state: the state,\n        continued.\n    x (int): typed.\n    **kw: more.\n\nReturns:\n    y: not an arg.\n"
    assert documented_parameters(doc) == {"state", "x", "kw"}


@pytest.mark.parametrize(("name", "doc_obj", "fn"), OWNERS, ids=[n for n, _, _ in OWNERS])
def test_every_parameter_is_documented(name: str, doc_obj: Any, fn: Any) -> None:
    """Each parameter of a public function, method or constructor has its own ``Args:`` entry."""
    params = [p for p in inspect.signature(fn).parameters if p not in ("self", "cls")]
    missing = [p for p in params if p not in documented_parameters(inspect.getdoc(doc_obj) or "")]
    assert not missing, f"{name}: parameters without an Args: entry in its docstring: {missing}"
