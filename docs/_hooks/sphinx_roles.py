"""A griffe extension for the API reference: the docstrings cross-reference with Sphinx roles
(``:meth:`update```, ``:class:`~torchrl_falcon.td_falcon.TDFalcon```), which mkdocstrings prints
as they are; this rewrites each role to a code span of its target (``~`` keeps the last name)."""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:meth|func|class|mod|attr|data|obj|exc|const):`(~?)([^`]+)`")


def _target(match: re.Match[str]) -> str:
    tilde, target = match.groups()
    return f"`{target.rsplit('.', 1)[-1] if tilde else target}`"


class SphinxRoles(griffe.Extension):
    """Rewrite the Sphinx roles of every docstring griffe loads."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_target, obj.docstring.value)
