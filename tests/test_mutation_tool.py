"""tools/mutate.py: the mutants it generates, and the equivalence list kept in step with the
source (an entry whose edit the module no longer has would hide nothing and mean nothing)."""

import ast
import importlib.util
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("mutate", ROOT / "tools" / "mutate.py")
mutate = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mutate)

SOURCE = '''"""Doc 1.0."""
import math


def f(x, y, xp):
    """Docstring 2.0 is left alone."""
    z = -x + 2.0 * y
    return xp.where(x > 0.0, xp.maximum(z, y), z - y) if x and y else z
'''


def test_each_operator_family_is_mutated_once_per_site_and_every_mutant_parses():
    found = mutate.mutants(SOURCE)
    kinds = sorted(m["kind"] for m in found)
    for kind in (
        "Add->Sub",
        "Mult->Div",
        "Sub->Add",
        "drop unary minus",
        "Gt->GtE",
        "maximum->minimum",
        "where swap",
        "and<->or",
        "const+1",
        "drop right term",
        "drop left term",
    ):
        assert kind in kinds, kind
    assert [m["id"] for m in found] == list(range(len(found)))
    for m in found:
        mutated = SOURCE[: m["start"]] + m["new"] + SOURCE[m["end"] :]
        assert mutated != SOURCE and SOURCE[m["start"] : m["end"]] == m["old"]
        ast.parse(mutated)
        assert "Doc 1.0" in mutated and "Docstring 2.0" in mutated  # docstrings untouched
    assert sum(m["kind"] == "const+1" for m in found) == 2  # 2.0 and 0.0, not the docstrings


def test_the_mutants_issue_11_named_are_generated():
    """The centrifugal term's sign in eq. (6) and kappa in eq. (1) (issue 11)."""
    chamber = mutate.mutants((ROOT / "runtime/physics/chamber.py").read_text(encoding="utf-8"))
    assert any(
        m["func"] == "pressure_rate"
        and m["old"].startswith("gas.kappa / volume")
        and m["kind"] == "Mult->Div"
        for m in chamber
    )
    mechanics = mutate.mutants((ROOT / "runtime/physics/mechanics.py").read_text(encoding="utf-8"))
    assert sum(m["func"] == "pendulum_acceleration" for m in mechanics) >= 10


EQUIVALENT = tomllib.loads(mutate.EQUIVALENT_FILE.read_text(encoding="utf-8"))


@pytest.mark.parametrize("module", sorted(EQUIVALENT))
def test_every_mutant_argued_equivalent_still_exists_and_has_a_reason(module):
    generated = {
        (m["func"], m["before"], m["after"])
        for m in mutate.mutants((ROOT / module).read_text(encoding="utf-8"))
    }
    for entry in EQUIVALENT[module]:
        assert (entry["func"], entry["before"], entry["after"]) in generated, entry
        assert len(entry["reason"]) > 40, entry
