"""Interval coverage of the calibration with a balancing log, over noise seeds (README,
"Calibration": the coverage table of the closed-loop fit).

Per seed s, on ``tests/data/hidden_plant.toml`` as the robot: the ``--quick`` open-loop
experiments (valve seed s, arm multisine s + 1, pressure steps s + 2) and a 6 s balancing
log of ``tests/data/lqg-aware-artifact`` (seed s + 3), then all four sources calibrated
together (``synthesis.calibrate.sources.run_sources``, as ``synthesize calibrate``).
For every parameter the log source fits, one JSON line per seed goes to stdout: the final
estimate, its 95 % interval, the truth, whether the log pinned it, and the fit's time.
A summary (covered / seeds per parameter) follows on stderr.

    python docs/calibration_coverage.py --seeds 0-19 --work DIR > coverage.jsonl

DIR keeps each seed's data (reused when present). The fits run one after another with
BLAS on one thread, as ``synthesize`` runs them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from threadpoolctl import threadpool_limits

from synthesis.jaxsetup import enable_float64

ROOT = Path(__file__).resolve().parents[1]
HIDDEN = ROOT / "tests/data/hidden_plant.toml"
ARTIFACT = ROOT / "tests/data/lqg-aware-artifact"
LOG_SECONDS = 6.0
LOG_KEYS = (
    "valve.a0", "valve.a1", "friction.Fc", "friction.Fs", "friction.sigma0",
    "friction.sigma1", "bladder.V0", "arm.delay", "sensors.mocap_latency",
)  # fmt: skip


def seed_range(text: str) -> list[int]:
    """'0-19' or '3' or '1,4,7' -> the seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds += range(int(lo), int(hi or lo) + 1)
    return seeds


def simulate_data(folder: Path, seed: int) -> dict[str, Path]:
    """Write the seed's three quick experiments and its balancing log under ``folder``."""
    from runtime.physics.params import load_params
    from synthesis.calibrate.experiments import simulate_balancing
    from synthesis.calibrate.pipeline import QUICK_ARM, QUICK_STEPS, write_experiments

    log = folder / "balancing.mcap"
    paths = {k: folder / f"{k}.csv" for k in ("valve", "arm", "steps")} | {"log": log}
    if all(p.exists() for p in paths.values()):
        return paths
    hidden, prior = load_params(HIDDEN), load_params(None)
    paths = write_experiments(hidden, prior, folder, seed=seed, arm=QUICK_ARM, steps=QUICK_STEPS)
    paths["log"] = log
    summary = simulate_balancing(hidden, ARTIFACT, log, seconds=LOG_SECONDS, seed=seed + 3)
    if not (summary["end_reason"] == "completed" and summary["balanced"]):
        raise RuntimeError(f"seed {seed}: the balancing log did not balance: {summary}")
    return paths


def calibrate_seed(paths: dict[str, Path]) -> dict:
    """All four sources calibrated together: the log's estimates over the earlier ones."""
    from runtime.physics.params import load_params
    from synthesis.calibrate.pipeline import QUICK_ARM
    from synthesis.calibrate.sources import Settings, run_sources

    truth = load_params(HIDDEN).as_dict()
    start = time.perf_counter()
    results, estimates = run_sources(
        paths, load_params(None), Settings(arm=QUICK_ARM, artifact=ARTIFACT)
    )
    seconds = time.perf_counter() - start
    log = results["log"]
    pinned = {e.key for e in log.estimates}
    rows = {}
    for key in LOG_KEYS:
        e = estimates.get(key)
        if e is None or e.ci is None:
            continue  # no interval: the prior, or Fs from the arm's Fc and the prior ratio
        lo, hi = e.ci
        rows[key] = {
            "value": e.value, "ci_low": lo, "ci_high": hi, "truth": truth[key],
            "covers": bool(lo <= truth[key] <= hi), "from_log": key in pinned,
        }  # fmt: skip
    optimizer = log.identifiability["optimizer"]
    return {"seconds": seconds, "optimizer": optimizer, "parameters": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=seed_range, default=seed_range("0-19"))
    parser.add_argument("--work", type=Path, required=True, help="folder for the seeds' data")
    args = parser.parse_args()
    enable_float64()
    covered: dict[str, list[bool]] = {}
    with threadpool_limits(limits=1, user_api="blas"):
        for seed in args.seeds:
            row = {"seed": seed} | calibrate_seed(simulate_data(args.work / f"seed{seed}", seed))
            print(json.dumps(row), flush=True)
            for key, p in row["parameters"].items():
                covered.setdefault(key, []).append(p["covers"])
    for key, hits in covered.items():
        print(f"{key:24s} covers {sum(hits)}/{len(hits)}", file=sys.stderr)


if __name__ == "__main__":
    main()
