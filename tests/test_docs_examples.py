"""Every fenced ``python`` example of README.md and of the docs pages runs and prints what it says.

Rules for examples (so that nothing in the docs rots):

- Each ```python block is a self-contained script: it runs in a fresh namespace.
- Every ``print(...)`` carries a trailing comment that starts with exactly what it prints, e.g.
  ``print(out.velocity.shape)  # torch.Size([3, 6]): body twist``. After the printed text the
  comment may go on after two spaces, " (", ": ", ", " or " — ".
- A block preceded by ``<!-- skip-test: reason -->`` (the line right before the fence, blank lines
  allowed between) is reported as skipped with that reason.

Relative links in the same files must point to files that exist, and the pages must not refer to
internal notes (the team's design note, numbered paper files or tracker issues).
"""

from __future__ import annotations

import ast
import contextlib
import io
import re
import tokenize
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

import torchspline as ts

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").rglob("*.md"))

FENCE_OPEN = re.compile(r"^```python\s*$")
FENCE_CLOSE = re.compile(r"^```\s*$")
SKIP = re.compile(r"^<!--\s*skip-test:\s*(?P<reason>.*?)\s*-->\s*$")
# What may follow the printed text inside its comment.
CONTINUATIONS = ("  ", " (", ": ", ", ", " — ")


@dataclass(frozen=True)
class Example:
    page: Path
    line: int  # 1-based line of the first code line
    source: str
    skip: str | None

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT).as_posix()}:{self.line}"


def examples(page: Path) -> list[Example]:
    lines = page.read_text(encoding="utf-8").splitlines()
    found, i = [], 0
    while i < len(lines):
        if not FENCE_OPEN.match(lines[i]):
            i += 1
            continue
        j = i + 1
        while j < len(lines) and not FENCE_CLOSE.match(lines[j]):
            j += 1
        if j == len(lines):
            raise AssertionError(f"{page}:{i + 1}: unterminated ```python block")
        before = i - 1
        while before >= 0 and not lines[before].strip():
            before -= 1
        marker = SKIP.match(lines[before].strip()) if before >= 0 else None
        found.append(Example(page, i + 2, "\n".join(lines[i + 1 : j]) + "\n", marker["reason"] if marker else None))
        i = j + 1
    return found


ALL_EXAMPLES = [example for page in PAGES for example in examples(page)]


def expected_output(example: Example) -> list[tuple[int, str]]:
    """(line in the page, comment text) for every print call, in source order."""
    tree = ast.parse(example.source)
    comments = {
        token.start[0]: token.string.lstrip("#").strip()
        for token in tokenize.generate_tokens(io.StringIO(example.source).readline)
        if token.type == tokenize.COMMENT
    }
    prints = sorted(
        (node.lineno, node.end_lineno)
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print"
    )
    out = []
    for first, last in prints:
        line = example.line + first - 1
        if last not in comments:
            raise AssertionError(f"{example.id}: the print on line {line} needs a comment saying what it prints")
        out.append((line, comments[last]))
    return out


def matches(printed: str, comment: str) -> bool:
    if comment == printed:
        return True
    return bool(printed) and comment.startswith(printed) and comment[len(printed) :].startswith(CONTINUATIONS)


@contextlib.contextmanager
def restored_global_state():
    """Examples may switch process-wide settings; put them back for the other tests."""
    checks, kernels = ts.checks_enabled(), ts.get_kernels()
    default_dtype, threads = torch.get_default_dtype(), torch.get_num_threads()
    try:
        yield
    finally:
        ts.set_checks(checks)
        ts.set_kernels(kernels)
        torch.set_default_dtype(default_dtype)
        torch.set_num_threads(threads)


def test_pages_have_examples():
    assert (ROOT / "docs" / "index.md").exists()
    assert len(ALL_EXAMPLES) >= 10
    assert any(example.page.name == "README.md" for example in ALL_EXAMPLES), "README has no python example"


@pytest.mark.parametrize("example", ALL_EXAMPLES, ids=lambda example: example.id)
def test_example_runs_and_prints_what_it_says(example: Example):
    if example.skip is not None:
        pytest.skip(example.skip)
    expected = expected_output(example)
    # Leading newlines keep tracebacks pointing at the page's own line numbers.
    code = compile("\n" * (example.line - 1) + example.source, str(example.page.relative_to(ROOT)), "exec")
    printed = io.StringIO()
    with restored_global_state(), contextlib.redirect_stdout(printed):
        exec(code, {"__name__": "__docs_example__"})
    lines = printed.getvalue().splitlines()
    assert len(lines) == len(expected), (
        f"{example.id}: {len(expected)} print calls but {len(lines)} printed lines:\n" + printed.getvalue()
    )
    for (line, comment), text in zip(expected, lines):
        assert matches(text, comment), f"{example.page.name}:{line}: printed {text!r}, the comment says {comment!r}"


LINK = re.compile(r"(?<!!)\[[^\]\n]*\]\((?P<target>[^)\s]+)\)")


@pytest.mark.parametrize("page", PAGES, ids=lambda page: page.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page: Path):
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)  # not inside code blocks
    for match in LINK.finditer(text):
        target = match["target"].split("#")[0]
        if not target or re.match(r"^[a-z]+:", target):
            continue  # an anchor on the same page, or an external URL
        assert (page.parent / target).exists(), f"{page.name}: link to {match['target']} does not resolve"


INTERNAL = re.compile(r"DESIGN\.md|design note|\bpaper 00\d|\b00\d_[0-9a-f]{8}|\bissue[- #]?\d+", re.I)


@pytest.mark.parametrize("page", PAGES, ids=lambda page: page.relative_to(ROOT).as_posix())
def test_pages_do_not_refer_to_internal_notes(page: Path):
    found = INTERNAL.findall(page.read_text(encoding="utf-8"))
    assert not found, f"{page.name} refers to internal notes: {found}"


SPEED_FIGURE = re.compile(r"\d[\d.,–]*\s?(?:ns/query|ns per query|µs)")


@pytest.mark.parametrize("page", PAGES, ids=lambda page: page.relative_to(ROOT).as_posix())
def test_speed_figures_are_stated_only_in_the_results(page: Path):
    """Speed figures live in benchmarks/RESULTS.md (the one source, with command and date); a page
    that copied one would drift from it (the small call once read 282 µs here and 2140 µs there)."""
    found = SPEED_FIGURE.findall(page.read_text(encoding="utf-8"))
    assert not found, f"{page.name} states speed figures {found}: link benchmarks/RESULTS.md instead"
