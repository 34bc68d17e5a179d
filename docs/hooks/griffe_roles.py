"""Griffe extension for the API pages: Sphinx cross-reference roles in docstrings as code.

The docstrings refer to other objects the Sphinx way (``:class:`~torchspline.SO3Spline```,
``:meth:`retract_```, ``:mod:`.kernels```). mkdocstrings renders docstrings as Markdown, where
those roles would show up verbatim, so this extension rewrites each one to an inline code span
of the name (the last component for ``~`` targets, as Sphinx displays them) before rendering.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(?:class|meth|func|mod|data|attr|obj|exc|const):`(?P<tilde>~?)(?P<target>[^`]+)`")


def _replace(match: re.Match) -> str:
    target = match["target"].strip()
    if "<" in target and target.endswith(">"):  # :class:`title <path>`
        return f"`{target.split('<')[0].strip()}`"
    name = target.lstrip(".")
    if match["tilde"]:
        name = name.rsplit(".", 1)[-1]
    return f"`{name}`"


def roles_to_code(text: str) -> str:
    """The docstring text with every Sphinx role replaced by a code span."""
    return _ROLE.sub(_replace, text)


class SphinxRoles(griffe.Extension):
    """Rewrite Sphinx roles in every docstring griffe loads."""

    def on_instance(self, *, node: Any, obj: griffe.Object, agent: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = roles_to_code(obj.docstring.value)
