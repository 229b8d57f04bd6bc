"""``synthesize simulate SCENARIO.toml --out DIR``: an open-loop run, its trace and plot."""

from __future__ import annotations

from pathlib import Path

from runtime.cliutil import add_json_flag, output_stage, print_json, seed
from runtime.tables import write_parquet


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate an open-loop scenario (trace.parquet + trace.png)",
        description="Simulate an open-loop scenario file on the nonlinear plant and write "
        "OUT/trace.parquet (every tick: state, measurements, inputs) and OUT/trace.png.",
    )
    p.add_argument("scenario", type=Path, help="scenario TOML (see studies/scenarios/)")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output directory (replaced only if the workbench wrote it)",
    )
    p.add_argument("--seed", type=seed, default=None, help="sensor-noise seed (overrides the file)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses

    from synthesis.plots.trace import plot_trace
    from synthesis.scenario import load_scenario
    from synthesis.trace import run_scenario

    scenario = load_scenario(args.scenario)
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    columns, summary = run_scenario(scenario)
    with output_stage(args) as stage:
        write_parquet(columns, stage / "trace.parquet")
        plot_trace(
            columns, stage / "trace.png", title=f"{args.scenario.name} ({summary['pwm']} PWM)"
        )
    summary["out"] = str(args.out)
    if args.json:
        print_json(summary)
    else:
        print(
            f"simulated {summary['ticks']} ticks ({summary['status']}), compile "
            f"{summary['compile_s']:.2f} s, run {summary['run_s']:.3f} s -> {args.out}/trace.png"
        )
    return 0
