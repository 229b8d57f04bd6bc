"""``synthesize design --controller nmpc``: build the NMPC, generate its C, time its tick."""

from __future__ import annotations

import argparse
import time

import numpy as np

from runtime.cliutil import print_json
from runtime.errors import ConfigError

TIMING_SOLVES = 300  # closed-loop ticks timed (synthesis.bench.nmpc), each face


def summarize(nmpc, code, timing: dict, seconds: float) -> dict:
    """The NMPC design as plain data: the problem, the terminal LQR, the code, the timing."""
    c = nmpc.config
    return {
        "controller": "nmpc",
        "dt": c.dt,
        "horizon": c.horizon,
        "rk4_steps": c.rk4_steps,
        "sqp_iterations": c.sqp_iterations,
        "startup_iterations": c.startup_iterations,
        "tau_p": c.tau_p,
        "delay": c.delay,
        "Q_diag": np.diag(c.Q),
        "R": float(np.asarray(c.R)[0, 0]),
        "u_min": c.u_min,
        "u_max": c.u_max,
        "du_max": c.du_max,
        "alpha_max_rad": c.alpha_max,
        "slack_linear": c.slack_linear,
        "slack_quadratic": c.slack_quadratic,
        "terminal_weight": c.terminal_weight,
        "K_terminal_lqr": nmpc.K,
        "P_terminal_eigenvalues": np.linalg.eigvalsh(nmpc.P),
        "c_source_chars": len(code.source),
        "library_bytes": len(code.library),
        "library_sha256": code.sha256,
        "build_and_gcc_s": seconds,
        "timing": timing,
    }


def run(args: argparse.Namespace) -> int:
    """Build the default NMPC (the ``nmpc`` study candidate, reference plant), print it."""
    from synthesis.bench.nmpc import build_parts, time_faces

    for flag, value in (("--model", args.model), ("--rate", args.rate)):
        if value is not None:
            raise ConfigError(
                flag, f"{value!r} applies to the LQG designs; the NMPC runs at the 50 Hz outer "
                "rate of Sec. V-B on the pressure-aware model (give --tau-p, --horizon)",
            )  # fmt: skip
    t0 = time.perf_counter()
    nmpc, code, linear = build_parts(args.horizon or 20, tau_p=args.tau_p)
    seconds = time.perf_counter() - t0
    timing = time_faces(nmpc, code, linear, solves=TIMING_SOLVES, seed=0)
    summary = summarize(nmpc, code, timing, seconds)
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary))
    return 0


def format_summary(s: dict) -> str:
    """Human-readable text of :func:`summarize`'s output."""
    t = s["timing"]
    q = ", ".join(f"{v:.4g}" for v in s["Q_diag"])
    return "\n".join(
        [
            f"design nmpc: horizon {s['horizon']} x {s['dt']:g} s, {s['rk4_steps']} RK4 steps "
            f"per interval, {s['sqp_iterations']} SQP step(s) per tick (real-time iteration), "
            f"tau_p {s['tau_p']:g} s, Pade delay {s['delay']:g} s",
            f"Q diag = [{q}], R = {s['R']:.4g}; u in [{s['u_min']:g}, {s['u_max']:g}], "
            f"|du| <= {s['du_max']:.4g} per tick, |alpha| <= {s['alpha_max_rad']:.4g} rad (soft)",
            f"terminal cost {s['terminal_weight']:g} x P (DARE), LQR K = "
            f"{np.array2string(np.asarray(s['K_terminal_lqr']), precision=4)}",
            f"generated C: {s['c_source_chars']} chars, library {s['library_bytes']} bytes, "
            f"sha256 {s['library_sha256'][:16]}... (casadi build and gcc "
            f"{s['build_and_gcc_s']:.2f} s)",
            f"tick time over {t['solves']} closed-loop ticks [us] p50 / p99: C "
            f"{t['nmpc_c_p50_us']:.0f} / {t['nmpc_c_p99_us']:.0f}, casadi Python "
            f"{t['nmpc_python_p50_us']:.0f} / {t['nmpc_python_p99_us']:.0f}, linear MPC DAQP "
            f"{t['mpc_daqp_p50_us']:.0f} / {t['mpc_daqp_p99_us']:.0f}; "
            f"max |u_c - u_py| / u_max {t['max_input_error_rel']:.1e}",
        ]
    )
