"""``synthesize linearize``: the LTI model at the upright trim, against the paper's eq. (7)."""

from __future__ import annotations

from pathlib import Path

from runtime.cliutil import add_json_flag, print_json


def add_parser(sub) -> None:
    p = sub.add_parser(
        "linearize",
        help="linearise arm + pendulum at the upright trim (paper coordinates)",
        description="Exact Jacobians (jax) of the arm and pendulum at the upright trim, in "
        "the paper's normalised coordinates, compared entry by entry with eq. (7).",
    )
    p.add_argument(
        "--params", type=Path, default=None, help="plant parameter TOML (default: reference)"
    )
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from runtime.physics.params import load_params
    from synthesis.linearize import compare_with_paper, linearize

    sys = linearize(load_params(args.params))
    rows = compare_with_paper(sys)
    if args.json:
        print_json({"A": sys.A, "B": sys.B, "C": sys.C, "D": sys.D, "vs_paper_eq7": rows})
        return 0
    print("entry      ours       paper (eq. 7)   rel. diff")
    for r in rows:
        print(
            f"{r['entry']:5s} {r['ours']:11.4f} {r['paper']:11.4f}   {100 * r['rel_diff']:7.2f} %"
        )
    return 0
