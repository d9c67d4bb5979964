"""The package's import structure: every module imports on its own, first, in any order; and no test
module or script imports a test module (the helpers are in torch_restcv.testing).

A circular import can hide behind the suite (the first test module to run imports the package in an
order that works); here every module of ``torch_restcv`` is imported first into an interpreter whose
``sys.modules`` holds no module of the package (torch stays loaded: one subprocess for all of them).
It caught ``torch_restcv.shift`` / ``torch_restcv.reservoir`` failing when imported first, while the
bounce engine lived in ``integrators/`` (shift -> integrators -> restir_di -> reservoir -> shift);
the engine is in ``tracing/`` now, below both.
"""
import ast
import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = textwrap.dedent('''
    import importlib, pkgutil, sys, traceback
    import torch  # noqa: F401  (kept loaded between the imports)
    import torch_restcv
    names = sorted(m.name for m in pkgutil.walk_packages(torch_restcv.__path__, "torch_restcv.")
                   if not m.name.endswith("__main__"))
    failed = []
    for name in names:
        for k in [k for k in sys.modules if k == "torch_restcv" or k.startswith("torch_restcv.")]:
            del sys.modules[k]
        try:
            importlib.import_module(name)
        except Exception as e:
            failed.append(f"{name}: {type(e).__name__}: {e}")
    print(len(names))
    print("\\n".join(failed))
''')


def test_every_module_imports_first():
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    count, *failed = p.stdout.strip().splitlines()
    assert int(count) > 50, count               # the walk found the package's modules
    failed = [f for f in failed if f]
    assert not failed, "modules that cannot be imported first:\n" + "\n".join(failed)



def _imported_modules(tree):
    """(line, top-level module name) of every import statement of ``tree`` (nested ones too); a relative
    import as its dots and module."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            yield node.lineno, ("." * node.level + (node.module or "")) if node.level else node.module.split(".")[0]


def _puts_tests_on_path(tree):
    """Lines of ``sys.path.insert(...)`` / ``sys.path.append(...)`` calls that name ``"tests"``."""
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("insert", "append")
                and ast.unparse(node.func.value) == "sys.path"):
            if any(isinstance(c, ast.Constant) and c.value == "tests" for c in ast.walk(node)):
                yield node.lineno


def test_no_test_module_imports_another():
    """Test modules and scripts import their helpers from torch_restcv.testing, never from a test module
    (nor conftest, whose fixtures pytest provides without an import, nor tests/ relatively), and no
    script puts tests/ on sys.path."""
    repo = Path(__file__).resolve().parents[1]
    test_modules = {p.stem for p in (repo / "tests").glob("*.py")}
    files = sorted((repo / "tests").glob("*.py")) + sorted((repo / "scripts").glob("*.py"))
    assert len(files) > 60, len(files)       # the globs found the files
    bad = []
    for p in files:
        tree = ast.parse(p.read_text(), filename=str(p))
        where = p.relative_to(repo)
        bad += [f"{where}:{line}: imports {mod}" for line, mod in _imported_modules(tree)
                if mod in test_modules or mod.startswith(".")]
        if p.parent.name == "scripts":
            bad += [f"{where}:{line}: puts tests/ on sys.path" for line in _puts_tests_on_path(tree)]
    assert not bad, "test modules imported:\n" + "\n".join(bad)
