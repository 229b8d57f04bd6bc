"""Dependency directions of the layers (issue 11), for every pair:

- ``runtime/physics/`` imports only the standard library, numpy and the base (BASE);
- the base imports only the standard library, numpy and itself;
- ``runtime/control/`` imports only those, physics, scipy and the QP solvers;
- ``runtime/`` never imports synthesis, studies, jax, python-control, cvxpy or casadi;
- ``synthesis/`` never imports studies (figure studies register as entry points);
- ``studies/`` never imports a CLI module (``synthesis.commands``, ``synthesis.cli``).

Checked statically: every module's source is parsed with ``ast`` and every import counted,
at module level, inside functions or ``TYPE_CHECKING`` blocks, relative ones resolved, and
``importlib.import_module("...")`` / ``__import__("...")`` with a literal name. Each rule is
also run on synthetic sources that break it, so a rule that cannot fail fails here. One
dynamic check remains: importing every runtime module loads none of the synthesis stack.
Figure studies reach the runner through the ``softarm.figures`` entry points: every module
of studies/figures is registered.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "synthesis", "studies")
STDLIB = frozenset(sys.stdlib_module_names)
# What the physics needs besides numpy: errors, units, the array-namespace helpers, and
# the TOML reader of params.py.
BASE = ("runtime.errors", "runtime.units", "runtime.xputil", "runtime.fileio", "runtime.paper")
SOLVERS = ("osqp", "daqp")
FORBIDDEN = ("jax", "control", "cvxpy", "casadi", "synthesis")  # for the dynamic check


@dataclass(frozen=True)
class Rule:
    """Modules named ``scope`` (or below it) may import only the standard library and
    ``allowed`` (None: anything), and never ``forbidden``; names match by dotted prefix."""

    name: str
    scope: tuple[str, ...]
    allowed: tuple[str, ...] | None = None
    forbidden: tuple[str, ...] = ()


RULES = (
    Rule("physics", ("runtime.physics",), allowed=("numpy", "runtime.physics", *BASE)),
    Rule("base", BASE, allowed=("numpy", *BASE)),
    Rule(
        "control",
        ("runtime.control",),
        allowed=("numpy", "scipy", *SOLVERS, "runtime.control", "runtime.physics", *BASE),
    ),
    Rule(
        "runtime",
        ("runtime",),
        forbidden=("synthesis", "studies", "jax", "jaxlib", "control", "cvxpy", "casadi"),
    ),
    Rule("synthesis", ("synthesis",), forbidden=("studies",)),
    Rule("studies", ("studies",), forbidden=("synthesis.commands", "synthesis.cli")),
)
BY_NAME = {rule.name: rule for rule in RULES}


def _under(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def imported_names(source: str, module: str, *, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, dotted name) of everything ``module``'s source imports: ``import a.b`` gives
    ``a.b``; ``from a import b`` gives ``a.b`` (b may be a module or an attribute);
    relative imports are resolved against ``module``."""
    package = module if is_package else module.rpartition(".")[0]
    names = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, *([base] if base else [])])
            names += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
        elif isinstance(node, ast.Call) and _is_dynamic_import(node.func) and node.args:
            literal = _literal_prefix(node.args[0])
            if literal:
                names.append((node.lineno, literal))
    return names


def _is_dynamic_import(func) -> bool:
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    return name in ("import_module", "__import__")


def _literal_prefix(arg) -> str:
    """The module name a literal (or the leading literal of an f-string) spells."""
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value
    if isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
        return str(arg.values[0].value).rstrip(".")
    return ""


def violations(rule: Rule, module: str, source: str, *, is_package: bool = False) -> list[str]:
    """``module:line imports name`` for each import of the source that breaks ``rule``."""
    if not _under(module, rule.scope):
        return []
    bad = []
    for line, name in imported_names(source, module, is_package=is_package):
        top = name.split(".")[0]
        disallowed = rule.allowed is not None and not (
            top in STDLIB or top == "__future__" or _under(name, rule.allowed)
        )
        if disallowed or _under(name, rule.forbidden):
            bad.append(f"{module}:{line} imports {name}")
    return bad


def repository_modules() -> list[tuple[str, Path, bool]]:
    """(dotted name, path, is_package) of every module of the three packages."""
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            is_package = parts[-1] == "__init__"
            found.append((".".join(parts[:-1] if is_package else parts), path, is_package))
    return found


MODULES = repository_modules()


@pytest.mark.parametrize("rule", RULES, ids=lambda r: r.name)
def test_every_module_keeps_the_direction(rule):
    in_scope = [(m, p, pkg) for m, p, pkg in MODULES if _under(m, rule.scope)]
    assert in_scope, f"rule {rule.name}: no module in {rule.scope}"
    bad = [v for m, p, pkg in in_scope for v in violations(rule, m, p.read_text(), is_package=pkg)]
    assert bad == []


# (rule, module, source): each breaks its rule, in one of the ways an import is written.
BREAKING = [
    ("physics", "runtime.physics.valve", "import scipy.optimize"),
    ("physics", "runtime.physics.valve", "def f():\n    import jax.numpy as jnp\n"),
    ("physics", "runtime.physics.plant", "from runtime import scalarxp"),
    ("physics", "runtime.physics.plant", "from runtime.control.pressure import law"),
    ("physics", "runtime.physics.plant", "from ..telemetry import TICK_TOPIC"),
    ("base", "runtime.units", "from runtime.physics.params import PlantParams"),
    ("base", "runtime.xputil", "import scipy"),
    ("control", "runtime.control.mpc", "import cvxpy"),
    ("control", "runtime.control.lqg", "from runtime.loop import run"),
    ("control", "runtime.control.pressure", "from .. import telemetry"),
    ("runtime", "runtime.loop", "import jax"),
    ("runtime", "runtime.cli", "def main():\n    from synthesis.emit import emit\n"),
    ("runtime", "runtime.bench", "import control as ct"),
    ("runtime", "runtime.io.udp", "from casadi import SX"),
    ("runtime", "runtime.artifact", "import importlib\nimportlib.import_module('studies.x')"),
    ("synthesis", "synthesis.figures", "import studies.figures"),
    ("synthesis", "synthesis.figures", "def f():\n    from studies import common\n"),
    ("synthesis", "synthesis.figures", "import importlib\nimportlib.import_module(f'studies.{x}')"),
    ("studies", "studies.figures.fig4", "from synthesis.commands.identify import plot_valve"),
    ("studies", "studies.figures.fig6", "from synthesis import commands"),
    ("studies", "studies.common", "def f():\n    import synthesis.cli\n"),
]
# The same rules accept these (the imports the layers are meant to have).
KEEPING = [
    ("physics", "runtime.physics.plant", "import math\nimport numpy as np\nfrom . import valve"),
    ("physics", "runtime.physics.params", "from runtime.fileio import read_toml"),
    ("base", "runtime.fileio", "import tomllib\nfrom runtime.errors import ConfigError"),
    ("control", "runtime.control.mpc", "import osqp\nimport daqp\nimport scipy.sparse"),
    ("control", "runtime.control.pressure", "from runtime.physics.valve import iso6358_flow"),
    ("runtime", "runtime.loop", "from runtime.control import lqg\nfrom . import scalarxp"),
    ("synthesis", "synthesis.figures", "from importlib.metadata import entry_points"),
    ("studies", "studies.figures.fig4", "from synthesis.identify.summary import valve_summary"),
]


@pytest.mark.parametrize(("rule", "module", "source"), BREAKING)
def test_each_rule_fails_on_a_violation(rule, module, source):
    assert violations(BY_NAME[rule], module, source)


@pytest.mark.parametrize(("rule", "module", "source"), KEEPING)
def test_each_rule_accepts_the_intended_imports(rule, module, source):
    assert violations(BY_NAME[rule], module, source) == []


def test_every_figure_module_is_registered_as_an_entry_point():
    """Each module of studies/figures is in the ``softarm.figures`` group under its own
    name, and loads with the interface the runner calls."""
    from synthesis import figures

    modules = sorted(p.stem for p in (ROOT / "studies" / "figures").glob("[!_]*.py"))
    found = figures.registered()
    assert sorted(found) == modules
    for name, entry in found.items():
        assert entry.value == f"studies.figures.{name}"
        module = entry.load()
        assert all(callable(getattr(module, f, None)) for f in ("validate", "compute", "plot"))


def test_an_unknown_figure_names_the_registered_ones():
    from runtime.errors import ConfigError
    from synthesis import figures

    with pytest.raises(ConfigError, match="study.figure") as error:
        figures.prepare({"study": {"kind": "figure", "figure": "fig5"}})
    assert all(repr(name) in str(error.value) for name in figures.available())
    with pytest.raises(ConfigError, match="study.figure"):
        figures.prepare({"study": {"kind": "figure", "figure": ["fig4"]}})


def test_importing_the_runtime_does_not_import_the_synthesis_stack():
    code = (
        "import sys, pkgutil, importlib, runtime\n"
        "for m in pkgutil.walk_packages(runtime.__path__, 'runtime.'):\n"
        "    if not m.name.endswith('__main__'):\n"
        "        importlib.import_module(m.name)\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r}]\n"
        "print(','.join(sorted(bad)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
