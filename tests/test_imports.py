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


# ---- Layers (docs/architecture.md): every import runs down, never up --------------------------------
#: The package's layers from the bottom; a module may import its own layer and those below. Keys are
#: module paths relative to torch_restcv/ (a folder: every module in it); docs/architecture.md's table.
LAYERS = (
    ("errors", "methods", "cv", "vecmath", "syncs", "profile", "metrics", "scene_names", "struct", "host_allocator"),
    ("io",),
    ("numerics", "config", "texture", "sampling", "accel"),
    ("materials",),
    ("scene", "media"),
    ("tracing",),
    ("shift",),
    ("reservoir",),
    ("integrators",),
    ("render", "diff"),
    ("jobs", "batch", "dataset", "dataset_config", "bench", "denoise", "training_data", "noisebase_store",
     "testing", "cli", "__main__", "__init__"),
)
PACKAGE = Path(__file__).resolve().parents[1] / "torch_restcv"


def _layer(parts: tuple[str, ...]) -> int:
    """Layer index of the module at ``parts`` (path parts below torch_restcv/, no suffix)."""
    for i, names in enumerate(LAYERS):
        if parts[0] in names:
            return i
    raise AssertionError(f"torch_restcv/{'/'.join(parts)}: in no layer of LAYERS (docs/architecture.md)")


def _internal_imports(path: Path, root: Path = PACKAGE):
    """(line, target module parts) of every import of a torch_restcv module in ``path`` (relative or
    absolute), ``path`` lying below the package folder ``root``."""
    rel = path.relative_to(root).with_suffix("").parts
    pkg = rel[:-1] if rel[-1] != "__init__" else rel[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = pkg[:len(pkg) - (node.level - 1)] if node.level > 1 else pkg
            mod = tuple(node.module.split(".")) if node.module else ()
            target = base + mod
            if not mod:      # "from . import x": x is a module of that package
                for a in node.names:
                    yield node.lineno, target + (a.name,)
                continue
            yield node.lineno, target
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("torch_restcv."):
            yield node.lineno, tuple(node.module.split(".")[1:])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("torch_restcv."):
                    yield node.lineno, tuple(a.name.split(".")[1:])


def test_no_import_runs_back_up_the_layers():
    """Every module of the package, every import (lazy ones inside functions too): the target's layer is
    at most the importer's (the lazy package ``__init__`` re-exports from every layer and sits on top)."""
    upward = []
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 50
    for path in files:
        rel = path.relative_to(PACKAGE).with_suffix("").parts
        own = _layer(rel)
        for line, target in _internal_imports(path):
            if not target:
                continue
            if _layer(target) > own:
                upward.append(f"torch_restcv/{'/'.join(rel)}.py:{line} imports {'.'.join(target)} "
                              f"(layer {_layer(target)} above {own})")
    assert not upward, "imports that run back up the layers:\n" + "\n".join(upward)


def test_the_layer_check_can_fail(tmp_path):
    """The rule sees an upward import: a materials module importing the integrators (relatively, and
    lazily inside a function) is reported as landing in a higher layer."""
    root = tmp_path / "torch_restcv"
    (root / "materials").mkdir(parents=True)
    fake = root / "materials" / "diffuse.py"
    fake.write_text("def f():\n    from ..integrators.pt import PathTracing\n    from .. import render\n")
    targets = [t for _, t in _internal_imports(fake, root)]
    assert targets == [("integrators", "pt"), ("render",)]
    assert all(_layer(t) > _layer(("materials", "diffuse")) for t in targets)
