"""Hostile scenario files: every entry of the shipped open-loop scenario (and of an imposed
Delta p variant) mutated by a grammar of bad values, every quantity stripped of its unit,
physically impossible initial states and inputs, binary files and huge integers. Every
refusal is a ConfigError naming the dotted key, before any simulation."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import hostile
import pytest
from hostile import leaves, replaced
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import ConfigError
from synthesis.scenario import load_scenario, scenario_from_mapping

SCENARIOS = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
DUTY = tomllib.loads((SCENARIOS / "open_loop.toml").read_text())
DP = copy.deepcopy(DUTY)
DP["input"].update(
    kind="dp",
    offset={"value": [0.1], "unit": "bar"},
    amplitude={"value": [0.2], "unit": "bar"},
)
SETTINGS = settings(
    derandomize=True,
    max_examples=200,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def build(data):
    return scenario_from_mapping(data, base_dir=SCENARIOS)


def refused(data, key=None):
    return hostile.refused(build, data, key)


CASES = [
    (name, data, path) for name, data in (("duty", DUTY), ("dp", DP)) for path, _ in leaves(data)
]
QUANTITIES = [
    (name, data, path)
    for name, data in (("duty", DUTY), ("dp", DP))
    for path, node in leaves(data)
    if isinstance(node, dict)
]  # fmt: skip


def test_both_variants_load():
    assert build(DUTY).kind == "duty"
    dp = build(DP)
    assert dp.kind == "dp" and dp.offset[0] == pytest.approx(1e4)  # 0.1 bar in Pa
    assert len(QUANTITIES) >= 9


@SETTINGS
@given(
    case=st.sampled_from(CASES),
    bad=st.sampled_from([{"x": 1}, [[1]], math.nan, -math.inf, 10**400, True]),
)
def test_a_bad_value_in_any_entry_is_refused_naming_it(case, bad):
    _, data, path = case
    error = refused(replaced(data, path, bad))
    name = ".".join(path[:-1] if path[-1] in ("value", "unit") else path)
    assert error.key.startswith(name) or name.startswith(error.key), (name, error)


@pytest.mark.parametrize("case", QUANTITIES, ids=lambda c: f"{c[0]}:{'.'.join(c[2])}")
def test_a_quantity_without_its_unit_is_refused(case):
    """Issue item 12: a value without a unit must not silently mean SI (or bar)."""
    _, data, path = case
    node = data
    for part in path:
        node = node[part]
    key = ".".join(path)
    assert "unit" in refused(replaced(data, path, node["value"]), key).message
    assert "missing 'unit'" in refused(replaced(data, path, {"value": node["value"]}), key).message


@pytest.mark.parametrize(
    ("data", "path", "value", "key"),
    [
        # issue item 11: a negative absolute pressure simulated with status "ok"
        (DUTY, ("initial", "p_a"), {"value": -2.0, "unit": "bar_g"}, "initial.p_a"),
        (DUTY, ("initial", "p_b"), {"value": 0.0, "unit": "Pa"}, "initial.p_b"),
        (DUTY, ("initial", "p_a"), {"value": 50.0, "unit": "bar_g"}, "initial.p_a"),  # > supply
        (DUTY, ("initial", "alpha"), {"value": 90.0, "unit": "deg"}, "initial.alpha"),  # stops
        (DUTY, ("initial", "beta"), {"value": 1e308, "unit": "deg"}, "initial.beta"),
        (DUTY, ("input", "frequency"), {"value": 1e5, "unit": "Hz"}, "input.frequency"),
        (DUTY, ("input", "amplitude"), [2.0, 0.0, 0.0, 0.0], "input.amplitude"),
        (DUTY, ("scenario", "seed"), -1, "scenario.seed"),
        (DUTY, ("scenario", "seed"), 10**400, "scenario.seed"),
        (DUTY, ("scenario", "params"), "", "scenario.params"),
        (DP, ("input", "offset"), [0.1], "input.offset"),  # bar implied: refused
        (DP, ("input", "offset"), {"value": [9.0], "unit": "bar"}, "input.offset[0]"),
        (DP, ("input", "amplitude"), {"value": [2.95], "unit": "bar"}, "input.amplitude"),
        (DP, ("input", "offset"), {"value": [0.1, 0.2], "unit": "bar"}, "input.offset.value"),
    ],
)
def test_named_scenario_faults(data, path, value, key):
    refused(replaced(data, path, value), key)


@pytest.mark.parametrize(
    "blob", [b"\xff\xd8\xff\xe0JFIF", "[scenario]\n# \xb0C\n".encode("latin-1")]
)
def test_binary_or_non_utf8_scenario_is_refused(tmp_path, blob):
    path = tmp_path / "scenario.toml"
    path.write_bytes(blob)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert info.value.key == str(path)


def test_a_5000_digit_integer_in_a_scenario_is_a_message(tmp_path):
    path = tmp_path / "scenario.toml"
    text = (SCENARIOS / "open_loop.toml").read_text()
    path.write_text(text.replace("substeps = 20", "substeps = " + "2" * 5000))
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert info.value.key == str(path)


@pytest.mark.parametrize(
    ("plant", "scenario_edit"),
    [
        ("[supply]\np_src = { value = 3.0, unit = 'bar_g' }\n", None),  # groups missing
        (None, ('p_a = { value = 0.0, unit = "bar_g" }', 'p_a = { value = -1.5, unit = "bar_g" }')),
        (None, ('alpha = { value = 0.0, unit = "deg" }', "alpha = 0.0")),
    ],
    ids=["plant-groups-missing", "negative-absolute-pressure", "unitless-angle"],
)
def test_synthesize_simulate_exits_2_with_one_message(tmp_path, capsys, plant, scenario_edit):
    from synthesis.cli import main

    text = (SCENARIOS / "open_loop.toml").read_text()
    if plant is not None:
        (tmp_path / "plant.toml").write_text(plant)
        text = text.replace('params = "reference"', 'params = "plant.toml"')
    if scenario_edit is not None:
        assert scenario_edit[0] in text
        text = text.replace(*scenario_edit)
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    assert main(["simulate", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("error:")
    assert not (tmp_path / "out").exists()


def test_supply_3_in_a_plant_file_exits_2(tmp_path, capsys):
    """Issue item 10: ``supply = 3`` in a plant file gave a traceback."""
    from importlib import resources

    from synthesis.cli import main

    reference = resources.files("runtime").joinpath("data/reference_plant.toml").read_text()
    start = reference.index("[supply]")
    end = reference.index("[bladder]")
    plant = reference[:start] + reference[end:] + "\n"
    plant = "supply = 3\n" + plant
    (tmp_path / "plant.toml").write_text(plant)
    text = (
        (SCENARIOS / "open_loop.toml")
        .read_text()
        .replace('params = "reference"', 'params = "plant.toml"')
    )
    (tmp_path / "scenario.toml").write_text(text)
    assert main(["simulate", str(tmp_path / "scenario.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "supply: expected a table" in err and "Traceback" not in err
