"""Dependency rules of DESIGN.md: the runtime runs on numpy + osqp alone."""

import subprocess
import sys

FORBIDDEN = ("jax", "control", "cvxpy", "casadi", "synthesis")


def test_importing_the_runtime_does_not_import_the_synthesis_stack():
    code = (
        "import sys, pkgutil, importlib, runtime\n"
        "for m in pkgutil.walk_packages(runtime.__path__, 'runtime.'):\n"
        "    if not m.name.endswith('__main__'):\n"
        "        importlib.import_module(m.name)\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r}]\n"
        "print(','.join(sorted(bad)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
