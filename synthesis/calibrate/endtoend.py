"""The whole loop of ``calibrate --simulate`` with a hidden plant playing the robot:

1. the default artifact: the main study (``studies/paper.toml``) run on its own plant file,
   its chosen controller emitted (what the user deploys before calibrating);
2. on the hidden plant: the open-loop experiments and a balancing log of the default
   artifact (``experiments``), the log also giving the default artifact's alpha p2p;
3. calibration from those files alone (``pipeline.calibrate``);
4. the main study re-run on the calibrated plant file: its chosen controller's held-out
   alpha p2p is the prediction;
5. that controller deployed against the hidden plant in the runtime loop (numpy plant,
   the study's scenario: beta0, the kicks, its duration, its steady window).

Every alpha p2p is the study's metric (``synthesis.metrics``): the true arm angle's peak
to peak over the steady window, from 1.5 s after the last kick.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from runtime.errors import ConfigError
from runtime.physics.params import PlantParams
from synthesis.metrics import MetricWindows

MAIN_STUDY = Path(__file__).resolve().parents[2] / "studies" / "paper.toml"


def run_main_study(study_path: Path, out: Path, *, params: Path | None, quick: bool) -> dict:
    """Run the comparison study at ``study_path`` (on ``params`` when given) into ``out``;
    returns its summary (``chosen``, the candidates' held-out metrics).

    Raises:
        ConfigError: naming the study when no controller was emitted.
    """
    from synthesis.run import run_study
    from synthesis.study import read_toml, study_from_mapping

    data = read_toml(study_path)
    if params is not None:
        data = {**data, "study": {**data.get("study", {}), "params": str(params.resolve())}}
    study = study_from_mapping(data, base_dir=study_path.parent, quick=quick)
    out.mkdir(parents=True, exist_ok=True)
    result = run_study(study, out, seed=study.seed, show_progress=False)
    if result.chosen is None:
        raise ConfigError(str(study_path), f"no controller emitted: {result.bar['verdict']}")
    return {"study": study, "summary": result.summary, "artifact": out / "controller"}


def predicted_p2p(summary: dict) -> float:
    """The chosen candidate's held-out mean alpha p2p [deg] in a study summary."""
    chosen = next(c for c in summary["candidates"] if c["name"] == summary["chosen"])
    return float(chosen["metrics"]["alpha_p2p_deg"])


def deploy_p2p(plant: PlantParams, artifact_dir: Path, study, *, seed: int) -> dict:
    """The artifact in the runtime loop against ``plant`` in the study's scenario
    (duration, beta0, kicks, the study's PWM and sub-steps); alpha p2p [deg] over the
    study's steady window, and whether it balanced."""
    from runtime import artifact
    from runtime.loop import RunOptions, noise_rows, run_simulated
    from runtime.physics.plant import StepConfig

    controller = artifact.load(artifact_dir)
    sc = study.scenarios
    rate = controller.inner_hz
    n = round(study.duration * rate)
    kicks = np.zeros(n)
    for t in sc.disturbance_times:
        kicks[round(t * rate)] += sc.kick
    step = StepConfig.covering(study.substeps, pwm=study.pwm)
    cols, summary = run_simulated(
        controller, plant, step, noise_rows(seed, n), options=RunOptions(beta0=sc.beta0),
        kicks=kicks,
    )  # fmt: skip
    windows = MetricWindows(n_ticks=n, rate=rate, disturbance_ticks=tuple(
        round(t * rate) for t in sc.disturbance_times))  # fmt: skip
    alpha = cols["alpha_true"][windows.steady_start :]
    beta = cols["beta_true"]
    balanced = bool(np.all(np.isfinite(beta)) and np.max(np.abs(beta)) < math.pi / 2)
    return {
        "alpha_p2p_deg": float(np.degrees(np.ptp(alpha))) if balanced else None,
        "balanced": balanced,
        "end_reason": summary["end_reason"],
    }
