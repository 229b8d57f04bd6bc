"""``deploy bench ARTIFACT``: a real-time run of the loop, its timing figures.

A 10 s run at 200 Hz against the in-process simulated plant (2 sub-steps per tick), paced
to absolute deadlines. Reported: tick lateness (start minus deadline) p50 / p99 / max, and
the per-tick compute time of the supervisor and controllers (the simulated plant's own
step excluded) p99 on outer-loop (LQG) ticks and on inner-only ticks. Targets: lateness
p99 <= 50 us, compute p99 <= 200 us on LQG ticks.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from runtime.cliutil import add_json_flag, print_json, run_main


def _run(args) -> int:
    from runtime import artifact
    from runtime.loop import SimPlant, noise_rows, realtime_priority, run
    from runtime.physics.params import reference_params
    from runtime.physics.plant import StepConfig

    controller = artifact.load(args.artifact)
    plant = reference_params()
    step = StepConfig(substeps=2, history=6, pwm="averaged")
    n = int(round(args.duration * controller.inner_hz))
    sim = SimPlant(plant, step, noise_rows(args.seed, n), beta0=math.radians(5.0))
    with realtime_priority() as spin:
        _, s = run(controller, sim, n_ticks=n, realtime=True, p0=plant.gas.p0, spin=spin)
    summary = {
        "ticks": s["ticks"],
        "late_ticks_over_0_5ms": s["late_ticks"],
        "lateness_p50_us": s["lateness_p50_us"],
        "lateness_p99_us": s["lateness_p99_us"],
        "lateness_max_us": s["lateness_max_us"],
        "compute_p99_us_lqg": s["compute_p99_us_outer_ticks"],
        "compute_p99_us_inner": s["compute_p99_us_inner_ticks"],
        "compute_p99_us_mpc": None,  # no MPC artifact kind yet (see README)
        "max_consecutive_outer_overruns": s["max_consecutive_outer_overruns"],
        "balanced": s["balanced"],
    }
    if args.json:
        print_json(summary)
    else:
        for key, value in summary.items():
            print(f"{key:32s} {value}")
        print("targets: lateness p99 <= 50 us, compute p99 <= 200 us (LQG ticks)")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="deploy bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("artifact", type=Path, help="controller artifact directory")
    p.add_argument("--duration", type=float, default=10.0, help="run time [s]")
    p.add_argument("--seed", type=int, default=0)
    add_json_flag(p)
    p.set_defaults(func=_run)
    return run_main(p, argv)
