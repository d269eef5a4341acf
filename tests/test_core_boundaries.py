"""The FALCON core's modules use each other's public names only (issue 14).

An AST walk over fusion_art, td_falcon, the backend seam and the numba kernels: every
attribute access ``x._name`` must be on ``self``/``cls`` or ``super()`` (a class's own
state, or nn.Module hooks it overrides). The one exception is torch's tensor version
counter ``_version``, which torch offers under no public name and which the cache key
(``FusionART.cache_key``) needs to see in-place writes.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import torchrl_falcon

PKG = Path(torchrl_falcon.__file__).parent
CORE = ["fusion_art.py", "td_falcon.py", "backend.py", "kernels.py", "cycle.py", "exploration.py", "validation.py", "rules.py"]
ALLOWED = {"_version"}  # torch.Tensor's version counter (no public name)


def private_reaches(source: str) -> list[tuple[int, str]]:
    """``(line, expression)`` of every ``x._name`` whose ``x`` is not self, cls or super()."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Attribute):
            continue
        attr = node.attr
        if not attr.startswith("_") or (attr.startswith("__") and attr.endswith("__")) or attr in ALLOWED:
            continue
        base = node.value
        if isinstance(base, ast.Name) and base.id in ("self", "cls"):
            continue
        if isinstance(base, ast.Call) and isinstance(base.func, ast.Name) and base.func.id == "super":
            continue
        found.append((node.lineno, ast.unparse(node)))
    return found


def test_the_checker_finds_reaches_and_allows_own_state() -> None:
    src = (
        "class A:\n"
        "    def f(self, other):\n"
        "        self._x = other._y\n"
        "        return self.art._key(), super()._apply(None), cls._z, t._version, other.__class__\n"
    )
    assert private_reaches(src) == [(3, "other._y"), (4, "self.art._key")]


@pytest.mark.parametrize("name", CORE)
def test_core_module_reaches_no_private_attribute(name: str) -> None:
    path = PKG / name
    found = private_reaches(path.read_text())
    assert not found, f"{name} reaches into private attributes of other objects (use or add a public name): {found}"


def test_parameters_are_fixed_after_construction() -> None:
    """Both backends are built from the parameters at construction: changing one afterwards
    would reach one path and not the other, so it is refused with the way out."""
    import dataclasses

    from torchrl_falcon import TDFalcon, TDFalconConfig

    net = TDFalcon(3, 2, TDFalconConfig(backend="torch"), seed=0)
    with pytest.raises(AttributeError, match=r"TDFalconConfig is frozen once built.*dataclasses.replace"):
        net.config.td_alpha = 0.5
    with pytest.raises(AttributeError, match=r"TDFalcon.config is fixed at construction"):
        net.config = TDFalconConfig(td_alpha=0.5)
    with pytest.raises(AttributeError, match=r"FusionART.rho is fixed at construction.*rho="):
        net.art.rho = (0.1, 0.1, 0.1)
    with pytest.raises(TypeError):
        net.art.rho[0] = 0.1  # type: ignore[index]  # a tuple
    with pytest.raises(dataclasses.FrozenInstanceError):
        net.spec.td_alpha = 0.5  # type: ignore[misc]
    assert net.spec.td_alpha == net.config.td_alpha and net.spec.rho == net.art.rho
    # what is not configuration stays settable, and copies keep working
    net.art.overlap_chunk_elems = 1 << 10
    net.choice_chunk_elems = 1 << 10
    import copy

    twin = copy.deepcopy(net)
    assert twin.art.rho == net.art.rho and twin.config == net.config


def test_no_grad_decorator_builds_no_graph_and_restores_the_mode() -> None:
    import torch

    from torchrl_falcon.no_grad import no_grad

    @no_grad
    def double(x: torch.Tensor) -> torch.Tensor:
        return x * 2

    x = torch.ones(3, requires_grad=True)
    assert torch.is_grad_enabled()
    assert not double(x).requires_grad and torch.is_grad_enabled()  # context entered, then left
    with torch.no_grad():
        assert not double(x).requires_grad and not torch.is_grad_enabled()  # already off: no context
    assert double.__name__ == "double"
