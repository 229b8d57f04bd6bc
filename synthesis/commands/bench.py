"""``synthesize bench WHAT``: benchmarks that compare against a baseline in the same run."""

from __future__ import annotations

import importlib

BENCHMARKS = {
    "sim": "simulator throughput: jax batches vs numpy vectorised vs scipy solve_ivp",
    "mpc": "MPC solve time: runtime OSQP problem vs cvxpy re-solve",
    "nmpc": "NMPC tick time: casadi in Python vs the generated C vs the linear MPC (DAQP)",
    "cluster": "a study in-process vs on 1 and 2 local Dask workers: speedup, overhead per task",
}


def add_parser(sub) -> None:
    parser = sub.add_parser("bench", help="run a benchmark", description=__doc__)
    which = parser.add_subparsers(dest="benchmark", required=True, metavar="WHAT")
    for name, text in BENCHMARKS.items():
        module = importlib.import_module(f"synthesis.bench.{name}")
        p = which.add_parser(name, help=text, description=text)
        module.add_arguments(p)
        p.set_defaults(func=module.run)
