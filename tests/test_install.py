"""Install by role (issue "One house", item 5): ``pip install .`` gives the runtime alone,
and ``deploy`` runs a stored artifact in lockstep without jax, python-control, cvxpy,
casadi or matplotlib installed.

The stored artifact (tests/data/lqg-aware-artifact, written by ``synthesize emit
--controller lqg-aware --duration 1``) also keeps old artifacts loading."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ARTIFACT = ROOT / "tests" / "data" / "lqg-aware-artifact"
SYNTHESIS_STACK = ("jax", "jaxlib", "control", "cvxpy", "casadi", "matplotlib")


@pytest.mark.slow
def test_runtime_alone_installs_and_deploys(tmp_path):
    source = tmp_path / "source"  # a copy: the build must not write into the checkout
    skip = (".venv", ".git", "build", "out", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis")
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*skip))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", str(source)], check=True, capture_output=True
    )
    present = subprocess.run(
        [
            str(python),
            "-c",
            f"import importlib.util as u; print([m for m in {SYNTHESIS_STACK!r} "
            "if u.find_spec(m)])",
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    assert present.stdout.strip() == "[]"
    run = subprocess.run(
        [
            str(venv / "bin" / "deploy"),
            str(ARTIFACT),
            "--lockstep",
            "--duration",
            "2",
            "--json",
            "--log",
            str(tmp_path / "run.mcap"),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["balanced"] is True and summary["ticks"] == 400
    inspect = subprocess.run(
        [
            str(venv / "bin" / "deploy"),
            "inspect",
            str(tmp_path / "run.mcap"),
            "--out",
            str(tmp_path / "inspected"),
            "--json",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert inspect.returncode == 0, inspect.stderr
    summary = json.loads(inspect.stdout)
    assert "plot" not in summary["files"] and "matplotlib" in summary["plot_skipped"]
