"""Calibrate from data files (``calibrate``), or run the experiments on a plant that plays
the hidden robot, write their data, calibrate from those alone and close the loop through
the main study (``simulate_and_calibrate``, see ``endtoend``). Everything is written
under one output directory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime import artifact
from runtime.physics.params import PlantParams, load_params
from synthesis import identify as ident
from synthesis.calibrate import endtoend
from synthesis.calibrate.arm import ArmSettings
from synthesis.calibrate.estimate import Estimate
from synthesis.calibrate.experiments import (
    StepSettings,
    simulate_arm,
    simulate_balancing,
    simulate_steps,
)
from synthesis.calibrate.plantfile import calibrated_mapping, from_si, write_plant
from synthesis.calibrate.report import write_report
from synthesis.calibrate.sources import Settings, run_sources

QUICK_ARM = ArmSettings(period=5.0, n_average=6, n_discard=1, f_min=0.2, f_max=4.0)
QUICK_STEPS = StepSettings(hold_s=0.5)


@dataclass(frozen=True)
class Calibration:
    """results: per source kind; estimates: by dotted key; plant: the written plant file
    loaded back; mapping: its entries (file units); plant_path: where it is."""

    results: dict[str, Any]
    estimates: dict[str, Estimate]
    plant: PlantParams
    mapping: dict
    plant_path: Path


def calibrate(
    paths: dict[str, Path],
    out: Path,
    *,
    prior_path: Path | None = None,
    settings: Settings | None = None,
    truth: PlantParams | None = None,
    header: str = "",
) -> Calibration:
    """Run the sources (kind -> file), write ``out/plant.toml`` and ``out/report.html``
    (with ``truth`` shown beside the values where given)."""
    prior = load_params(prior_path)
    results, estimates = run_sources(paths, prior, settings or Settings())
    mapping, _ = calibrated_mapping(prior_path, estimates)
    files = ", ".join(f"--{k} {p.name}" for k, p in paths.items())
    text = (
        f"Calibrated plant written by `synthesize calibrate` from {files}.\n"
        f"Prior: {'the reference plant' if prior_path is None else prior_path.name}. "
        "Identified entries carry ci95 = [lo, hi] (95% interval, the entry's unit)."
    )
    plant_path = out / "plant.toml"
    plant = write_plant(plant_path, mapping, text + (f"\n{header}" if header else ""))
    write_report(out, results, mapping, _truth_mapping(truth, mapping) if truth else None)
    return Calibration(results, estimates, plant, mapping, plant_path)


def _truth_mapping(truth: PlantParams, mapping: dict) -> dict:
    """The truth's values in the units of ``mapping``."""
    import dataclasses

    si = truth.as_dict()
    units = {
        f"{g.name}.{f.name}": f.metadata["unit"]
        for g in dataclasses.fields(truth)
        if g.name != "provenance"
        for f in dataclasses.fields(getattr(truth, g.name))
    }
    return {
        group: {
            key: {
                "value": from_si(
                    f"{group}.{key}", si[f"{group}.{key}"], e["unit"], units[f"{group}.{key}"]
                )
            }
            for key, e in table.items()
        }
        for group, table in mapping.items()
    }


BALANCE_S = {False: 10.0, True: 6.0}  # balancing log [s], full and --quick


def write_experiments(
    hidden: PlantParams,
    prior: PlantParams,
    folder: Path,
    *,
    seed: int,
    arm: ArmSettings,
    steps: StepSettings,
) -> dict[str, Path]:
    """The three open-loop experiments on ``hidden`` with sensor noise (valve seed ``seed``,
    arm multisine ``seed`` + 1, pressure steps ``seed`` + 2, tracked with ``prior``'s
    models), written as ``folder/{valve,arm,steps}.csv``; returns the paths by kind."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {kind: folder / f"{kind}.csv" for kind in ("valve", "arm", "steps")}
    ident.write_csv(paths["valve"], ident.simulate_valve_experiment(hidden, seed=seed).columns())
    ident.write_csv(paths["arm"], simulate_arm(hidden, arm, seed=seed + 1).columns())
    ident.write_csv(paths["steps"], simulate_steps(hidden, prior, steps, seed=seed + 2).columns())
    return paths


def simulate_and_calibrate(
    hidden_path: Path,
    out: Path,
    *,
    seed: int = 0,
    quick: bool = False,
    loop: bool = True,
    study: Path = endtoend.MAIN_STUDY,
    default_artifact: Path | None = None,
) -> tuple[Calibration, dict]:
    """The hidden plant at ``hidden_path`` runs the open-loop experiments and balances
    with the default artifact (``study`` run on its own plant, into ``out/default_study``)
    (sensor noise from ``seed``); their data go to ``out/data/`` and are calibrated from
    alone, with the reference plant as prior; the study is re-run on the calibrated file
    (``out/study``) and its controller deployed against the hidden plant.

    ``loop=False``: the open-loop experiments and their calibration only.
    ``default_artifact``: the controller the robot ran before calibrating, instead of
    ``study``'s emitted one (its study is then not run, and its prediction is None).

    Returns the calibration and the loop's figures: predicted, deployed and default
    artifact alpha p2p [deg] (None where a run fell), the balancing run's summary (empty
    without the loop)."""
    hidden = load_params(hidden_path)
    prior = load_params(None)
    arm = QUICK_ARM if quick else ArmSettings()
    steps = QUICK_STEPS if quick else StepSettings()
    data = out / "data"
    paths = write_experiments(hidden, prior, data, seed=seed, arm=arm, steps=steps)
    header = f"Data simulated on the hidden plant {hidden_path.name} (seed {seed})."
    if not loop:
        cal = calibrate(paths, out, settings=Settings(arm=arm), truth=hidden, header=header)
        return cal, {}
    if default_artifact is None:
        default = endtoend.run_main_study(study, out / "default_study", params=None, quick=quick)
    else:
        default = {"artifact": default_artifact, "summary": None}
    log_path = data / "balancing.mcap"
    balancing = simulate_balancing(
        hidden, default["artifact"], log_path, seconds=BALANCE_S[quick], seed=seed + 3
    )
    if balancing["end_reason"] == "completed" and balancing["balanced"]:
        paths["log"] = log_path  # a log that ends in a trip or a fall is no balancing log
    cal = calibrate(
        paths,
        out,
        settings=Settings(arm=arm, artifact=default["artifact"]),
        truth=hidden,
        header=header,
    )
    new = endtoend.run_main_study(study, out / "study", params=cal.plant_path, quick=quick)
    deployed = endtoend.deploy_p2p(hidden, new["artifact"], new["study"], seed=seed + 4)
    before = endtoend.deploy_p2p(hidden, default["artifact"], new["study"], seed=seed + 4)
    given = default["summary"] is None
    loop = {
        "predicted_alpha_p2p_deg": endtoend.predicted_p2p(new["summary"]),
        "deployed_alpha_p2p_deg": deployed["alpha_p2p_deg"],
        "default_artifact_alpha_p2p_deg": before["alpha_p2p_deg"],
        "default_artifact_predicted_alpha_p2p_deg": None
        if given
        else endtoend.predicted_p2p(default["summary"]),
        "default_artifact": str(default["artifact"]),
        "chosen": new["summary"]["chosen"],
        "default_chosen": artifact.load(default["artifact"]).name
        if given
        else default["summary"]["chosen"],
        "balancing_log": {
            "used": "log" in paths,
            "seconds": BALANCE_S[quick],
            "alpha_p2p_deg": balancing["alpha_p2p_deg"],
            "end_reason": balancing["end_reason"],
        },
    }
    return cal, loop
