"""Hostile CSV data (issue "Nothing lost", item 10): whatever a CSV file holds, `synthesize
identify valve|arm` either fits it or exits 2 with a message naming the file or column;
never a traceback, never an output directory for refused data."""

import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from synthesis import cli

SETTINGS = dict(  # derandomized: CI runs the same cases everywhere
    max_examples=int(os.environ.get("HOSTILE_EXAMPLES", "40")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
COLUMNS = {"valve": ["dc", "p_up", "p_down", "mdot"], "arm": ["t", "dp", "alpha"]}

cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**30), 10**30).map(str),
    st.sampled_from(["", "nan", "-inf", "1e999", "abc", " 1 ", '"1"', "1,5", "\x00", "é"]),
)


@st.composite
def csv_texts(draw, experiment: str):
    names = draw(st.lists(st.sampled_from([*COLUMNS[experiment], "extra", "", "DC"]), max_size=6))
    if draw(st.booleans()):
        names = COLUMNS[experiment] + names
    rows = draw(st.lists(st.lists(cells, max_size=len(names) + 1), max_size=30))
    lines = [",".join(names)] + [",".join(row) for row in rows]
    return ("\ufeff" if draw(st.booleans()) else "") + "\n".join(lines) + "\n"


@st.composite
def finite_tables(draw, experiment: str):
    """Well-formed files of finite numbers that make no physical sense (negative or equal
    pressures, duties outside [0, 1], time running backwards, constant columns)."""
    value = st.floats(-1e7, 1e7, allow_nan=False).map(repr) | st.sampled_from(["0", "1", "1e-300"])
    n = draw(st.integers(0, 40))
    rows = [",".join(draw(value) for _ in COLUMNS[experiment]) for _ in range(n)]
    return "\n".join([",".join(COLUMNS[experiment]), *rows]) + "\n"


def _check(experiment: str, text: str, tmp_path, capsys) -> None:
    source = tmp_path / "data.csv"
    source.write_text(text, encoding="utf-8")
    out = tmp_path / "out"
    code = cli.main(["identify", experiment, str(source), "--out", str(out), "--json"])
    err = capsys.readouterr().err
    assert code in (0, 2), err
    if code == 2:
        assert err.startswith("error: ") and "Traceback" not in err
        assert not out.exists()


@settings(**SETTINGS)
@given(text=csv_texts("valve") | finite_tables("valve"))
def test_any_valve_csv_is_fitted_or_refused(text, tmp_path, capsys):
    _check("valve", text, tmp_path, capsys)


@settings(**SETTINGS)
@given(text=csv_texts("arm") | finite_tables("arm"))
def test_any_arm_csv_is_fitted_or_refused(text, tmp_path, capsys):
    _check("arm", text, tmp_path, capsys)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("dc,p_up,p_down\n1,2,3\n", "mdot"),
        ("dc,p_up,p_down,mdot\n1,2,3,abc\n", "mdot"),
        ("dc,p_up,p_down,mdot\n1,2,3,nan\n", "mdot"),
        ("", "empty"),
    ],
)
def test_bad_valve_csv_names_the_column(text, key, tmp_path, capsys):
    source = tmp_path / "v.csv"
    source.write_text(text)
    assert cli.main(["identify", "valve", str(source)]) == 2
    assert key in capsys.readouterr().err
