"""``synthesize emit --controller NAME --out DIR``: write a deployable controller artifact."""

from __future__ import annotations

from pathlib import Path

from runtime.cliutil import add_json_flag, integer, number, output_stage, print_json, seed
from runtime.errors import ConfigError

EMITTABLE = ("lqg-paper", "lqg-aware", "mpc", "nmpc")  # synthesis.study.EMITTABLE
SOLVERS = ("daqp", "osqp")  # runtime.artifact.SOLVERS, not imported: the CLI starts lazily


def add_parser(sub) -> None:
    p = sub.add_parser(
        "emit",
        help="emit a controller artifact (replayed through the runtime loop first)",
        description="Design a controller, evaluate it on the jax closed loop, write it through "
        "the runtime's artifact save(), and check that the runtime's numpy loop reproduces "
        "the jax trace of the same seed (max |dbeta| <= 1e-6 rad; an MPC on OSQP, whose "
        "input is accurate to its tolerance only, is reported, not checked). An NMPC's tick "
        "is generated as C by casadi and compiled (gcc); both engines run that library.",
    )
    p.add_argument("--controller", required=True, choices=EMITTABLE)
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="artifact directory (replaced only if the workbench wrote it)",
    )
    p.add_argument("--seed", type=seed, default=0, help="noise seed of the replay (0)")
    p.add_argument(
        "--duration",
        type=number(0.0, 60.0, "s", open_lo=True),
        default=5.0,
        help="replay length [s], in (0, 60] (5)",
    )
    p.add_argument(
        "--jitter-bar",
        type=number(0.0, 0.5, "bar"),
        default=0.04,
        help="jitter amplitude [bar], in [0, 0.5] (paper: 0.04)",
    )
    p.add_argument(
        "--substeps",
        type=integer(1, 100),
        default=5,
        help="plant sub-steps per tick in the replay, in [1, 100] (5)",
    )
    p.add_argument(
        "--solver",
        choices=SOLVERS,
        default=None,
        help="QP solver of an MPC artifact (--controller mpc only; default daqp)",
    )
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from runtime.loop import RunOptions
    from runtime.physics.params import reference_params
    from runtime.physics.plant import StepConfig
    from synthesis.candidates import artifact_parts, outer_design, pressure_loop
    from synthesis.emit import emit
    from synthesis.study import Candidate

    if args.solver is not None and args.controller != "mpc":
        raise ConfigError("solver", f"applies to --controller mpc only, not {args.controller!r}")
    plant = reference_params()
    candidate = Candidate(
        name=args.controller, design=args.controller, jitter_amp=args.jitter_bar * 1e5
    )
    law = outer_design(candidate).law
    parts = artifact_parts(candidate, plant, law)  # the (N)MPC's problem and code
    pressure = pressure_loop(candidate, plant)
    step = StepConfig.covering(args.substeps)
    with output_stage(args) as stage:
        controller, replay = emit(
            stage,
            name=args.controller,
            law=law,
            pressure=pressure,
            plant=plant,
            step=step,
            compute_delay_ticks=1,
            seed=args.seed,
            options=RunOptions(duration=args.duration),
            metrics={},
            solver=args.solver,
            **parts,
        )
    summary = {
        "artifact": str(args.out),
        "controller": controller.name,
        "solver": controller.solver,
        "max_abs_dbeta_rad": replay.max_abs_dbeta,
        **replay.summary,
    }
    if args.json:
        print_json(summary)
    else:
        print(
            f"emitted {controller.name} -> {args.out} "
            f"(replay max |dbeta| = {replay.max_abs_dbeta:.2e} rad)"
        )
    return 0
