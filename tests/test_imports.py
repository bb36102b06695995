"""The package's import graph: no circles (function-level imports included) and no private
name imported from another module (``tools/import_graph.py``)."""

from __future__ import annotations

import sys

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "tools"))
import import_graph  # noqa: E402


def test_no_import_circles():
    assert import_graph.cycles() == []


def test_no_private_imports():
    assert import_graph.private_imports() == []


def test_graph_sees_function_level_imports(tmp_path):
    """The checker finds a circle hidden by an import inside a function."""
    pkg = tmp_path / "torchsph"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import g\n\ndef f():\n    return g()\n")
    (pkg / "b.py").write_text("def g():\n    from .a import _f\n    return _f\n")
    assert import_graph.cycles(tmp_path) == [["torchsph.a", "torchsph.b"]]
    assert import_graph.private_imports(tmp_path) == ["torchsph.b:2 imports _f from torchsph.a"]


def test_graph_sees_parent_package_imports(tmp_path):
    """Importing pkg.sub.leaf runs pkg/sub/__init__.py: a circle through a package's
    ``__init__`` counts (the config package once imported its validator there)."""
    pkg = tmp_path / "torchsph"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .heavy import f\n")
    (pkg / "sub" / "leaf.py").write_text("X = 1\n")
    (pkg / "sub" / "heavy.py").write_text("from ..other import g\n\ndef f():\n    return g\n")
    (pkg / "other.py").write_text("from .sub.leaf import X\n\ndef g():\n    return X\n")
    assert import_graph.cycles(tmp_path) == [
        ["torchsph.other", "torchsph.sub", "torchsph.sub.heavy"]
    ]
