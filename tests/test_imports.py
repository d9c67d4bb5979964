"""The package's import structure: every module imports on its own, first, in any order.

A circular import can hide behind the suite (the first test module to run imports the package in an
order that works); here every module of ``torch_restcv`` is imported first into an interpreter whose
``sys.modules`` holds no module of the package (torch stays loaded: one subprocess for all of them).
It caught ``torch_restcv.shift`` / ``torch_restcv.reservoir`` failing when imported first, while the
bounce engine lived in ``integrators/`` (shift -> integrators -> restir_di -> reservoir -> shift);
the engine is in ``tracing/`` now, below both.
"""
import subprocess
import sys
import textwrap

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
