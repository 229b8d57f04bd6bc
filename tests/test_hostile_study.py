"""Hostile study files: every entry of the paper study mutated by a grammar of bad values,
every quantity stripped of its unit, and the issue's cases (``require = [1, 2]``, NaN or
``true`` in ``disturbance_times``, ``r_scale = [0]``, duplicate sweep names, a selection
without ``then``, binary files, 5000-digit integers). Every refusal is a ConfigError naming
the dotted key, raised before any simulation or compilation."""

from __future__ import annotations

import copy
import math
import time
import tomllib
from pathlib import Path

import hostile
import pytest
from hostile import leaves
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import ConfigError
from synthesis.study import load_study, study_from_mapping

STUDIES = Path(__file__).resolve().parents[1] / "studies"
PAPER = STUDIES / "paper.toml"
DATA = tomllib.loads(PAPER.read_text())
SETTINGS = settings(
    derandomize=True,
    max_examples=300,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def build(data):
    return study_from_mapping(data, base_dir=STUDIES)


def refused(data, key=None):
    return hostile.refused(build, data, key)


def dotted(path) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def replaced(path, value):
    return hostile.replaced(DATA, path, value)


LEAVES = [path for path, _ in leaves(DATA)]
QUANTITIES = [path for path, node in leaves(DATA) if isinstance(node, dict)]


def test_the_grammar_covers_the_study():
    assert len(LEAVES) > 60
    assert {dotted(p) for p in QUANTITIES} >= {
        "study.duration",
        "scenarios.beta0",
        "scenarios.disturbance_times",
        "scenarios.kick",
        "candidate[1].jitter",
        "candidate[2].c_bypass",
        "candidate[6].p_bias",
        "tuning.horizon",
    }


@SETTINGS
@given(path=st.sampled_from(LEAVES), bad=st.sampled_from([{"x": 1}, [[1]], math.nan, 10**400]))
def test_a_bad_value_in_any_entry_is_refused_naming_it(path, bad):
    error = refused(replaced(path, bad))
    name = dotted(path[:-1] if path[-1] in ("value", "unit") else path)
    # the key named is the entry, or the table entry holding it (a quantity's value/unit)
    assert name.startswith(error.key) or error.key.startswith(name), (name, error)


@pytest.mark.parametrize("path", QUANTITIES, ids=dotted)
def test_a_quantity_without_its_unit_is_refused(path):
    """Issue item 12: 0.04 (bar) silently became 0.04 Pa when ``unit`` was dropped."""
    node = DATA
    for part in path:
        node = node[part]
    bare = refused(replaced(path, node["value"]), dotted(path))
    assert "unit" in bare.message
    no_unit = refused(replaced(path, {"value": node["value"]}), dotted(path))
    assert "missing 'unit'" in no_unit.message


@pytest.mark.parametrize(
    ("path", "value", "key"),
    [
        (("selection", "require"), [1, 2], "selection.require"),  # issue item 10
        (("scenarios", "disturbance_times"), {"value": [2.0, math.nan], "unit": "s"},
         "scenarios.disturbance_times[1]"),  # issue item 13
        (("scenarios", "disturbance_times"), {"value": [True], "unit": "s"},
         "scenarios.disturbance_times[0]"),
        (("scenarios", "disturbance_times"), {"value": [11.5], "unit": "s"},
         "scenarios.disturbance_times[0]"),  # less than 1 s before the end
        (("scenarios", "disturbance_times"), {"value": [-1.0], "unit": "s"},
         "scenarios.disturbance_times[0]"),
        (("scenarios", "disturbance_times"), {"value": [2.0], "unit": "bar"},
         "scenarios.disturbance_times[0]"),
        (("scenarios", "uncertainty"), [1, 2], "scenarios.uncertainty"),
        (("study", "duration"), {"value": 10**400, "unit": "s"}, "study.duration"),
        (("study", "name"), 5, "study.name"),
        (("study", "seed"), 10**400, "study.seed"),
        (("candidate", 0, "mapping"), ["eq15"], "candidate[0].mapping"),
        (("candidate", 1, "jitter_flips"), 60, "candidate[1].jitter_flips"),
        (("tuning", "parameters"), ["log_q", "log_q"], "tuning.parameters"),
    ],
)  # fmt: skip
def test_named_study_faults(path, value, key):
    refused(replaced(path, value), key)


def test_a_sweep_outside_its_candidate_range_is_refused_before_compiling():
    """Issue item 13: ``r_scale = [0]`` was caught after 12 s of compiling, naming ``R``."""
    t0 = time.perf_counter()
    error = refused(replaced(("sweep", 2, "r_scale"), [0]), "sweep[2].r_scale")
    assert time.perf_counter() - t0 < 2.0
    assert "r_scale" in error.message and "outside" in error.message
    refused(replaced(("sweep", 0, "jitter_bar"), [0.6]), "sweep[0].jitter_bar")
    refused(replaced(("sweep", 0, "jitter_bar"), [0.02, 0.02]), "sweep[0].jitter_bar")
    refused(replaced(("sweep", 1, "c_bypass_lsbar"), [True]), "sweep[1].c_bypass_lsbar[0]")


def test_duplicate_sweep_names_are_refused():
    """Issue item 13: two sweeps named alike gave duplicate candidates."""
    data = copy.deepcopy(DATA)
    data["sweep"][1]["name"] = data["sweep"][0]["name"]
    assert "unique" in refused(data, "sweep[1].name").message
    data = copy.deepcopy(DATA)
    data["sweep"][0]["name"] = data["candidate"][0]["name"]
    refused(data, "sweep[0].name")
    data = copy.deepcopy(DATA)
    data["candidate"][1]["name"] = data["candidate"][0]["name"]
    refused(data, "candidate[1].name")


def test_selection_then_defaults_to_minimize_and_minimize_is_named_when_missing():
    """Issue item 13: ``[selection]`` without ``then`` failed with "None is not a computed
    metric"."""
    data = copy.deepcopy(DATA)
    del data["selection"]["then"]
    selection = build(data).selection
    assert selection.then == selection.minimize == "alpha_p2p_deg"
    del data["selection"]["minimize"]
    assert "missing" in refused(data, "selection.minimize").message


def test_the_shipped_study_loads_with_units():
    study = load_study(PAPER)
    assert study.scenarios.disturbance_times == (2.0, 4.7, 8.0)
    assert study.candidates[1].jitter_amp == pytest.approx(4000.0)  # 0.04 bar
    names = [c.name for c in study.candidates]
    assert len(names) == len(set(names))


@pytest.mark.parametrize(
    "blob",
    [b"\x00\x01\x02\xff", '[study]\nname = "caf\xe9"\n'.encode("latin-1")],
)
def test_binary_or_non_utf8_study_is_refused(tmp_path, blob):
    path = tmp_path / "study.toml"
    path.write_bytes(blob)
    with pytest.raises(ConfigError) as info:
        load_study(path)
    assert info.value.key == str(path)


def test_a_5000_digit_integer_in_a_study_is_a_message(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(PAPER.read_text().replace("seed = 0", "seed = " + "1" * 5000))
    with pytest.raises(ConfigError) as info:
        load_study(path)
    assert info.value.key == str(path)


@pytest.mark.parametrize(
    "text",
    [
        "study = 3\n",  # read before validation by the command: was an AttributeError
        PAPER.read_text().replace(
            'require = { balanced_rate = [">=", 1.0] }', "require = [1, 2]"
        ),  # issue item 10: was an AttributeError ('list' has no 'items')
        PAPER.read_text().replace("seed = 0", "seed = " + "3" * 5000),
        "\x00\x01binary",
    ],
    ids=["study-not-a-table", "require-list", "5000-digits", "binary"],
)
def test_synthesize_run_exits_2_with_one_message(tmp_path, capsys, text):
    from synthesis.cli import main

    path = tmp_path / "study.toml"
    path.write_text(text)
    (tmp_path / "calibrated_plant.toml").write_text((STUDIES / "calibrated_plant.toml").read_text())
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("error:")
    assert not (tmp_path / "out").exists()


def test_a_nul_in_the_plant_path_is_a_message():
    data = copy.deepcopy(DATA)
    data["study"]["params"] = "plant\x00.toml"
    refused(data)
