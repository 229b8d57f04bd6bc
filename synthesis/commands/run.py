"""``synthesize run STUDY.toml --out OUT``: compare, tune, select and emit a controller."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from runtime.cliutil import (
    EXIT_NO_CANDIDATE,
    EXIT_PARTIAL,
    add_json_flag,
    output_stage,
    print_json,
    seed,
)
from runtime.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run a study: ranked comparison, report.html, metrics.parquet, controller artifact",
        description="Evaluate a study's candidates on the nonlinear jax plant (train and held-out "
        "seeds and parameter draws), tune one by gradient, rank on held-out runs, write "
        "OUT/report.html and OUT/metrics.parquet, and emit the chosen controller to "
        "OUT/controller after replaying it through the runtime. Exit 0 done, 2 bad input, "
        "3 no candidate met the study's requirements (the report says why), 5 partial: "
        "some tasks raised (named in OUT/summary.json's failed_tasks, with their inputs; "
        "their candidates are left out; --resume reruns only them). An envelope study "
        '([study] kind = "envelope", synthesis.envelope) sweeps a disturbance instead and '
        "writes OUT/summary.json, OUT/envelope.png and OUT/report.html (exit 0 also when no "
        "candidate survives a level: the summary says so).",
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
    p.add_argument(
        "--cluster",
        default=None,
        metavar="SPEC",
        help="run the evaluation's tasks on a Dask cluster: local:N (N worker processes "
        "here) or tcp://HOST:PORT (a running `dask scheduler`); overrides the study's "
        "[cluster] address; the numbers are the in-process run's, bit for bit",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="reuse the finished tasks of an interrupted or partial run of the same study "
        "into the same --out (kept in .OUT.tasks/ beside it, or OUT/tasks/); refused for "
        "another study's --out",
    )
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from synthesis.jaxsetup import compilation_cache_dir, enable_compilation_cache
    from synthesis.study import read_toml

    enable_compilation_cache(compilation_cache_dir())

    data = read_toml(args.study)
    kind = data.get("study", {}).get("kind", "compare")
    if kind == "envelope":
        _in_process(args, "an envelope study")
        return _run_envelope(args, data)
    if kind == "figure":
        if args.params is not None:
            raise ConfigError("--params", "applies to comparison studies; figures: [figure] params")
        _in_process(args, "a figure")
        return _run_figure(args, data)
    return _run_comparison(args, data)


def _in_process(args, what: str) -> None:
    """Refuse --cluster and --resume for a study kind that runs in-process only."""
    for flag, given in (("--cluster", args.cluster is not None), ("--resume", args.resume)):
        if given:
            raise ConfigError(flag, f"applies to comparison studies; {what} runs in-process")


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


def _with_params(args, data: dict) -> dict:
    """``data`` with ``[study] params`` from ``--params`` (relative to the working directory)."""
    if args.params is None:
        return data
    given = str(args.params)
    ref = given if given == "reference" else str(args.params.resolve())
    section = data.get("study", {})
    return {**data, "study": {**(section if isinstance(section, dict) else {}), "params": ref}}


def _run_envelope(args, data: dict) -> int:
    from synthesis.envelope import load_envelope, run_envelope

    study, spec = load_envelope(
        _with_params(args, data), base_dir=args.study.parent, quick=args.quick
    )
    if args.seed is not None:
        study = dataclasses.replace(study, seed=args.seed)
    with output_stage(args) as stage:
        summary = run_envelope(study, spec, stage, show_progress=not args.json)
    if args.json:
        print_json({**summary, "out": str(args.out)})
    else:
        for r in summary["candidates"]:
            edge = r["envelope_deg_s"]
            rates = " ".join(f"{x:4.2f}" for x in r["rates"])
            print(f"{r['name']:45s} {'-' if edge is None else f'{edge:g}':>6s}  {rates}")
        print(f"{summary['verdict']} -> {args.out}/report.html")
    return 0


def _run_comparison(args, data: dict) -> int:
    import contextlib
    import math
    import sys

    from synthesis.cluster import cluster_table, connect, dask_executor, parse_spec
    from synthesis.run import BaselineFailed, run_study
    from synthesis.study import study_from_mapping
    from synthesis.taskcache import TaskCache
    from synthesis.tasks import in_process, study_key

    table = cluster_table(data)
    spec = parse_spec(args.cluster) if args.cluster is not None else table.spec
    data = {k: v for k, v in data.items() if k != "cluster"}  # validated just above

    study = study_from_mapping(
        _with_params(args, data), base_dir=args.study.parent, quick=args.quick
    )
    if args.seed is not None:
        study = dataclasses.replace(study, seed=args.seed)
    with contextlib.ExitStack() as stack:
        executor = in_process if spec is None else dask_executor(stack.enter_context(connect(spec)))
        key = study_key(study, table.runs_per_task)
        cache = TaskCache.open(args.out, key, study.name, resume=args.resume)
        try:
            with output_stage(args) as stage:
                result = run_study(
                    study,
                    stage,
                    seed=study.seed,
                    show_progress=not args.json,
                    runs_per_task=table.runs_per_task,
                    executor=executor,
                    cache=cache,
                )
                cache.copy_into(stage)
        except BaselineFailed as exc:
            for f in exc.failures:
                print(f"task {f.name} failed: {f.error}; inputs {f.inputs}", file=sys.stderr)
            print(
                f"partial: the baseline {study.selection.baseline!r} has no metrics, so nothing "
                f"was written; finished tasks kept for --resume in {cache.directory}",
                file=sys.stderr,
            )
            return EXIT_PARTIAL
    cache.discard()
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
    for f in summary["failed_tasks"]:
        print(f"task {f['task']} failed: {f['error']}", file=sys.stderr)
    if summary["failed_tasks"]:
        print(f"partial: {len(summary['failed_tasks'])} task(s) failed", file=sys.stderr)
        return EXIT_PARTIAL
    if result.chosen is None:
        print(f"no controller emitted: {result.bar['verdict']}", file=sys.stderr)
        return EXIT_NO_CANDIDATE
    return 0
