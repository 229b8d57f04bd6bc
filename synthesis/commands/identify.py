"""``synthesize identify valve|arm``: the paper's identification experiments (Sec. III-A/B).

Each sub-command fits a model to measured data, given as SOURCE, or with ``--simulate`` to
the same experiment run on the simulated plant (then the truth is known and the summary
adds it and the errors). SOURCE and ``--simulate`` exclude each other: a simulated run
writes its data to ``--out DIR`` (as a CSV that can be given back as SOURCE), so the
positional argument is only ever an input.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from runtime.cliutil import add_json_flag, integer, number, output_stage, print_json, seed
from runtime.errors import ConfigError
from runtime.fileio import write_json
from runtime.units import BAR, P_ATM

L_PER_S_BAR = 1e-3 / BAR  # 1 l/(s*bar) in m^3/(s*Pa)
DEG = 180.0 / math.pi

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
        summary["truth"] = _valve_truth(params)
        summary["errors"] = ident.valve_errors(fit, params)
    summary["run_s"] = time.perf_counter() - start
    text = (
        f"valve: C = {summary['C']:.4g} l/(s bar), b = {fit.b:.4g}, dead band dc < "
        f"{fit.a0:.4g} + {fit.a1:.4g} s/kg * mdot_f0 ({summary['samples']} samples)"
    )

    def write(stage: Path) -> None:
        columns = data.columns() | {"mdot_f0": fit.mdot_f0, "flowing": fit.flowing}
        ident.write_csv(stage / "valve_data.csv", columns)
        write_json(stage / "valve_fit.json", summary)
        plot_valve(data, fit, stage / "valve_model.png", gas=params.gas, truth=summary.get("truth"))

    return _report(args, summary, text, write)


def valve_summary(fit, data) -> dict:
    """JSON-ready numbers of a valve fit: C in l/(s bar) and SI, b, a0, a1 [s/kg], ..."""
    return {
        "C": fit.C / L_PER_S_BAR,
        "C_si": fit.C,
        "b": fit.b,
        "a0": fit.a0,
        "a1": fit.a1,
        "line_spread": fit.line_spread,
        "margin": fit.margin,
        "bilinear_rms": fit.bilinear_rms,
        "mdot_sigma": fit.mdot_sigma,
        "samples": int(data.dc.size),
        "full_open": int(np.count_nonzero(data.dc == 1.0)),
        "decided": int(np.count_nonzero(fit.decided)),
        "units": {"C": "l/(s*bar)", "C_si": "m3/(s*Pa)", "a1": "s/kg", "mdot_sigma": "kg/s"},
    }


def _valve_truth(params) -> dict:
    v = params.valve
    return {"C": v.C / L_PER_S_BAR, "C_si": v.C, "b": v.b, "a0": v.a0, "a1": v.a1}


def plot_valve(data, fit, path: Path, *, gas, truth: dict | None = None) -> None:
    """Fig. 4 in three panels: the model over (dc, mdot_f0) with the dead band in red and
    the samples; a zoom on the dead band line; the dc = 1 samples against ISO 6358."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    import synthesis.plots  # noqa: F401  (selects the Agg backend)
    from synthesis.identify import valve_model_flow

    g = 1e3  # kg/s -> g/s
    m_top = 1.08 * float(np.max(fit.mdot_f0))
    dc_grid, m_grid = np.meshgrid(np.linspace(0.0, 1.0, 401), np.linspace(0.0, m_top, 201))
    flow = valve_model_flow(dc_grid, m_grid, fit)
    dead = np.where(dc_grid < fit.a0 + fit.a1 * m_grid, 1.0, np.nan)
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.0), constrained_layout=True)
    for ax, dc_max in ((axes[0], 1.0), (axes[1], 0.205)):
        mesh = ax.pcolormesh(dc_grid, m_grid * g, flow * g, cmap="plasma", shading="auto")
        ax.pcolormesh(
            dc_grid, m_grid * g, dead, cmap=ListedColormap(["#d62728"]), shading="auto", alpha=0.8
        )
        line_m = np.array([0.0, m_top])
        ax.plot(fit.a0 + fit.a1 * line_m, line_m * g, "w-", lw=1.5, label="fitted boundary")
        if truth is not None:
            ax.plot(truth["a0"] + truth["a1"] * line_m, line_m * g, "c--", lw=1.2, label="true")
        fl = fit.flowing
        ax.plot(data.dc[fl], fit.mdot_f0[fl] * g, "k.", ms=3, label="flowing sample")
        ax.plot(
            data.dc[~fl],
            fit.mdot_f0[~fl] * g,
            "o",
            mfc="none",
            mec="w",
            ms=3.5,
            mew=0.7,
            label="zero-flow sample",
        )
        ax.plot(
            data.dc[~fit.decided],
            fit.mdot_f0[~fit.decided] * g,
            "x",
            color="lime",
            ms=4,
            label=r"left out: $dc\,\dot m_{f0}$ < 8$\sigma$ noise",
        )
        ax.set_xlim(0.0, dc_max)
        ax.set_ylim(0.0, m_top * g)
        ax.set_xlabel("duty cycle dc [-]")
        ax.set_ylabel(r"$\dot m_{f0}$ (ISO 6358 fit at the measured pressures) [g/s]")
    fig.colorbar(mesh, ax=axes[:2], label=r"model $\dot m$ [g/s]", shrink=0.9)
    axes[0].set_title(r"eq. (3): $\dot m = dc\,\dot m_{f0}$, dead band red")
    axes[1].set_title(
        f"dead band: dc < {fit.a0:.4f} + {fit.a1:.2f} s/kg " + r"$\cdot\,\dot m_{f0}$"
    )
    axes[1].legend(loc="upper right", fontsize=8, facecolor="0.85")
    _plot_iso_fit(axes[2], data, fit, gas=gas, truth=truth)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_iso_fit(ax, data, fit, *, gas, truth: dict | None) -> None:
    """The dc = 1 flows against the upstream pressure, with the ISO 6358 fit (drawn at the
    median downstream pressure of those samples)."""
    from synthesis.identify import iso6358_standard

    full = data.dc == 1.0
    p_g = (data.p_up[full] - P_ATM) / BAR
    order = np.argsort(p_g)
    p_dn = np.median(data.p_down[full])
    p_up = np.linspace(p_dn * 1.001, float(np.max(data.p_up[full])) * 1.05, 200)
    curve = iso6358_standard(p_up, p_dn, fit.C, fit.b, gas)
    ax.plot(p_g[order], data.mdot[full][order] * 1e3, "ko", ms=4, label="measured, dc = 1")
    ax.plot((p_up - P_ATM) / BAR, curve * 1e3, "C0-", label="ISO 6358 fit")
    if truth is not None:
        true_curve = iso6358_standard(p_up, p_dn, truth["C_si"], truth["b"], gas)
        ax.plot((p_up - P_ATM) / BAR, true_curve * 1e3, "C1--", lw=1, label="true")
    ax.set_xlabel("upstream pressure [bar gauge] (outlet at ambient)")
    ax.set_ylabel(r"$\dot m_{f0}$ [g/s]")
    ax.set_title(f"ISO 6358: C = {fit.C / L_PER_S_BAR:.4f} l/(s bar), b = {fit.b:.4f}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)


# ----------------------------------------------------------------------------- arm


def run_arm(args: argparse.Namespace) -> int:
    """Identify eq. (4) from SOURCE or a simulated multisine experiment; print; return 0."""
    from runtime.physics.params import load_params
    from synthesis import identify as ident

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


def _eq4(fit) -> dict:
    """k [rad/bar], omega0 [rad/s], delta [-], T [s] of a fit of eq. (4) or (5)."""
    return {"k": fit.k * BAR, "omega0": fit.omega0, "delta": fit.delta, "T": fit.T}


def arm_summary(result) -> dict:
    """JSON-ready numbers of an ``identify_arm`` result: the reported model's k [rad/bar],
    omega0 [rad/s], delta, T [s]; ``linear``: the frequency-domain eq. (4) fit with its
    residuals; ``friction_fit`` (model friction): the friction estimates [bar units]."""
    est = result.est
    linear = result.linear
    summary = _eq4(result.fit) | {
        "model": result.model,
        "crest_factor": est.crest_factor,
        "lines": int(est.freqs.size),
        "alpha_peak": est.alpha_peak,
        "linear": _eq4(linear)
        | {"rms_log_mag": linear.rms_log_mag, "rms_phase_deg": linear.rms_phase * DEG},
        "units": {"k": "rad/bar", "omega0": "rad/s", "T": "s", "alpha_peak": "rad"},
    }
    if result.friction is not None:
        summary["friction_fit"] = _friction_summary(result.friction)
    return summary


def _friction_summary(fit) -> dict:
    """The friction estimates and residuals of a FrictionFit in bar units."""
    return {
        "Fc": fit.Fc / BAR,
        "sigma0": fit.sigma0 / BAR,
        "sigma1": fit.sigma1 / BAR,
        "offset": fit.offset,
        "rms": fit.rms,
        "rms_linear": fit.rms_linear,
        "nfev": fit.nfev,
        "converged": fit.converged,
        "fit_s": fit.fit_s,
        "units": {
            "Fc": "bar",
            "sigma0": "bar/rad",
            "sigma1": "bar*s/rad",
            "offset": "rad",
            "rms": "rad",
            "rms_linear": "rad",
            "fit_s": "s",
        },
    }


def arm_truth_and_errors(result, params) -> dict:
    """``truth``: the plant's eq. (4) and LuGre friction [bar units]; ``errors``: the
    reported fit minus truth (relative for k, omega0, delta; T [s]); ``errors_linear``:
    the same for the linear fit."""
    from synthesis.identify import arm_errors

    a, f = params.arm, params.friction
    truth = {"k": a.k * BAR, "omega0": a.omega0, "delta": a.delta, "T": a.delay}
    truth |= {
        "Fc": f.Fc / BAR,
        "Fs": f.Fs / BAR,
        "sigma0": f.sigma0 / BAR,
        "sigma1": f.sigma1 / BAR,
    }
    return {
        "truth": truth,
        "errors": arm_errors(result.fit, params),
        "errors_linear": arm_errors(result.linear, params),
    }


def _eq4_response(freqs, values: dict):
    """Eq. (4) at freqs [Hz] from summary-style values (k in rad/bar): (L,) [rad/bar]."""
    from synthesis.identify import second_order_delay

    eq4 = (values["k"], values["omega0"], values["delta"], values["T"])
    return second_order_delay(freqs, *eq4)


def frf_columns(est, summary: dict) -> dict[str, np.ndarray]:
    """The estimated response at the lines and the fits: f [Hz], G [rad/bar] re/im/abs/
    phase; fit_*: the reported model's eq. (4) (its linear part for model friction);
    linear_*: the frequency-domain eq. (4) fit."""
    measured = est.G * BAR
    columns = {
        "f_hz": est.freqs,
        "G_re": measured.real,
        "G_im": measured.imag,
        "G_abs": np.abs(measured),
        "G_phase_deg": np.unwrap(np.angle(measured)) * DEG,
    }
    for name, values in (("fit", summary), ("linear", summary["linear"])):
        model = _eq4_response(est.freqs, values)
        columns[f"{name}_abs"] = np.abs(model)
        columns[f"{name}_phase_deg"] = np.unwrap(np.angle(model)) * DEG
    return columns


def _db(G) -> np.ndarray:
    """Magnitude of G [rad/Pa] in dB re 1 rad/bar."""
    return 20.0 * np.log10(np.abs(G) * BAR)


def plot_bode(est, summary: dict, path: Path) -> None:
    """Fig. 6: Bode plot Delta p [bar] -> alpha [rad], estimated lines against eq. (4) with
    the reported fit (``summary`` of ``arm_summary``), the linear fit when the reported one
    is friction-aware, and the true plant's eq. (4) when ``summary`` has a ``truth``."""
    import matplotlib.pyplot as plt

    import synthesis.plots  # noqa: F401  (selects the Agg backend)

    f = np.geomspace(0.8 * est.freqs[0], 1.25 * est.freqs[-1], 400)
    curves = [(summary, "C0-", "fitted")]
    if summary["model"] == "friction":
        curves = [
            (summary, "C0-", "friction-aware fit, its eq. 4"),
            (summary["linear"], "C2-.", "linear fit of eq. 4"),
        ]
    if "truth" in summary:
        curves.append((summary["truth"], "k--", "true plant (eq. 4)"))
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 7), sharex=True, constrained_layout=True)
    ax_m.semilogx(est.freqs, _db(est.G), "o", color="C3", ms=4, label="estimated")
    ax_p.semilogx(est.freqs, np.unwrap(np.angle(est.G)) * DEG, "o", color="C3", ms=4)
    for values, style, label in curves:
        G = _eq4_response(f, values) / BAR
        ax_m.semilogx(f, _db(G), style, lw=1.3, label=label)
        ax_p.semilogx(f, np.unwrap(np.angle(G)) * DEG, style, lw=1.3)
    ax_m.set_ylabel(r"$|G|$ [dB re 1 rad/bar]")
    ax_m.set_title(
        f"{summary['model']}: k = {summary['k']:.3f} rad/bar, "
        f"$\\omega_0$ = {summary['omega0']:.2f} rad/s, $\\delta$ = {summary['delta']:.3f}, "
        f"T = {1e3 * summary['T']:.2f} ms (crest factor {est.crest_factor:.2f})"
    )
    ax_m.legend(loc="lower left")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        ax.grid(which="both", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
