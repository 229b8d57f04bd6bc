"""The calibrated plant file: the prior with the identified entries replaced, written in
the format of ``runtime/data/reference_plant.toml`` (each entry in the prior file's unit)
with ``source`` and, for identified entries, ``ci95 = [lo, hi]`` in that unit.
"""

from __future__ import annotations

import json
from pathlib import Path

from runtime.errors import ConfigError
from runtime.fileio import parse_toml, read_toml
from runtime.physics.params import PlantParams, ci95_of, load_params, params_from_mapping
from runtime.units import to_si
from synthesis.calibrate.estimate import Estimate

PRIOR_NOTE = "prior ({name}): not identified by the given data"


def prior_mapping(path: Path | None) -> dict:
    """The parsed prior plant TOML (``None``: the shipped reference plant)."""
    if path is None:
        from importlib import resources

        text = resources.files("runtime").joinpath("data/reference_plant.toml").read_text()
        return parse_toml(text, "reference_plant.toml")
    return read_toml(path, what="parameter file")


def from_si(key: str, si: float, unit: str, si_unit: str) -> float:
    """``si`` expressed in ``unit`` (the conversions are affine: gauge pressure)."""
    offset = to_si(key, 0.0, unit, si_unit)
    return (si - offset) / (to_si(key, 1.0, unit, si_unit) - offset)


def calibrated_mapping(
    prior_path: Path | None, estimates: dict[str, Estimate]
) -> tuple[dict, PlantParams]:
    """The plant-file mapping (group -> key -> entry) and the PlantParams it loads as.

    Identified entries get the estimate (value and ci95 in the prior's unit); the others
    keep the prior value with the source PRIOR_NOTE.

    Raises:
        ConfigError: the calibrated set is not a valid plant (e.g. an identified value
            outside its physical range), naming the parameter.
    """
    prior = prior_mapping(prior_path)
    load_params(prior_path)  # the prior itself must be valid
    name = "reference plant" if prior_path is None else prior_path.name
    si_units = {k: f.metadata["unit"] for k, f in _fields(params_from_mapping(prior)).items()}
    out: dict = {}
    for group, table in prior.items():
        out[group] = {}
        for key, entry in table.items():
            dotted = f"{group}.{key}"
            unit = entry["unit"]
            if dotted in estimates:
                e = estimates[dotted]
                value = from_si(dotted, e.value, unit, si_units[dotted])
                out[group][key] = {"value": value, "unit": unit, "source": e.source}
                if e.ci is not None:
                    lo, hi = (from_si(dotted, v, unit, si_units[dotted]) for v in e.ci)
                    out[group][key]["ci95"] = [min(lo, hi, value), max(lo, hi, value)]
            else:
                out[group][key] = {
                    "value": entry["value"],
                    "unit": unit,
                    "source": PRIOR_NOTE.format(name=name),
                }
    try:
        plant = params_from_mapping(out)
    except ConfigError as exc:
        raise ConfigError(exc.key, f"calibrated value refused: {exc.message}") from None
    return out, plant


def _fields(plant: PlantParams) -> dict:
    import dataclasses

    return {
        f"{g.name}.{f.name}": f
        for g in dataclasses.fields(plant)
        if g.name != "provenance"
        for f in dataclasses.fields(getattr(plant, g.name))
    }


def _toml_value(value) -> str:
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON escapes are TOML escapes
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"cannot write {value!r}")
    return repr(float(value))


def dumps_plant(mapping: dict, header: str) -> str:
    """TOML text of a plant mapping, one inline table per entry, ``header`` as comments."""
    lines = [f"# {line}" for line in header.splitlines()]
    for group, table in mapping.items():
        lines += ["", f"[{group}]"]
        for key, entry in table.items():
            fields = ", ".join(f"{k} = {_toml_value(v)}" for k, v in entry.items())
            lines.append(f"{key} = {{ {fields} }}")
    return "\n".join(lines) + "\n"


def write_plant(path: Path, mapping: dict, header: str) -> PlantParams:
    """Write the plant file and load it back (the round trip is checked: every value and
    interval as computed)."""
    path.write_text(dumps_plant(mapping, header))
    back = load_params(path)
    expected = params_from_mapping(mapping)
    if back.as_dict() != expected.as_dict() or ci95_of(back) != ci95_of(expected):
        raise RuntimeError(f"{path}: the written plant file does not load back as computed")
    return back
