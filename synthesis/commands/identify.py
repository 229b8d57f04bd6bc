"""``synthesize identify valve|arm``: the paper's identification experiments (Sec. III-A/B).

Each sub-command fits a model to measured data, given as SOURCE, or with ``--simulate`` to
the same experiment run on the simulated plant (then the truth is known and the summary
adds it and the errors). SOURCE and ``--simulate`` exclude each other: a simulated run
writes its data to ``--out DIR`` (as a CSV that can be given back as SOURCE), so the
positional argument is only ever an input.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from runtime.cliutil import add_json_flag, integer, number, output_stage, print_json, seed
from runtime.errors import ConfigError
from runtime.fileio import write_json
from runtime.units import BAR

VALVE_HELP = """\
Static valve model of Sec. III-A / Fig. 4: ISO 6358 C and b from the dc = 1 samples, then
the dead band line dc < a0 + a1 * mdot_f0 of eq. (3) (max-margin separation of zero-flow
and flowing samples).

SOURCE: CSV with a header and columns dc [-], p_up, p_down [Pa absolute], mdot [kg/s]
(one row per steady flow reading; other columns are ignored).
--simulate: the plant's valve at 0.2 ... 3 bar gauge source pressure, outlet at ambient,
duties 0.01 ... 0.2 in 0.01 and 0.3 ... 1 in 0.1 (resolved PWM, one period each), with
pressure-sensor and flow-meter noise unless --noise-free.
--out DIR: valve_data.csv, valve_fit.json, valve_model.png (replaced).
Give SOURCE or --simulate, not both: simulated data are written to --out DIR and can be
read back from there as SOURCE."""

ARM_HELP = """\
Arm transfer function of Sec. III-B, eq. (4): k, omega0, delta, T fitted to the frequency
response estimated from a periodic Newman-phase multisine in Delta p.

--model friction (default): the frequency-domain fit of eq. (4) ("linear" in the output)
is the start of a time-domain grey-box refinement: eq. (5) with LuGre joint friction
(Coulomb level Fc, bristle stiffness sigma0 and damping sigma1; no Stribeck term), driven
by the averaged Delta p period delayed by T, fitted to the averaged alpha period in its
periodic steady state. The linear fit absorbs the friction as extra damping (delta and T
come out high); the refinement separates them. --model linear: eq. (4) alone.

SOURCE: CSV with a header and columns t [s], dp = p_A - p_B [Pa], alpha [rad]; or a
runtime telemetry log (.mcap) whose /tick channel holds t, p_a, p_b [Pa], alpha [rad].
The data must start with the first period of the excitation; --discard periods are
dropped as transient and the next --average periods averaged; the lines k/--period in
[--fmin, --fmax] whose input amplitude is >= 1 % of the largest are fitted.
--simulate: the plant's arm with Delta p imposed (ideal actuator), the pendulum detached,
a multisine over --fmin ... --fmax on lines 1/--period apart with --dp-peak amplitude,
--discard + --average periods, with sensor noise unless --noise-free.
--out DIR: arm_data.csv, arm_frf.parquet, arm_fit.json, arm_bode.png (replaced); the
JSON's k, omega0, delta, T are the --model's, "linear" holds the linear fit, and
"friction_fit" the friction estimates [bar, bar/rad, bar*s/rad] with the time-domain
residual rms of both fits [rad].
Give SOURCE or --simulate, not both: simulated data are written to --out DIR and can be
read back from there as SOURCE."""


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "identify",
        help="identify the valve or arm model from data or a simulated experiment",
        description=__doc__,
    )
    which = parser.add_subparsers(dest="experiment", required=True, metavar="WHAT")
    valve = _experiment_parser(which, "valve", VALVE_HELP)
    valve.set_defaults(func=run_valve)
    arm = _experiment_parser(which, "arm", ARM_HELP)
    hertz = number(0.0, 100.0, "Hz", open_lo=True)
    arm.add_argument(
        "--period",
        type=number(0.0, 3600.0, "s", open_lo=True),
        default=10.0,
        help="multisine period [s] (%(default)s)",
    )
    arm.add_argument(
        "--average", type=integer(1, 1000), default=12, help="periods averaged (%(default)s)"
    )
    arm.add_argument(
        "--discard", type=integer(0, 1000), default=1, help="leading periods dropped (%(default)s)"
    )
    arm.add_argument(
        "--fmin", type=hertz, default=0.1, help="lowest excited line [Hz] (%(default)s)"
    )
    arm.add_argument(
        "--fmax", type=hertz, default=4.0, help="highest excited line [Hz] (%(default)s)"
    )
    arm.add_argument(
        "--dp-peak",
        type=number(0.0, 4.5, "bar", open_lo=True),
        default=None,
        help="--simulate: multisine peak [bar], in (0, 4.5] (0.3)",
    )
    arm.add_argument(
        "--model",
        default=None,
        metavar="linear|friction",
        help="model reported as k, omega0, delta, T (default friction; see above)",
    )
    arm.add_argument(
        "--friction",
        choices=("reference", "negligible"),
        default=None,
        help="--simulate: joint friction of the plant (default reference)",
    )
    arm.set_defaults(func=run_arm)


def _experiment_parser(which, name: str, text: str) -> argparse.ArgumentParser:
    p = which.add_parser(
        name,
        help=text.splitlines()[0],
        description=text,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("source", nargs="?", type=Path, help="measured data (see above)")
    p.add_argument("--simulate", action="store_true", help="run the experiment on the plant")
    p.add_argument("--seed", type=seed, default=None, help="--simulate: noise seed (0)")
    p.add_argument(
        "--noise-free", action="store_true", default=None, help="--simulate: no sensor noise"
    )
    p.add_argument(
        "--params", type=Path, default=None, help="plant parameter TOML (default: reference)"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output directory (replaced only if the workbench wrote it)",
    )
    add_json_flag(p)
    return p


def _check_mode(args: argparse.Namespace, simulate_only: tuple[str, ...]) -> None:
    """Exactly one of SOURCE and --simulate; simulation options only with --simulate."""
    if args.simulate and args.source is not None:
        raise ConfigError("source", "give SOURCE or --simulate, not both (see --help)")
    if not args.simulate and args.source is None:
        raise ConfigError("source", "missing: give a data file or --simulate (see --help)")
    if not args.simulate:
        given = [name for name in simulate_only if getattr(args, name) is not None]
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise ConfigError(flag, "only applies with --simulate")


def _report(args: argparse.Namespace, summary: dict, text: str, write) -> int:
    """Write the outputs (staged, only once everything is computed) and print."""
    if args.out is not None:
        with output_stage(args) as stage:
            write(stage)
        summary["out"] = str(args.out)
    if args.json:
        print_json(summary)
    else:
        print(text + (f" -> {args.out}" if args.out is not None else ""))
    return 0


# ----------------------------------------------------------------------------- valve


def run_valve(args: argparse.Namespace) -> int:
    """Identify the valve from SOURCE or a simulated experiment; print; return 0."""
    from runtime.physics.params import load_params
    from synthesis import identify as ident
    from synthesis.identify.summary import valve_summary, valve_truth

    _check_mode(args, ("seed", "noise_free"))
    params = load_params(args.params)
    start = time.perf_counter()
    if args.simulate:
        data = ident.simulate_valve_experiment(
            params, noise=not args.noise_free, seed=args.seed or 0
        )
    else:
        data = ident.read_valve_csv(args.source)
    fit = ident.identify_valve(data, gas=params.gas)
    summary = valve_summary(fit, data)
    summary["source"] = "simulate" if args.simulate else str(args.source)
    if args.simulate:
        summary["truth"] = valve_truth(params)
        summary["errors"] = ident.valve_errors(fit, params)
    summary["run_s"] = time.perf_counter() - start
    text = (
        f"valve: C = {summary['C']:.4g} l/(s bar), b = {fit.b:.4g}, dead band dc < "
        f"{fit.a0:.4g} + {fit.a1:.4g} s/kg * mdot_f0 ({summary['samples']} samples)"
    )

    def write(stage: Path) -> None:
        from synthesis.plots.identify import plot_valve

        columns = data.columns() | {"mdot_f0": fit.mdot_f0, "flowing": fit.flowing}
        ident.write_csv(stage / "valve_data.csv", columns)
        write_json(stage / "valve_fit.json", summary)
        plot_valve(data, fit, stage / "valve_model.png", gas=params.gas, truth=summary.get("truth"))

    return _report(args, summary, text, write)


# ----------------------------------------------------------------------------- arm


def run_arm(args: argparse.Namespace) -> int:
    """Identify eq. (4) from SOURCE or a simulated multisine experiment; print; return 0."""
    from runtime.physics.params import load_params
    from synthesis import identify as ident
    from synthesis.identify.summary import arm_summary, arm_truth_and_errors

    _check_mode(args, ("seed", "noise_free", "dp_peak", "friction"))
    model = args.model or "friction"
    ident.check_arm_model(model, key="--model")
    params = load_params(args.params)
    start = time.perf_counter()
    band = {"f_min": args.fmin, "f_max": args.fmax}
    periods = {"period": args.period, "n_average": args.average, "n_discard": args.discard}
    ident.check_experiment(**periods, **band)
    simulated = {}
    if args.simulate:
        data, simulated = _simulate_arm(args, params, band)
    elif args.source.suffix.lower() == ".mcap":
        data = ident.read_arm_mcap(args.source)
    else:
        data = ident.read_arm_csv(args.source)
    result = ident.identify_arm(data, model=model, **periods, **band)
    est = result.est
    summary = arm_summary(result) | {
        "source": "simulate" if args.simulate else str(args.source),
        "period": args.period,
        "averaged": args.average,
        "discarded": args.discard,
        **band,
    }
    if args.simulate:
        summary |= simulated
        summary["alpha_peak_over_stop"] = est.alpha_peak / params.arm.alpha_stop
        summary |= arm_truth_and_errors(result, params)
    summary["run_s"] = time.perf_counter() - start
    text = (
        f"arm ({model}): k = {summary['k']:.4g} rad/bar, omega0 = {summary['omega0']:.4g} "
        f"rad/s, delta = {summary['delta']:.4g}, T = {1e3 * summary['T']:.3g} ms "
        f"({est.freqs.size} lines, crest factor {est.crest_factor:.3f})"
    )

    def write(stage: Path) -> None:
        from runtime.tables import write_parquet
        from synthesis.identify.summary import frf_columns
        from synthesis.plots.identify import plot_bode

        ident.write_csv(stage / "arm_data.csv", data.columns())
        write_parquet(frf_columns(est, summary), stage / "arm_frf.parquet")
        write_json(stage / "arm_fit.json", summary)
        plot_bode(est, summary, stage / "arm_bode.png")

    return _report(args, summary, text, write)


def _simulate_arm(args: argparse.Namespace, params, band: dict):
    """The simulated experiment and the options that describe it (for the summary)."""
    from synthesis import identify as ident

    friction = args.friction or "reference"
    plant = ident.negligible_friction(params) if friction == "negligible" else params
    peak = 0.3 if args.dp_peak is None else args.dp_peak
    if not peak > 0.0:
        raise ConfigError("--dp-peak", f"must be > 0 bar, got {peak}")
    excitation = ident.newman_multisine(period=args.period, peak=peak * BAR, **band)
    data = ident.simulate_arm_experiment(
        plant,
        excitation,
        n_periods=args.discard + args.average,
        noise=not args.noise_free,
        seed=args.seed or 0,
    )
    return data, {"friction": friction, "dp_peak": peak}
