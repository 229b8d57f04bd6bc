"""Parameter files: units converted at load, provenance kept, bad input refused by key."""

import math
import tomllib
from importlib import resources

import pytest

from runtime.errors import ConfigError
from runtime.physics.params import params_from_mapping, reference_params


def reference_mapping():
    return tomllib.loads(
        resources.files("runtime").joinpath("data/reference_plant.toml").read_text()
    )


def test_reference_set_carries_paper_values_in_si():
    p = reference_params()
    assert p.arm.k == pytest.approx(1.86e-5)  # paper eq. (4): 1.86 rad/bar
    assert p.arm.omega0 == 22.36 and p.arm.delta == 0.40  # paper eq. (4)
    assert p.arm.delay == pytest.approx(0.006)  # paper eq. (4): T = 0.006 s
    assert p.supply.p_src == pytest.approx(3e5 + 101325.0)  # paper Sec. V: 3 bar (gauge)
    assert p.pendulum.J2 == 0.0017 and p.pendulum.m2 == 0.014  # paper Table I
    assert p.arm.alpha_stop == pytest.approx(math.radians(55.0))


def test_provenance_distinguishes_paper_and_assumed_values():
    prov = dict(reference_params().provenance)
    assert prov["arm.k"].startswith("paper")
    assert prov["valve.C"].startswith("assumed")
    assert len(prov) == len(reference_params().as_dict())


def test_digest_changes_with_any_value():
    p = reference_params()
    assert p.digest() != p.replace(**{"valve.b": 0.31}).digest()


def mutate(group, key, entry):
    data = reference_mapping()
    if entry is None:
        del data[group][key]
    else:
        data[group][key] = entry
    return data


@pytest.mark.parametrize(
    ("group", "key", "entry", "fragment"),
    [
        ("valve", "bogus", {"value": 1.0, "unit": "1"}, "unknown key"),
        ("valve", "C", None, "missing key"),
        ("supply", "p_src", {"value": 3.0, "unit": "psi"}, "unit 'psi' is not allowed"),
        ("bladder", "V0", {"value": -0.1, "unit": "l"}, "outside the allowed"),
        ("valve", "b", {"value": 1.0, "unit": "1"}, "outside the allowed (0, 1)"),
        ("valve", "b", {"value": 0.0, "unit": "1"}, "outside the allowed (0, 1)"),
        ("valve", "r_lam", {"value": 0.2, "unit": "1"}, "must exceed the critical pressure ratio"),
        ("arm", "k", {"value": math.nan, "unit": "rad/bar"}, "finite"),
        ("arm", "k", {"value": "fast", "unit": "rad/bar"}, "must be a number"),
        ("arm", "k", 1.86, "expected"),
    ],
)
def test_bad_parameters_are_refused_naming_the_key(group, key, entry, fragment):
    with pytest.raises(ConfigError) as info:
        params_from_mapping(mutate(group, key, entry))
    assert info.value.key == f"{group}.{key}"
    assert fragment in str(info.value)


def test_unknown_group_is_refused():
    data = reference_mapping()
    data["valves"] = {}
    with pytest.raises(ConfigError, match="unknown group"):
        params_from_mapping(data)


SHIPPED = ("studies/calibrated_plant.toml", "tests/data/hidden_plant.toml")


def test_the_bladder_leak_is_optional_and_zero_by_default():
    """A file without ``bypass.C_leak`` (every plant file before it) loads with no leak
    and says so in its provenance; the reference plant (C_leak = 0 given) keeps its digest:
    it still equals the one the stored artifact was made for (tests/data, written before
    the field existed), whose ``meta.plant`` has the keys an artifact stores now."""
    import json
    from pathlib import Path

    from runtime.physics.params import load_params, params_from_si

    root = Path(__file__).resolve().parents[1]
    assert reference_params().bypass.C_leak == 0.0
    for plant in (load_params(root / f) for f in SHIPPED):
        assert plant.bypass.C_leak == 0.0
        assert dict(plant.provenance)["bypass.C_leak"].startswith("default 0")
    meta = json.loads((root / "tests/data/lqg-aware-artifact/controller.json").read_text())
    assert "bypass.C_leak" not in meta["meta"]["plant"]
    assert reference_params().digest() == meta["meta"]["plant_digest"]
    assert params_from_si(meta["meta"]["plant"], "meta.plant").bypass.C_leak == 0.0
    assert reference_params().stored_dict().keys() == meta["meta"]["plant"].keys()
    leaky = reference_params().replace(**{"bypass.C_leak": 3e-10})
    assert leaky.stored_dict()["bypass.C_leak"] == 3e-10
    assert leaky.digest() != reference_params().digest()
    assert params_from_si(leaky.as_dict(), "meta.plant").digest() == leaky.digest()


def test_a_given_leak_is_read_in_its_unit_and_checked():
    m = reference_mapping()
    m["bypass"]["C_leak"] = {"value": 0.03, "unit": "l/(s*bar)", "source": "test"}
    assert params_from_mapping(m).bypass.C_leak == pytest.approx(3e-10)
    m["bypass"]["C_leak"] = {"value": -0.01, "unit": "l/(s*bar)"}
    with pytest.raises(ConfigError, match="bypass.C_leak"):
        params_from_mapping(m)
