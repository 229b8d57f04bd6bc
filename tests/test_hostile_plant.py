"""Hostile plant parameter files: every entry of the reference plant mutated by a grammar of
bad values (and good ones drawn inside each admissible interval), whole groups replaced,
binary and non-UTF-8 files, integers too large for a float. Every refusal is a ConfigError
naming the dotted key (or the file), never a traceback."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import ConfigError
from runtime.physics import params as P
from runtime.physics.params import load_params, params_from_mapping, reference_params
from runtime.units import to_si

TEXT = resources.files("runtime").joinpath("data/reference_plant.toml").read_text()
REFERENCE = tomllib.loads(TEXT)
FIELDS = [
    (group, f.name, f.metadata)
    for group, cls in P._GROUPS.items()
    for f in dataclasses.fields(cls)
]  # fmt: skip
SETTINGS = settings(
    derandomize=True,
    max_examples=300,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def with_entry(group, key, entry):
    data = tomllib.loads(TEXT)
    data[group][key] = entry
    return data


def refused(data, key):
    with pytest.raises(ConfigError) as info:
        params_from_mapping(data)
    assert info.value.key == key, info.value
    return info.value


BAD_VALUES = st.one_of(
    st.sampled_from([True, False, "3", None, [1.0], {"v": 1}, math.nan, math.inf, -math.inf]),
    st.sampled_from([10**400, -(10**400), 10**4000]),  # valid TOML integers, no float holds them
    st.text(max_size=5),
)


@SETTINGS
@given(field=st.sampled_from(FIELDS), value=BAD_VALUES)
def test_a_bad_value_in_any_entry_is_refused_naming_it(field, value):
    group, key, meta = field
    entry = dict(REFERENCE[group][key], value=value)
    error = refused(with_entry(group, key, entry), f"{group}.{key}")
    assert "Traceback" not in str(error)


@SETTINGS
@given(field=st.sampled_from(FIELDS), data=st.data())
def test_a_value_outside_the_interval_is_refused_and_inside_accepted(field, data):
    """Every field has a finite admissible interval (physical bounds); an SI value just
    outside either end is refused naming the key, one drawn inside is accepted."""
    group, key, meta = field
    lo, hi = meta["lo"], meta["hi"]
    assert math.isfinite(lo) and math.isfinite(hi), f"{group}.{key} must be bounded"
    outside = data.draw(
        st.one_of(
            st.floats(hi, 1e300, exclude_min=not meta["open_hi"]),
            st.floats(-1e300, lo, exclude_max=not meta["open_lo"]),
        )
    )
    si_unit = meta["unit"]
    refused(with_entry(group, key, {"value": outside, "unit": si_unit}), f"{group}.{key}")
    inside = data.draw(st.floats(lo, hi, exclude_min=meta["open_lo"], exclude_max=meta["open_hi"]))
    mapping = with_entry(group, key, {"value": inside, "unit": si_unit})
    try:
        plant = params_from_mapping(mapping)
    except ConfigError as exc:  # only the cross-field checks may object to a value inside
        assert exc.key in ("valve.r_lam", "friction.Fs", "supply.p_src"), exc
    else:
        assert getattr(getattr(plant, group), key) == inside


BAD_ENTRIES = st.one_of(
    st.sampled_from([3, "3 bar", [3.0, "bar"], True]),  # not a table
    st.sampled_from(
        [{"value": 1.0}, {"unit": "1"}, {"value": 1.0, "unit": "1", "note": "x"}]
    ),  # a key missing or unknown
    st.sampled_from([["bar"], 1, None, {"x": 1}, "furlong"]).map(
        lambda unit: {"value": 1.0, "unit": unit}
    ),  # a unit that is no unit
)


@SETTINGS
@given(field=st.sampled_from(FIELDS), entry=BAD_ENTRIES)
def test_a_malformed_entry_is_refused_naming_it(field, entry):
    group, key, _ = field
    refused(with_entry(group, key, entry), f"{group}.{key}")


@pytest.mark.parametrize("group", list(P._GROUPS))
@pytest.mark.parametrize("value", [3, "3 bar", [1, 2], True])
def test_a_group_that_is_not_a_table_is_refused(group, value):
    """Issue item 10: ``supply = 3`` gave a traceback (``set(3)``)."""
    data = tomllib.loads(TEXT)
    data[group] = value
    assert "expected a table" in refused(data, group).message


@pytest.mark.parametrize(
    ("key", "entry", "fragment"),
    [
        # issue item 11: 1e308 bar is inf Pa; it passed the (0, inf) interval
        ("supply.p_src", {"value": 1e308, "unit": "bar"}, "not a finite quantity"),
        ("supply.p_src", {"value": 1e300, "unit": "bar_g"}, "outside the allowed"),
        # a negative absolute pressure, and a source below ambient
        ("supply.p_src", {"value": -2.0, "unit": "bar_g"}, "outside the allowed"),
        ("supply.p_src", {"value": -0.5, "unit": "bar_g"}, "must exceed the ambient"),
        ("gas.p0", {"value": -1.0, "unit": "Pa"}, "outside the allowed"),
        ("valve.C", {"value": 1e300, "unit": "l/(s*bar)"}, "outside the allowed"),
        ("arm.k", {"value": 10**4000, "unit": "rad/bar"}, "too large for a float"),
        ("valve.C", {"value": 1.0, "unit": "l/(s*bar)", "source": 5}, "source must be"),
    ],
)
def test_named_physical_faults(key, entry, fragment):
    group, name = key.split(".")
    error = refused(with_entry(group, name, entry), key)
    assert fragment in error.message


def test_the_supply_in_si_overflow_is_refused_in_to_si():
    with pytest.raises(ConfigError, match="not a finite quantity"):
        to_si("supply.p_src", 1e308, "bar", "Pa")


@pytest.mark.parametrize(
    "blob",
    [
        b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR",
        TEXT.replace("room temperature", "Raumtemperatur \xe4").encode("latin-1"),
        b"\xff\xfe[\x00g\x00a\x00s\x00]\x00",  # UTF-16
    ],
)
def test_binary_or_non_utf8_file_is_refused_naming_it(tmp_path, blob):
    path = tmp_path / "plant.toml"
    path.write_bytes(blob)
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert info.value.key == str(path)


def test_a_5000_digit_integer_in_a_file_is_a_message(tmp_path):
    """tomllib raises ValueError (Python's int-from-string limit), not TOMLDecodeError."""
    path = tmp_path / "plant.toml"
    path.write_text(TEXT.replace("value = 287.06", "value = " + "7" * 5000))
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert info.value.key == str(path) and "digits" in info.value.message


def test_the_shipped_plant_files_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    assert load_params(root / "studies" / "calibrated_plant.toml").arm.delay == 0.001
    assert reference_params().supply.p_src > reference_params().gas.p0


def test_meta_plant_values_are_validated_like_a_file():
    values = reference_params().as_dict()
    assert P.params_from_si(values, "meta.plant").digest() == reference_params().digest()
    with pytest.raises(ConfigError) as info:
        P.params_from_si({**values, "valve.C": 1e300}, "meta.plant")
    assert info.value.key == "meta.plant.valve.C"
    with pytest.raises(ConfigError) as info:
        P.params_from_si({**values, "valve.D": 1.0}, "meta.plant")
    assert info.value.key == "meta.plant.valve.D"
