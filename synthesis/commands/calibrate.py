"""``synthesize calibrate``: the robot's identification experiments to a plant file.

Give each source with its kind's flag (no kind is guessed from a name), or ``--simulate
PLANT.toml`` to run the experiments on PLANT.toml as the hidden robot and calibrate from
the data they write. Writes ``--out DIR``: plant.toml, report.html, one PNG per fit (and
with --simulate, data/valve.csv, data/arm.csv, data/steps.csv).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from runtime.cliutil import add_json_flag, integer, number, output_stage, print_json, seed
from runtime.errors import ConfigError

HELP = """\
Identify the plant from its experiments and write a complete plant file.

Sources (any subset, each at most once):
  --valve FILE  static valve data (paper Fig. 4): valve.C, b (ISO 6358) and the dead
                band line a0, a1 of eq. (3);
  --arm FILE    arm multisine (Fig. 6): arm.k, omega0, delta, delay (T of eq. (4) minus
                the prior capture latency) and friction.Fc, sigma0, sigma1 (Fs: prior
                ratio Fs/Fc);
  --steps FILE  pressure-step log (Fig. 8): bladder.V0 (kappa/V0), bypass.C (rows with
                the bypass open), supply.p_src, sensors.pressure_sigma. Columns: t,
                p_src, p_a, p_b [Pa abs], alpha [rad], dc_1..dc_4 (valves source->A,
                A->ambient, source->B, B->ambient), bypass (0/1); one row per PWM period.
  --log FILE    closed-loop balancing log (the MCAP of deploy --log, or CSV: t, p_src,
                p_a, p_b, alpha, beta, dc_1..dc_4), with --artifact DIR, the controller
                it ran (its replay must reproduce the logged duties): the jax plant,
                driven by those duties, is fitted to it over 0.2 s windows from the
                logged state (multiple shooting; Gauss-Newton trust region on a jax.jvp
                Jacobian): dead band a0, a1, friction Fc, Fs, sigma0, sigma1, V0,
                arm.delay and sensors.mocap_latency, with the other sources' estimates
                as priors; what the log does not pin keeps the earlier estimate;
                refused (exit 2, file and field named) for gaps, stuck sensors, a
                supervisor trip, a missing or mismatching artifact, too short a log.
Every other entry keeps the prior's value (--prior, default the reference plant), and
its source says so. Identified entries carry ci95 = [lo, hi] (95% interval).

--simulate PLANT.toml: PLANT.toml plays the hidden robot, the whole loop runs: the main
study (studies/paper.toml) on its own plant gives the default artifact (DIR/default_study);
on PLANT.toml the three experiments and a balancing log of that artifact run with sensor
noise (--seed), through the numpy plant and the runtime loop (DIR/data); they are
calibrated from alone; the study is re-run on DIR/plant.toml (DIR/study) and its
controller deployed against PLANT.toml. --json adds each parameter's truth and
predicted_alpha_p2p_deg, deployed_alpha_p2p_deg, default_artifact_alpha_p2p_deg.
--simulate with --artifact DIR: DIR is the default artifact (the controller the robot ran
before calibrating; the main study is then run once, on the calibrated plant).
--quick: shorter experiments (5 s multisine period, 6 periods averaged; 0.5 s pressure
steps; 6 s balancing log) and the study's --quick form.
Exit 0 done, 2 bad input (the file and the field named; nothing written)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="identify a plant file from valve, arm and pressure-step data",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from synthesis.calibrate import SOURCE_KINDS

    for kind in SOURCE_KINDS:
        p.add_argument(f"--{kind.name}", type=Path, default=None, metavar="FILE", help=kind.help)
    p.add_argument("--prior", type=Path, default=None, help="prior plant TOML (reference)")
    p.add_argument(
        "--artifact",
        type=Path,
        default=None,
        metavar="DIR",
        help="--log: the controller it ran; --simulate: the default artifact",
    )
    p.add_argument("--simulate", type=Path, default=None, metavar="PLANT.toml")
    p.add_argument("--quick", action="store_true", help="--simulate: shorter experiments")
    p.add_argument(
        "--no-loop",
        action="store_true",
        help="--simulate: the open-loop experiments only (no balancing log, no studies)",
    )
    p.add_argument("--seed", type=seed, default=None, help="--simulate: noise seed (0)")
    hertz = number(0.0, 100.0, "Hz", open_lo=True)
    p.add_argument(
        "--period",
        type=number(0.0, 3600.0, "s", open_lo=True),
        default=10.0,
        help="--arm: multisine period [s] (%(default)s)",
    )
    p.add_argument(
        "--average", type=integer(3, 1000), default=12, help="--arm: periods averaged (%(default)s)"
    )
    p.add_argument(
        "--discard",
        type=integer(0, 1000),
        default=1,
        help="--arm: leading periods dropped (%(default)s)",
    )
    p.add_argument("--fmin", type=hertz, default=0.1, help="--arm: lowest line [Hz] (%(default)s)")
    p.add_argument("--fmax", type=hertz, default=4.0, help="--arm: highest line [Hz] (%(default)s)")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output directory (replaced only if the workbench wrote it)",
    )
    add_json_flag(p)
    p.set_defaults(func=run)


def _summary(cal, truth, elapsed: float) -> dict:
    """JSON: parameters (identified, SI: value, ci_low, ci_high, truth, source), the
    entries left at the prior, the plant file."""
    si_truth = truth.as_dict() if truth is not None else {}
    params = {}
    for key, e in cal.estimates.items():
        params[key] = {
            "value": e.value,
            "ci_low": None if e.ci is None else e.ci[0],  # None: derived, no interval
            "ci_high": None if e.ci is None else e.ci[1],
            "truth": si_truth.get(key, math.nan),
            "source": e.source,
        }
        if truth is None:
            del params[key]["truth"]
    prior_kept = [
        f"{g}.{k}" for g, t in cal.mapping.items() for k in t if f"{g}.{k}" not in cal.estimates
    ]
    summary = {
        "parameters": params,
        "prior_kept": prior_kept,
        "sources": {k: r.path.name for k, r in cal.results.items()},
        "run_s": elapsed,
    }
    if "log" in cal.results:  # the closed-loop fit's identifiability (log alone)
        info = cal.results["log"].identifiability
        summary["closed_loop"] = {
            "windows": int(cal.results["log"].starts.size),
            "residual_variance_ratio": info["s2"],
            "fisher_relative_eigenvalues": info["relative_eigenvalues"],
            "log_alone_rel_halfwidth_95": info["log_alone_rel_halfwidth"],
            "pinned_by_log": info["pinned"],
            "optimizer": info["optimizer"],
            "limit_cycle": cal.results["log"].validation,
        }
    return summary


def run(args: argparse.Namespace) -> int:
    from runtime import artifact
    from runtime.physics.params import load_params
    from synthesis.calibrate import SOURCE_KINDS, calibrate, simulate_and_calibrate
    from synthesis.calibrate.arm import ArmSettings
    from synthesis.calibrate.sources import Settings
    from synthesis.jaxsetup import compilation_cache_dir, enable_compilation_cache

    enable_compilation_cache(compilation_cache_dir())  # the fits and the studies it runs
    paths = {k.name: getattr(args, k.name) for k in SOURCE_KINDS if getattr(args, k.name)}
    began = time.perf_counter()
    if args.simulate is not None:
        if paths or args.prior is not None:
            given = next(iter(paths), "prior")
            raise ConfigError(f"--{given}", "--simulate writes its own data: give no sources")
        if args.artifact is not None:
            if args.no_loop:
                raise ConfigError("--artifact", "--no-loop runs no balancing log: leave it out")
            artifact.load(args.artifact)  # refused before anything runs (exit 2)
        truth = load_params(args.simulate)
        with output_stage(args) as stage:
            cal, loop = simulate_and_calibrate(
                args.simulate,
                stage,
                seed=args.seed or 0,
                quick=args.quick,
                loop=not args.no_loop,
                default_artifact=args.artifact,
            )
    else:
        if not paths:
            names = ", ".join(f"--{k.name}" for k in SOURCE_KINDS)
            raise ConfigError("sources", f"none given: give one or more of {names}, or --simulate")
        for flag in ("seed", "quick", "no_loop"):
            if getattr(args, flag) not in (None, False):
                raise ConfigError(
                    f"--{flag.replace('_', '-')}",
                    "only applies with --simulate (fits are deterministic)",
                )
        if args.artifact is not None and "log" not in paths:
            raise ConfigError("--artifact", "only applies with --log (the controller it ran)")
        truth, loop = None, {}
        arm = ArmSettings(args.period, args.average, args.discard, args.fmin, args.fmax)
        settings = Settings(arm=arm, artifact=args.artifact)
        with output_stage(args) as stage:
            cal = calibrate(paths, stage, prior_path=args.prior, settings=settings)
    summary = _summary(cal, truth, time.perf_counter() - began) | loop | {"out": str(args.out)}
    if args.json:
        print_json(summary)
    else:
        for key, p in summary["parameters"].items():
            ci = "" if p["ci_low"] is None else f"  [{p['ci_low']:.6g}, {p['ci_high']:.6g}]"
            print(f"{key:24s} {p['value']:.6g}{ci} (SI)")
        print(f"{len(summary['prior_kept'])} entries kept at the prior -> {args.out}/plant.toml")
        for key in ("predicted", "deployed", "default_artifact"):
            if f"{key}_alpha_p2p_deg" in summary:
                print(f"{key} alpha p2p: {summary[f'{key}_alpha_p2p_deg']} deg")
    return 0
