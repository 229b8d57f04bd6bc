"""``deploy bench ARTIFACT [ARTIFACT ...]``: real-time runs of the loop, their timing figures.

For each artifact a 10 s run at 200 Hz against the in-process simulated plant (2 sub-steps
per tick), paced to absolute deadlines. Reported: tick lateness (start minus deadline)
p50 / p99 / max, and the per-tick compute time of the supervisor and controllers (the
simulated plant's own step excluded) p99 on outer-loop ticks (LQG, MPC or NMPC, by the
artifact's kind; p50 too for the NMPC) and on inner-only ticks. Targets: lateness p99 <= 50
us, compute p99 <= 200 us on LQG ticks and <= 1 ms on MPC ticks; an NMPC (issue 14) at most
1 % fallbacks (overruns of its 2 ms limit or failed ticks). Give one artifact per kind to
get each. A run that ends in a safe state (a supervisor trip, e.g. on overruns) is named in
``runs`` with its end and tick count, and the command exits 4, as ``deploy`` does: its
figures cover only the ticks before the trip.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from runtime.cliutil import EXIT_SAFE_STOP, add_json_flag, print_json, run_main, seed
from runtime.errors import ConfigError


def _bench_one(path: Path, *, duration: float, seed: int) -> dict:
    from runtime import artifact
    from runtime.loop import SimPlant, noise_rows, realtime_priority, run
    from runtime.physics.params import reference_params
    from runtime.physics.plant import StepConfig

    controller = artifact.load(path)
    plant = reference_params()
    step = StepConfig.covering(2)
    n = int(round(duration * controller.inner_hz))
    if n < 1:
        raise ConfigError("--duration", f"{duration!r} s is shorter than one tick of {path}")
    sim = SimPlant(plant, step, noise_rows(seed, n), beta0=math.radians(5.0))
    with realtime_priority() as spin:
        _, s = run(controller, sim, n_ticks=n, realtime=True, p0=plant.gas.p0, spin=spin)
    return {"kind": controller.kind, "artifact": str(path), "ticks_planned": n, **s}


def _run(args) -> int:
    if not (math.isfinite(args.duration) and 0.0 < args.duration <= 3600.0):
        raise ConfigError(
            "--duration", f"{args.duration!r} s is not in (0, 3600]; give e.g. --duration 10"
        )
    runs = [_bench_one(p, duration=args.duration, seed=args.seed) for p in args.artifacts]
    by_kind = {r["kind"]: r for r in runs}
    nmpc = by_kind.get("nmpc", {})
    lateness = np.concatenate([[r["lateness_p99_us"]] for r in runs])
    summary = {
        "runs": [
            {k: r[k] for k in ("artifact", "kind", "end_reason", "ticks", "ticks_planned")}
            for r in runs
        ],
        "completed": all(r["end_reason"] == "completed" for r in runs),
        "ticks": sum(r["ticks"] for r in runs),
        "late_ticks_over_0_5ms": sum(r["late_ticks"] for r in runs),
        "lateness_p50_us": max(r["lateness_p50_us"] for r in runs),
        "lateness_p99_us": float(np.max(lateness)),
        "lateness_max_us": max(r["lateness_max_us"] for r in runs),
        "compute_p99_us_lqg": by_kind.get("lqg", {}).get("compute_p99_us_outer_ticks"),
        "compute_p99_us_mpc": by_kind.get("mpc", {}).get("compute_p99_us_outer_ticks"),
        "compute_p99_us_inner": max(r["compute_p99_us_inner_ticks"] for r in runs),
        "mpc_fallbacks": by_kind.get("mpc", {}).get("mpc_fallbacks"),
        "compute_p50_us_nmpc": nmpc.get("compute_p50_us_outer_ticks"),
        "compute_p99_us_nmpc": nmpc.get("compute_p99_us_outer_ticks"),
        "nmpc_fallbacks": nmpc.get("mpc_fallbacks"),
        "nmpc_fallback_rate": nmpc["mpc_fallbacks"] / nmpc["mpc_solves"] if nmpc else None,
        "max_consecutive_outer_overruns": max(r["max_consecutive_outer_overruns"] for r in runs),
        "balanced": all(r["balanced"] for r in runs),
    }
    if args.json:
        print_json(summary)
    else:
        for key, value in summary.items():
            if key != "runs":
                print(f"{key:32s} {value}")
        print(
            "targets: lateness p99 <= 50 us; compute p99 <= 200 us (LQG), <= 1 ms (MPC ticks); "
            "NMPC fallbacks <= 1 %"
        )
    stopped = [r for r in runs if r["end_reason"] != "completed"]
    for r in stopped:
        print(
            f"deploy bench: {r['artifact']} ended in a safe state at tick {r['ticks']} of "
            f"{r['ticks_planned']} ({r['end_reason']}: {r['end_detail']}); its figures cover "
            "only those ticks",
            file=sys.stderr,
        )
    return EXIT_SAFE_STOP if stopped else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="deploy bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("artifacts", type=Path, nargs="+", help="controller artifact directories")
    p.add_argument("--duration", type=float, default=10.0, help="run time [s], in (0, 3600]")
    p.add_argument("--seed", type=seed, default=0, help="sensor-noise seed (>= 0)")
    add_json_flag(p)
    p.set_defaults(func=_run)
    return run_main(p, argv)
