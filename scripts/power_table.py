#!/usr/bin/env python
"""The power table of the bias tests (docs/methods.md, "The power of the bias tests").

Runs the test files that call ``torch_restcv.testing.power.assert_powerful`` (found by their imports) with
``$TORCH_RESTCV_POWER_LOG`` set, so that each test case writes one JSON line: its independent
estimates, the |z| at which it rejects, the smallest relative bias of the image total and of the
reuse part that it detects with probability 0.95, and the z of its image total after the bars were
injected into its own estimates (the reuse part scaled by 1 +- 3 %, the image by 1 +- 1 %: what a
renderer off by that factor gives from the same random numbers; each must reject). Prints a
Markdown table (``--out`` also writes it to a file).

    python scripts/power_table.py                      # about 3 minutes on 2 cores
    python scripts/power_table.py -k restcv --out power.md
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    """The modules that ``path`` imports (dotted names; every import statement, nested ones too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.level:       # a relative import inside torch_restcv.testing
                out.add("torch_restcv.testing." + node.module)
            else:
                out.add(node.module)
    return out


def _test_files() -> list[str]:
    """The test files that state a power: those importing torch_restcv.testing.power, or a module of
    torch_restcv.testing that imports it (e.g. restir_pt_runs' assert_unbiased)."""
    power = "torch_restcv.testing.power"
    stating = {power} | {f"torch_restcv.testing.{p.stem}" for p in (REPO / "torch_restcv" / "testing").glob("*.py")
                         if power in _imports(p)}
    files = [p for p in (REPO / "tests").glob("test_*.py") if _imports(p) & stating]
    return sorted(str(p.relative_to(REPO)) for p in files)


def bars(r: dict) -> str:
    if not r.get("held", True):
        return "stated (injected x 1.25)"
    return f"{100 * r['image_bar']:g} % / {100 * r['reuse_bar']:g} %"


def table(rows: list[dict]) -> str:
    head = ("| test case | n | z_crit | detects: image | detects: reuse part | reuse share | bars (image / reuse) "
            "| z after injecting the bars |\n|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in sorted(rows, key=lambda r: r["label"]):
        reuse = "-" if r["reuse"] is None else f"{100 * r['reuse']:.2f} %"
        share = "-" if r["reuse_share"] is None else f"{r['reuse_share']:.2f}"
        inj = ", ".join(f"{k} {v:+.1f}" for k, v in r["injected"].items())
        lines.append(f"| {r['label']} | {r['n']} | {r['z_crit']:.2f} | {100 * r['image']:.2f} % | {reuse} | {share} "
                     f"| {bars(r)} | {inj} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("-k", default=None, help="pytest -k expression (default: every case)")
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "power.jsonl"
        env = dict(os.environ, TORCH_RESTCV_POWER_LOG=str(log))
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *_test_files()]
        if a.k:
            cmd += ["-k", a.k]
        rc = subprocess.run(cmd, cwd=REPO, env=env).returncode
        rows = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    text = table(rows)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return rc


if __name__ == "__main__":
    sys.exit(main())
