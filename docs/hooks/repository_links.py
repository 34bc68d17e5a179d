"""MkDocs hook: links from the docs to files of the repository outside docs/.

The pages link to repository files with relative paths (``../train/RESULTS.md``,
``../torchspline/priors.py``) so that the links work when the Markdown is read in the repository
itself. Those files are not part of the site, so for the site build each such link is checked
(the file must exist, else the build fails like any broken link under ``--strict``) and rewritten:
to ``repo_url``/blob/main/PATH when ``repo_url`` is configured, otherwise to the plain path in code
style.
"""

from __future__ import annotations

import logging
import posixpath
import re
from pathlib import Path

log = logging.getLogger("mkdocs.plugins.repository_links")

# [text](target) where target leaves docs/ ("../..."); images and code spans are left alone.
_LINK = re.compile(r"(?<!!)\[(?P<text>[^\]\n]+)\]\((?P<target>\.\./[^)\s#]+)(?P<anchor>#[^)\s]*)?\)")
_FENCE = re.compile(r"^(```|~~~)")


def _rewrite(line: str, page_dir: str, repo_root: Path, repo_url: str | None, src: str) -> str:
    def replace(match: re.Match) -> str:
        target = posixpath.normpath(posixpath.join(page_dir, match["target"]))
        if target.startswith("../"):
            log.warning("%s: link %r leaves the repository", src, match["target"])
            return match[0]
        if not (repo_root / target).exists():
            log.warning("%s: link %r points to %s, which is not in the repository", src, match["target"], target)
            return match[0]
        if repo_url:
            return f"[{match['text']}]({repo_url.rstrip('/')}/blob/main/{target}{match['anchor'] or ''})"
        text = match["text"]
        return f"`{target}`" if text.strip("`") == target else f"{text} (`{target}`)"

    return _LINK.sub(replace, line)


def on_page_markdown(markdown: str, page, config, files) -> str:
    docs_dir = Path(config["docs_dir"]).resolve()
    repo_root = Path(config["config_file_path"]).resolve().parent
    page_dir = posixpath.join(docs_dir.relative_to(repo_root).as_posix(), posixpath.dirname(page.file.src_uri))
    out, fenced = [], False
    for line in markdown.split("\n"):
        if _FENCE.match(line.lstrip()):
            fenced = not fenced
        out.append(line if fenced else _rewrite(line, page_dir, repo_root, config.get("repo_url"), page.file.src_uri))
    return "\n".join(out)
