"""``synthesize design --controller NAME``: run one LQG design and print gains and poles
(``nmpc``: build the NMPC, generate its C and time its tick, ``synthesis.commands.design_nmpc``)."""

from __future__ import annotations

import argparse

import numpy as np

from runtime.cliutil import add_json_flag, integer, number, print_json
from runtime.errors import ConfigError
from synthesis.lqg import LQG_DESIGNS, MODELS, DesignResult, design


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "design",
        help="design an outer-loop controller and print its gains and poles",
        description=__doc__,
    )
    parser.add_argument(
        "--controller", required=True, choices=[*LQG_DESIGNS, "nmpc"], help="design name"
    )
    parser.add_argument(
        "--model", choices=MODELS, help="eq. (7) as printed, or ours (default paper)"
    )
    parser.add_argument(
        "--tau-p",
        type=number(1e-4, 1.0, "s"),
        help="inner-loop time constant [s], in [1e-4, 1] (lqg-aware, nmpc)",
    )
    parser.add_argument(
        "--rate",
        type=number(0.0, 200.0, "Hz", open_lo=True),
        help="outer-loop rate [Hz], 200 / integer",
    )
    parser.add_argument(
        "--horizon",
        type=integer(1, 200),
        help="NMPC horizon N, in [1, 200] (nmpc only; default 20)",
    )
    add_json_flag(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the design with the options given on the command line; print it; return 0."""
    if args.controller == "nmpc":
        from synthesis.commands.design_nmpc import run as run_nmpc

        return run_nmpc(args)
    if args.horizon is not None:
        raise ConfigError(
            "--horizon", f"applies to --controller nmpc only, not {args.controller!r}"
        )
    given = {"model": args.model, "tau_p": args.tau_p, "rate": args.rate}
    result = design(args.controller, **{k: v for k, v in given.items() if v is not None})
    summary = summarize(result)
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary))
    return 0


def _pairs(poles: np.ndarray | None) -> list[list[float]] | None:
    """Poles as [re, im] pairs (JSON has no complex numbers)."""
    return None if poles is None else [[float(p.real), float(p.imag)] for p in poles]


def summarize(result: DesignResult) -> dict:
    """The design as plain data: gains, poles as [re, im] lists (sorted), radius."""
    return {
        "controller": result.name,
        "model": result.model,
        "dt": result.dt,
        "K": result.K,
        "L": result.L,
        "poles_continuous": _pairs(result.poles_continuous),
        "poles_discrete": _pairs(result.poles_discrete),
        "poles_s_equivalent": _pairs(result.poles_s_equivalent),
        "estimator_poles": _pairs(result.estimator_poles),
        "closed_loop_radius": result.closed_loop_radius,
    }


def _format_poles(pairs: list[list[float]] | None) -> str:
    if pairs is None:
        return "n/a"
    return ", ".join(f"{re:.4g}{im:+.4g}i" for re, im in pairs)


def format_summary(summary: dict) -> str:
    """Human-readable text of :func:`summarize`'s output."""
    dt = summary["dt"]
    rate = "continuous" if dt is None else f"{1.0 / dt:g} Hz (dt = {dt:g} s)"
    radius = summary["closed_loop_radius"]
    rows = [
        (
            "state-feedback poles, continuous design [1/s]",
            _format_poles(summary["poles_continuous"]),
        ),
        ("poles, discrete [z]", _format_poles(summary["poles_discrete"])),
        ("poles, s-equivalent log(z)/dt [1/s]", _format_poles(summary["poles_s_equivalent"])),
        ("estimator poles", _format_poles(summary["estimator_poles"])),
        (
            "closed-loop spectral radius (design model)",
            "n/a" if radius is None else f"{radius:.6f}",
        ),
    ]
    lines = [
        f"design {summary['controller']} on model {summary['model']}, {rate}",
        f"K = {np.array2string(np.asarray(summary['K']), precision=5)}",
        f"L =\n{np.array2string(np.asarray(summary['L']), precision=5)}",
        *(f"{label + ':':47s} {value}" for label, value in rows),
    ]
    return "\n".join(lines)
