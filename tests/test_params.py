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
