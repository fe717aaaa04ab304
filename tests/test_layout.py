"""The house's import rules hold: tools/layout.py --check over the real tree, and its checks can fail."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from helpers import REPO

sys.path.insert(0, str(REPO / "tools"))
import layout  # noqa: E402


def test_the_tree_keeps_the_import_rules():
    out = subprocess.run([sys.executable, str(REPO / "tools" / "layout.py"), "--check"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.strip().endswith(", 0 broken rules")


def test_each_rule_can_fail(tmp_path):
    for pkg in ("mgdata", "mgmodel"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "mgdata" / "a.py").write_text("import torch\nfrom mgdata.b import _hidden\n")
    (tmp_path / "mgdata" / "b.py").write_text("from mgdata import c\n_hidden = 1\n")
    (tmp_path / "mgdata" / "c.py").write_text(textwrap.dedent("""
        from mgdata import b

        def later():
            from mgmodel import x  # inside a function: still a forbidden package
    """))
    found = layout.problems(layout.scan(tmp_path))
    text = "\n".join(found)
    assert "mgdata/a.py: mgdata must not import torch" in text
    assert "mgdata/a.py:2: imports the private name _hidden of mgdata.b" in text
    assert "mgdata/c.py: mgdata must not import mgmodel" in text
    assert "import cycle: mgdata.b → mgdata.c → mgdata.b" in text
    assert len(found) == 4


def test_the_layout_picture_is_drawn(tmp_path):
    png = tmp_path / "layout.png"
    out = subprocess.run([sys.executable, str(REPO / "tools" / "layout.py"), "--png", str(png)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_pyproject_lists_every_package():
    """setuptools is given the packages by name: a new room left out would be missing from a wheel."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for pkg in layout.PACKAGES
             for p in (REPO / pkg).rglob("__init__.py")}
    assert found <= listed, sorted(found - listed)
