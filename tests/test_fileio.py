"""The strict readers every file kind goes through (runtime.fileio)."""

from pathlib import Path

import pytest

from runtime.errors import ConfigError
from runtime.fileio import json_ready, parse_json, parse_toml, read_text


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('{"alpha_max": 0.5, "alpha_max": 1.6}', "duplicate key 'alpha_max'"),
        ('{"a": {"b": 1, "b": 2}}', "duplicate key 'b'"),
        ('{"a": NaN}', "non-finite"),
        ('{"a": -Infinity}', "non-finite"),
        ('{"a": 1e400}', "overflows"),
        ('{"a": ' + "9" * 5000 + "}", "5000 digits"),
        ("[" * 100_000, "nested too deeply"),
        ('{"a": ', "not valid JSON"),
    ],
)
def test_json_refusals_name_the_problem(text, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_json(text, "controller.json")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("a = 1\na = 2\n", "not valid TOML"),
        ("a = 1e400\n", "overflows"),
        ("a = " + "9" * 5000 + "\n", "not valid TOML"),
    ],
)
def test_toml_refusals_name_the_file(text, needle):
    with pytest.raises(ConfigError, match=needle) as info:
        parse_toml(text, "study.toml")
    assert info.value.key == "study.toml"


def test_binary_text_file_is_named(tmp_path):
    path = tmp_path / "plant.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff")
    with pytest.raises(ConfigError, match="not UTF-8"):
        read_text(path)


def test_json_ready_nulls_non_finite_values_with_a_reason():
    doc = json_ready({"a": float("nan"), "b": [1.0, float("inf")], "c_reason": "x", "c": None})
    assert doc == {
        "a": None,
        "a_reason": "non-finite value",
        "b": [1.0, None],
        "b_reason": "non-finite value",
        "c_reason": "x",
        "c": None,
    }


def test_an_undefined_metric_in_an_artifact_is_null_with_its_reason(tmp_path):
    """An artifact whose evaluation metric is NaN saves (null + reason) and loads."""
    import numpy as np

    from runtime import artifact

    stored = artifact.load(Path(__file__).parent / "data" / "lqg-aware-artifact")
    meta = {**stored.meta, "metrics": {"alpha_p2p_deg": float("nan")}}
    artifact.save(
        tmp_path / "a", name=stored.name, law=stored.law, pressure=stored.pressure,
        limits=stored.limits, compute_delay_ticks=stored.compute_delay_ticks, meta=meta,
        known_y=np.zeros((4, stored.law.C.shape[0])),
    )  # fmt: skip
    loaded = artifact.load(tmp_path / "a").meta["metrics"]
    assert loaded == {"alpha_p2p_deg": None, "alpha_p2p_deg_reason": "non-finite value"}
