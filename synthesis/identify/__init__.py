"""System identification of the valve (paper Sec. III-A, Fig. 4) and the arm (Sec. III-B).

One job per module:

- ``data``: the valve samples and arm series, CSV and MCAP telemetry I/O;
- ``valve``: ISO 6358 C, b and the dead band line of eq. (3) from flow samples;
- ``arm``: the frequency response of a periodic experiment and the linear fit of eq. (4);
- ``friction``: the friction-aware grey-box refinement (eq. (5) plus LuGre) in time;
- ``procedure``: the arm identification, FRF -> eq. (4) -> optional refinement;
- ``experiments``: the experiments on the simulated plant (truth known), the multisine;
- ``summary``: JSON-ready numbers of the fits, truth and errors, FRF columns.

This package re-exports the public API, so ``from synthesis import identify as ident;
ident.identify_valve(...)`` needs no module name. Units are SI throughout (Pa absolute,
kg/s, rad, s) unless a name says otherwise.
"""

from synthesis.identify.arm import (
    ArmFit,
    FrfEstimate,
    PeriodAverage,
    arm_errors,
    average_period,
    check_experiment,
    crest_factor,
    estimate_frf,
    fit_second_order_delay,
    second_order_delay,
)
from synthesis.identify.data import (
    ARM_COLUMNS,
    MCAP_FIELDS,
    VALVE_COLUMNS,
    ArmData,
    ValveData,
    read_arm_csv,
    read_arm_mcap,
    read_csv_columns,
    read_valve_csv,
    write_csv,
)
from synthesis.identify.experiments import (
    MDOT_SIGMA,
    PAPER_DUTIES,
    VALVE_SOURCE_GAUGE,
    Multisine,
    negligible_friction,
    newman_multisine,
    simulate_arm_experiment,
    simulate_valve_experiment,
)
from synthesis.identify.friction import FrictionFit, fit_friction_model
from synthesis.identify.procedure import (
    ARM_MODELS,
    ArmIdentification,
    check_arm_model,
    identify_arm,
)
from synthesis.identify.valve import (
    ValveFit,
    fit_dead_band,
    fit_iso6358,
    identify_valve,
    iso6358_standard,
    valve_errors,
    valve_model_flow,
)

__all__ = [
    "ARM_COLUMNS",
    "ARM_MODELS",
    "MCAP_FIELDS",
    "MDOT_SIGMA",
    "PAPER_DUTIES",
    "VALVE_COLUMNS",
    "VALVE_SOURCE_GAUGE",
    "ArmData",
    "ArmFit",
    "ArmIdentification",
    "FrfEstimate",
    "FrictionFit",
    "Multisine",
    "PeriodAverage",
    "ValveData",
    "ValveFit",
    "arm_errors",
    "average_period",
    "check_arm_model",
    "check_experiment",
    "crest_factor",
    "estimate_frf",
    "fit_dead_band",
    "fit_friction_model",
    "fit_iso6358",
    "fit_second_order_delay",
    "identify_arm",
    "identify_valve",
    "iso6358_standard",
    "negligible_friction",
    "newman_multisine",
    "read_arm_csv",
    "read_arm_mcap",
    "read_csv_columns",
    "read_valve_csv",
    "second_order_delay",
    "simulate_arm_experiment",
    "simulate_valve_experiment",
    "valve_errors",
    "valve_model_flow",
    "write_csv",
]
