"""No import cycles between the project's modules, imports inside functions included
(scripts/check_imports.py, also run by ``bash run.sh lint``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _checker():
    spec = importlib.util.spec_from_file_location("check_imports", ROOT / "scripts" / "check_imports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_project_has_no_import_cycles(capsys):
    assert _checker().main([]) == 0
    assert "0 cycles" in capsys.readouterr().out


def test_a_cycle_through_an_import_inside_a_function_is_found(tmp_path, capsys):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from . import a, b\n")
    (pkg / "a.py").write_text("from .b import g\n\ndef f():\n    return g()\n")
    (pkg / "b.py").write_text("def g():\n    from .a import f  # the hidden back edge\n    return 1\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import a\n")
    checker = _checker()
    assert checker.main(["pkg"], root=tmp_path) == 1
    out = capsys.readouterr().out
    assert "import cycle: pkg.a ↔ pkg.b" in out and "pkg.c" not in out  # annotation-only imports are no edge
    (pkg / "b.py").write_text("def g():\n    return 1\n")
    assert checker.main(["pkg"], root=tmp_path) == 0
