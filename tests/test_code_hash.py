"""Rule code hashes: every kinesync module a rule's code imports counts, and nothing is imported."""

from __future__ import annotations

import subprocess
import sys

import pytest

import kinesync.workflow as kw


def test_closure_follows_imports_transitively():
    closure = kw.module_closure("kinesync.digitise")
    # digitise imports digitise_blobs, digitise_track, video and errors; the blobs module what it imports
    for m in ("kinesync.digitise_blobs", "kinesync.digitise_track", "kinesync.video", "kinesync.errors"):
        assert m in closure
    assert "kinesync.sync" not in closure and "kinesync.filtering" not in closure
    # a package counts with all its files
    assert {"kinesync.sim", "kinesync.sim.render"} <= set(kw.module_closure("kinesync.simulate"))


def test_hash_changes_when_an_imported_module_changes(tmp_path, monkeypatch):
    pkg = tmp_path / "kinesync"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("__version__ = '0'\n")
    (pkg / "io.py").write_text("X = 1\n")
    (pkg / "a.py").write_text("from kinesync.b import f\n")
    (pkg / "b.py").write_text("def f():\n    return 1\n")
    (pkg / "c.py").write_text("Y = 2\n")
    monkeypatch.setattr(kw, "__file__", str(pkg / "workflow.py"))
    before = kw.code_hash("kinesync.a")
    (pkg / "c.py").write_text("Y = 3\n")  # not imported by a
    assert kw.code_hash("kinesync.a") == before
    (pkg / "b.py").write_text("def f():\n    return 2\n")  # imported by a
    assert kw.code_hash("kinesync.a") != before


def test_unknown_module_is_an_error():
    with pytest.raises(Exception, match="no kinesync module"):
        kw.code_hash("kinesync.does_not_exist")


def test_hashing_imports_no_library_module():
    code = (
        "import sys, kinesync.workflow as kw; kw.code_hash('kinesync.sync', 'kinesync.digitise'); "
        "print(sorted(m for m in ('kinesync.sync', 'kinesync.digitise', 'scipy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
