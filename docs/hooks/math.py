"""MkDocs hook: the pages' TeX formulas as MathML, converted when the site is built.

``pymdownx.arithmatex`` (generic mode) keeps ``$...$`` and ``$$...$$`` away from the Markdown
parser and marks them ``<span class="arithmatex">\\(...\\)</span>`` /
``<div class="arithmatex">\\[...\\]</div>``. This hook replaces each with MathML from
``latex2mathml``, so formulas display without JavaScript or a network connection (browsers render
MathML natively); where MathJax can be loaded it typesets the same MathML more finely. A formula
that cannot be converted is a build warning (an error under ``--strict``).
"""

from __future__ import annotations

import html
import logging
import re

from latex2mathml.converter import convert

log = logging.getLogger("mkdocs.plugins.math")

_INLINE = re.compile(r'<span class="arithmatex">\\\((?P<tex>.*?)\\\)</span>', re.S)
_BLOCK = re.compile(r'<div class="arithmatex">\\\[(?P<tex>.*?)\\\]</div>', re.S)


def _converter(display: str, src: str):
    def replace(match: re.Match) -> str:
        tex = html.unescape(match["tex"]).strip()
        try:
            mathml = convert(tex, display=display)
        except Exception as error:  # latex2mathml raises plain exceptions for unsupported input
            log.warning("%s: cannot convert the formula %r to MathML: %s", src, tex, error)
            return match[0]
        return f'<div class="math">{mathml}</div>' if display == "block" else mathml

    return replace


def on_page_content(content: str, page, config, files) -> str:
    src = page.file.src_uri
    content = _BLOCK.sub(_converter("block", src), content)
    return _INLINE.sub(_converter("inline", src), content)
