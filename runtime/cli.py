"""The ``deploy`` command: run an emitted controller artifact.

    deploy ARTIFACT_DIR [--plant sim] [--duration S] [--lockstep | --realtime] [--seed N] [--json]

Default: the in-process simulated plant (numpy), paced in real time with a one-line live
status on a terminal. ``--lockstep`` runs as fast as possible and deterministically.
Exit codes: 0 done (balanced or not, see the summary), 2 bad input (unreadable or invalid
artifact, unknown plant kind), 1 internal error.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from runtime.cliutil import add_json_flag, print_json, run_main
from runtime.errors import ConfigError

PLANTS = ("sim",)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="deploy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "artifact", type=Path, help="controller artifact directory (controller.json + .npz)"
    )
    p.add_argument("--plant", default="sim", help=f"plant interface: {', '.join(PLANTS)}")
    p.add_argument("--duration", type=float, default=10.0, help="run time [s]")
    pacing = p.add_mutually_exclusive_group()
    pacing.add_argument(
        "--lockstep", action="store_true", help="as fast as possible, deterministic"
    )
    pacing.add_argument("--realtime", action="store_true", help="paced at 200 Hz (the default)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulated plant")
    p.add_argument(
        "--substeps",
        type=int,
        default=None,
        help="plant integrator sub-steps per tick (default: the artifact's evaluation, "
        "or 2 in real time: the numpy plant costs ~1.4 ms per sub-step)",
    )
    p.add_argument("--beta0", type=float, default=5.0, help="initial pendulum deflection [deg]")
    add_json_flag(p)
    p.set_defaults(func=run)
    return p


def _status_line(k: int, rec: dict) -> None:
    if k % 20 == 0:
        sys.stderr.write(
            f"\rt={rec['t']:6.2f}s  alpha={math.degrees(rec['alpha']):+7.2f}deg  "
            f"beta={math.degrees(rec['beta']):+7.2f}deg  pA={(rec['p_a'] - 101325) / 1e5:5.2f}bar  "
            f"pB={(rec['p_b'] - 101325) / 1e5:5.2f}bar  late={rec['late_s'] * 1e3:5.2f}ms"
        )
        sys.stderr.flush()


def run(args) -> int:
    from runtime import artifact
    from runtime.loop import RunOptions, noise_rows, run_simulated
    from runtime.physics.params import reference_params
    from runtime.physics.plant import StepConfig

    if args.plant not in PLANTS:
        raise ConfigError("--plant", f"{args.plant!r} is not one of {PLANTS}")
    if not (math.isfinite(args.duration) and 0 < args.duration <= 3600):
        raise ConfigError("--duration", f"{args.duration!r} s is not in (0, 3600]")
    controller = artifact.load(args.artifact)
    realtime = not args.lockstep
    evaluation = controller.meta.get("evaluation", {})
    substeps = args.substeps or (2 if realtime else int(evaluation.get("substeps", 20)))
    if not 1 <= substeps <= 1000:
        raise ConfigError("--substeps", f"{substeps} is not in [1, 1000]")
    pwm = evaluation.get("pwm", "averaged")
    step = StepConfig(substeps=substeps, history=int(math.ceil(0.01 * 200 * substeps)) + 2, pwm=pwm)
    plant = reference_params()
    n_ticks = int(round(args.duration * controller.inner_hz))
    options = RunOptions(duration=args.duration, beta0=math.radians(args.beta0), realtime=realtime)
    live = _status_line if (realtime and sys.stderr.isatty() and not args.json) else None
    _, summary = run_simulated(
        controller, plant, step, noise_rows(args.seed, n_ticks), options=options, on_tick=live
    )
    if live:
        sys.stderr.write("\n")
    summary.update(
        {
            "controller": controller.name,
            "plant": args.plant,
            "realtime": realtime,
            "substeps": substeps,
        }
    )
    if args.json:
        print_json(summary)
    else:
        print(
            f"{controller.name}: balanced={summary['balanced']} "
            f"alpha p2p={summary['alpha_p2p_deg']} deg beta rms={summary['beta_rms_deg']} deg "
            f"ticks={summary['ticks']} late={summary['late_ticks']}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
