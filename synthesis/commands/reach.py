"""``synthesize reach``: how hard a kick any valve-level controller could bring back."""

from __future__ import annotations

from pathlib import Path

from runtime.cliutil import add_json_flag, integer, number, print_json


def add_parser(sub) -> None:
    p = sub.add_parser(
        "reach",
        help="valve-level reachability of an envelope study's kick (casadi + IPOPT)",
        description="The largest pendulum kick some sequence of valve open fractions brings "
        "back on the study's nominal plant (runtime.physics, symbolic), with the loop's "
        "information delay, the arm inside its stops and a linear tail: IPOPT local optima "
        "from several starts, each replayed on the numpy plant (synthesis.reach_nonlinear).",
    )
    p.add_argument("study", type=Path, help='envelope study TOML ([study] kind = "envelope")')
    p.add_argument(
        "--horizon", type=number(0.05, 2.0, "s"), default=0.5,
        help="nonlinear phase [s] (default 0.5)",
    )  # fmt: skip
    p.add_argument(
        "--substeps",
        type=integer(1, 20),
        default=10,
        help="RK4 steps per 200 Hz tick (default 10, as studies/envelope.toml)",
    )
    p.add_argument("--out", type=Path, default=None, help="write summary.json there")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from runtime.fileio import json_ready, write_json
    from synthesis.envelope import load_envelope
    from synthesis.reach_nonlinear import study_reach
    from synthesis.study import read_toml

    study, spec = load_envelope(read_toml(args.study), base_dir=args.study.parent, quick=False)
    summary = json_ready(study_reach(study, spec, horizon_s=args.horizon, substeps=args.substeps))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_json(args.out / "summary.json", summary)
    if args.json:
        print_json(summary)
        return 0
    for row in summary["starts"]:
        s = row["start"]
        print(
            f"start {s['kick_deg_s']:g} deg/s, {s['rest_bar_g']:g} bar_g, duty {s['duty']:g}: "
            f"{row['status']}, kick {row['kick_deg_s']:.1f} deg/s at {row['rest_bar_g']:.2f} "
            f"bar_g, replay |alpha| <= {row['replay']['alpha_max_deg']:.1f} deg, |beta| <= "
            f"{row['replay']['beta_max_deg']:.1f} deg, tail "
            f"{'feasible' if row['replay']['tail_feasible'] else 'infeasible'}"
        )
    best = summary["kick_deg_s"]
    print(f"largest kick brought back: {'none' if best is None else f'{best:.0f} deg/s'} "
          f"({summary['note']})")  # fmt: skip
    return 0
