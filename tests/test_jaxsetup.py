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


def _blas_threads() -> dict[str, int]:
    """Threads of each loaded BLAS library, by file."""
    from threadpoolctl import threadpool_info

    return {p["filepath"]: p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}


@pytest.mark.parametrize("env", [None, "2"])
def test_synthesize_runs_blas_single_threaded_unless_told(env, monkeypatch):
    """``synthesize`` runs numpy's and scipy's OpenBLAS on one thread (their spinning
    threads slowed a loaded machine 100x, synthesis.cli.main), restores them afterwards,
    and leaves an explicit OPENBLAS_NUM_THREADS alone."""
    import synthesis.cli as cli

    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        monkeypatch.delenv(name, raising=False)
    if env is not None:
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", env)
    import scipy.linalg  # noqa: F401  (its OpenBLAS loaded before, to compare after)

    before, seen = _blas_threads(), []
    monkeypatch.setattr(cli, "run_main", lambda parser, argv: seen.append(_blas_threads()) or 0)
    assert cli.main(["--help"]) == 0
    (inside,) = seen
    if env is None:
        assert set(inside.values()) == {1}, inside  # any BLAS loaded since as well
    else:
        assert {lib: inside[lib] for lib in before} == before
    after = _blas_threads()
    assert {lib: after[lib] for lib in before} == before
