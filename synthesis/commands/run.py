"""``synthesize run STUDY.toml --out OUT``: compare, tune, select and emit a controller."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from runtime.cliutil import EXIT_NO_CANDIDATE, add_json_flag, output_stage, print_json, seed
from runtime.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run a study: ranked comparison, report.html, metrics.parquet, controller artifact",
        description="Evaluate a study's candidates on the nonlinear jax plant (train and held-out "
        "seeds and parameter draws), tune one by gradient, rank on held-out runs, write "
        "OUT/report.html and OUT/metrics.parquet, and emit the chosen controller to "
        "OUT/controller after replaying it through the runtime. Exit 0 done, 2 bad input, "
        "3 no candidate met the study's requirements (the report says why).",
    )
    p.add_argument("study", type=Path, help="study TOML (default main job: studies/paper.toml)")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output directory (replaced only if the workbench wrote it)",
    )
    p.add_argument(
        "--quick", action="store_true", help="reduced study for CI (well under a minute)"
    )
    p.add_argument("--seed", type=seed, default=None, help="study seed (overrides the file)")
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        help="plant TOML or 'reference' (overrides the study's [study] params), e.g. the "
        "plant.toml of `synthesize calibrate`",
    )
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from synthesis.study import read_toml

    data = read_toml(args.study)
    if data.get("study", {}).get("kind", "compare") == "figure":
        if args.params is not None:
            raise ConfigError("--params", "applies to comparison studies; figures: [figure] params")
        return _run_figure(args, data)
    return _run_comparison(args, data)


def _run_figure(args, data) -> int:
    from synthesis.figures import prepare, run_figure

    module, name, settings, seed = prepare(data)
    if args.quick and hasattr(module, "quick"):
        settings = module.quick(settings)
    with output_stage(args) as stage:
        summary = run_figure(
            module, name, settings, seed=seed if args.seed is None else args.seed, out=stage
        )
    if args.json:
        print_json(summary)
    else:
        print(f"{name}: computed in {summary['compute_s']:.1f} s -> {args.out}/{name}.png")
    return 0


def _run_comparison(args, data: dict) -> int:
    import math
    import sys

    from synthesis.run import run_study
    from synthesis.study import study_from_mapping

    if args.params is not None:  # as [study] params, but relative to the working directory
        given = str(args.params)
        ref = given if given == "reference" else str(args.params.resolve())
        table = data.get("study", {})
        data = {**data, "study": {**(table if isinstance(table, dict) else {}), "params": ref}}
    study = study_from_mapping(data, base_dir=args.study.parent, quick=args.quick)
    if args.seed is not None:
        study = dataclasses.replace(study, seed=args.seed)
    with output_stage(args) as stage:
        result = run_study(study, stage, seed=study.seed, show_progress=not args.json)
    summary = {**result.summary, "out": str(args.out)}  # OUT/summary.json, plus OUT
    if args.json:
        print_json(summary)
    else:
        print(
            f"{'#':>3s} {'candidate':45s} {'balanced':>8s} {'a p2p deg':>9s} "
            f"{'b rms deg':>9s} {'air g':>7s}"
        )
        for i, r in enumerate(result.ranked[:15], 1):
            h = r.heldout
            flag = "" if r.qualified else "  (fails)"
            cells = [
                f"{v:{w}.2f}"
                if math.isfinite(v)
                else f"{'-':>{w}s}"  # -: undefined, why in summary.json
                for v, w in (
                    (h["balanced_rate"].mean, 8),
                    (h["alpha_p2p_deg"].mean, 9),
                    (h["beta_rms_deg"].mean, 9),
                    (h["air_g"].mean, 7),
                )
            ]
            print(f"{i:3d} {r.name:45s} {' '.join(cells)}{flag}")
        print(f"chosen: {result.chosen}; {result.bar['verdict']}")
        print(f"total {result.timings['total_s']:.1f} s -> {args.out}/report.html")
    if result.chosen is None:
        print(f"no controller emitted: {result.bar['verdict']}", file=sys.stderr)
        return EXIT_NO_CANDIDATE
    return 0
