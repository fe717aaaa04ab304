"""The fault matrix names only tests that exist, and CI runs its slow ones: it runs the whole slow tier."""

import ast
import shlex
from pathlib import Path

from fault_matrix import MATRIX, nodes

ROOT = Path(__file__).resolve().parent.parent


def _tests(path: str) -> dict[str, bool]:
    """Test function name -> whether it is marked slow, read from the file's syntax tree."""
    found = {}
    for node in ast.parse((ROOT / path).read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith("test_"):
            found[node.name] = any("slow" in ast.unparse(d) for d in node.decorator_list)
    return found


def test_every_node_of_the_matrix_is_a_test_that_exists():
    missing = []
    for node in nodes():
        path, name = node.split("::")
        if name not in _tests(path):
            missing.append(node)
    assert not missing, f"the fault matrix names tests that do not exist: {missing}"
    assert all(tests for tests in MATRIX.values())


def test_every_slow_test_of_the_matrix_runs_in_ci():
    """``.ci/run`` runs ``-m slow`` over the whole of testpaths: no file list that a new slow test could miss."""
    assert any(_tests(n.split("::")[0])[n.split("::")[1]] for n in nodes())
    runs = [shlex.split(line) for line in (ROOT / ".ci" / "run").read_text().splitlines()
            if line.strip().startswith(("bash tools/run.sh test", "exec bash tools/run.sh test"))]
    slow = [argv[argv.index("test") + 1:] for argv in runs if "slow" in argv]
    assert slow, "CI runs no slow tier"
    assert all(not a.startswith("tests") and not a.endswith(".py") for a in slow[0]), slow[0]
    assert runs[0][runs[0].index("test") + 1:] == [], "CI first runs the README's test command as it is"
