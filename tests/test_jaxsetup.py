"""No global effect at import (issue "One house", item 6): importing any synthesis module
leaves jax in float32; the jax entry points refuse to run until float64 is switched on."""

import subprocess
import sys

import pytest

CODE = """
import importlib, pkgutil, jax, synthesis
for m in pkgutil.walk_packages(synthesis.__path__, "synthesis."):
    importlib.import_module(m.name)
print(jax.config.jax_enable_x64)
from runtime.physics.params import reference_params
from synthesis.linearize import linearize
try:
    linearize(reference_params())
except RuntimeError as exc:
    print("refused:", exc)
from synthesis.jaxsetup import enable_float64
enable_float64()
print(linearize(reference_params()).A.dtype)
"""


@pytest.mark.slow
def test_importing_synthesis_changes_nothing_and_float32_is_refused():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, check=True)
    lines = out.stdout.strip().splitlines()
    assert lines[0] == "False"
    assert lines[1].startswith("refused:") and "enable_float64" in lines[1]
    assert lines[2] == "float64"
