"""Operator mutation testing of ``runtime/physics/`` and ``runtime/control/``.

Each mutant is one small edit of one module: an arithmetic operator swapped (+ -, * /,
** -> *), a term of a sum dropped, a unary minus removed, a comparison moved across its
boundary (< <=, > >=, == !=), a number constant c -> c + 1, ``maximum`` <-> ``minimum``,
the branches of a ``where`` swapped, ``and`` <-> ``or``. Docstrings and imports are left
alone. A mutant is *killed* when the module's fast tests (``SELECTION``) fail on it.

The tests run in a scratch copy of the repository's tracked files under ``--out``; the
working tree is never edited. The parent imports the third-party stack once, then forks
one child per mutant, which writes the mutated file into the copy, swaps the mutated code
into the already imported module and runs the selected tests with ``-x``.

Survivors argued equivalent are listed, with the reason, in ``tools/equivalent_mutants.toml``
keyed by module, function and the edit's text, so the list survives unrelated line moves.

    python tools/mutate.py list runtime/physics/plant.py
    python tools/mutate.py run runtime/physics/plant.py --out /tmp/mut [--sample 40 --seed 0]
    python tools/mutate.py summary --out /tmp/mut [--json]

Exit codes: 0 done; 1 a surviving mutant not argued equivalent (``summary``); 2 bad input.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import types
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EQUIVALENT_FILE = REPO / "tools" / "equivalent_mutants.toml"
MARKER = ".mutation-output"

_PLANT = "tests/test_plant.py::test_"
POLY = _PLANT + "closed_bladders_follow_the_polytropic_law"
EQ10 = _PLANT + "eq10_inverts_eq1_for_any_kappa"
RK4 = _PLANT + "rk4_matches_solve_ivp_dop853_on_the_same_rhs"
MASS = _PLANT + "air_mass_is_conserved"
DELAY = _PLANT + "transport_delay_shifts_the_arm_response"
STOP = _PLANT + "end_stop_contact_is_the_damped_oscillator_of_its_parameters"
LUGRE = [
    _PLANT + "lugre_steady_sliding_friction_is_the_stribeck_curve",
    _PLANT + "lugre_bristles_relax_exponentially_at_the_lugre_rate",
]
PWM = _PLANT + "averaged_and_resolved_pwm_agree_on_mean_pressure_at_steady_duty"

# the fast tests that cover each module, most discriminating and fastest first (-x stops at
# the first failure)
SELECTION = {
    "runtime/physics/chamber.py": [
        _PLANT + "bladder_volume_slopes_are_the_derivatives_of_the_volumes",
        EQ10,
        POLY,
        "tests/test_pressure_loop.py",
        MASS,
        RK4,
    ],
    "runtime/physics/mechanics.py": [
        "tests/test_eq6.py",
        STOP,
        *LUGRE,
        "tests/test_linearize.py",
        POLY,
        RK4,
        DELAY,
    ],
    "runtime/physics/integrate.py": ["tests/test_integrate.py", POLY, RK4, DELAY],
    "runtime/physics/valve.py": [
        "tests/test_valve.py",
        "tests/test_pressure_loop.py",
        RK4,
        MASS,
        PWM,
    ],
    "runtime/physics/plant.py": [
        _PLANT + "initial_state_sensors_and_tick_end_are_what_they_say",
        _PLANT + "each_restriction_is_iso6358_between_its_own_two_pressures",
        _PLANT + "delayed_dp_interpolates_the_history_and_clamps_at_its_ends",
        _PLANT + "each_valve_feeds_its_own_bladder_and_the_source_counts_the_inlets",
        _PLANT + "the_arm_row_includes_the_end_stop",
        _PLANT + "the_bypass_bleeds_each_bladder_to_ambient",
        _PLANT + "a_fractional_delay_shifts_a_ramp_by_exactly_that_delay",
        _PLANT + "step_config_covers_the_delay_it_is_built_for",
        _PLANT + "step_config_refuses_what_it_cannot_integrate",
        EQ10,
        STOP,
        POLY,
        RK4,
        MASS,
        _PLANT + "numpy_and_jax_paths_agree",
        DELAY,
        PWM,
        _PLANT + "failures_are_values_in_a_batch",
        "tests/test_eq6.py",
        "tests/test_linearize.py",
    ],
    "runtime/physics/params.py": ["tests/test_params.py", "tests/test_plant.py"],
    "runtime/control/pressure.py": [
        "tests/test_law_oracles.py",
        "tests/test_pressure_loop.py",
        EQ10,
    ],
    "runtime/control/lqg.py": ["tests/test_law_oracles.py", "tests/test_lqg.py"],
    "runtime/control/schedule.py": ["tests/test_schedule.py", "tests/test_law_oracles.py"],
    "runtime/control/mpc.py": ["tests/test_daqp.py", "tests/test_mpc.py"],
    "runtime/control/nmpc.py": ["tests/test_nmpc.py"],
}

CMP_SWAP = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
}
BIN_SWAP = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.Pow: ast.Mult,
    ast.BitAnd: ast.BitOr,
    ast.BitOr: ast.BitAnd,
    ast.Mod: ast.Mult,
}
CALL_SWAP = {"maximum": "minimum", "minimum": "maximum"}


class UsageError(Exception):
    """Bad command-line input: exit 2 with the message."""


def _docstrings(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.FunctionDef | ast.ClassDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                skip.add(id(body[0].value))
    return skip


def _owners(tree: ast.Module, source: str) -> dict[int, tuple[str, str]]:
    """node id -> (name, digest) of the top-level statement holding it."""
    owner = {}
    for top in tree.body:
        name = getattr(top, "name", "<module>")
        digest = hashlib.sha256(ast.get_source_segment(source, top).encode()).hexdigest()[:16]
        for node in ast.walk(top):
            owner.setdefault(id(node), (name, digest))
    return owner


def _edits(node: ast.AST) -> list[tuple[str, str]]:
    """(new source, kind) for each mutation of ``node``."""

    def text(n):
        return "(" + ast.unparse(n) + ")"

    out = []
    if isinstance(node, ast.BinOp):
        op = type(node.op)
        if op in BIN_SWAP:
            swapped = BIN_SWAP[op]
            out.append(
                (
                    text(ast.BinOp(node.left, swapped(), node.right)),
                    f"{op.__name__}->{swapped.__name__}",
                )
            )
        if op in (ast.Add, ast.Sub):
            out.append((text(node.left), "drop right term"))
            right = node.right if op is ast.Add else ast.UnaryOp(ast.USub(), node.right)
            out.append((text(right), "drop left term"))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        out.append((text(node.operand), "drop unary minus"))
    elif isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in CMP_SWAP:
        op = type(node.ops[0])
        new = ast.Compare(node.left, [CMP_SWAP[op]()], node.comparators)
        out.append((text(new), f"{op.__name__}->{CMP_SWAP[op].__name__}"))
    elif isinstance(node, ast.BoolOp):
        other = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        out.append((text(ast.BoolOp(other, node.values)), "and<->or"))
    elif isinstance(node, ast.Constant) and type(node.value) in (int, float):
        out.append((repr(node.value + 1), "const+1"))
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
        name = node.func.attr
        if name in CALL_SWAP:
            func = ast.Attribute(node.func.value, CALL_SWAP[name], ast.Load())
            out.append(
                (
                    ast.unparse(ast.Call(func, node.args, node.keywords)),
                    f"{name}->{CALL_SWAP[name]}",
                )
            )
        if name == "where" and len(node.args) == 3:
            a = node.args
            out.append((ast.unparse(ast.Call(node.func, [a[0], a[2], a[1]], [])), "where swap"))
    return out


def mutants(source: str) -> list[dict]:
    """Every mutant of a module's source, in source order, numbered from 0.

    Each is a dict: id, line, func (the top-level def or class it lies in), kind, old and
    new (the replaced and replacing text), start and end (character offsets).
    """
    tree = ast.parse(source)
    skip, owner = _docstrings(tree), _owners(tree, source)
    lines = source.splitlines(keepends=True)
    offsets = [0]
    for line in lines:
        offsets.append(offsets[-1] + len(line))

    def offset(lineno, col):  # ast columns count UTF-8 bytes
        return offsets[lineno - 1] + len(lines[lineno - 1].encode()[:col].decode())

    found, seen = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom) or id(node) in skip:
            continue
        if not hasattr(node, "lineno"):
            continue
        start = offset(node.lineno, node.col_offset)
        end = offset(node.end_lineno, node.end_col_offset)
        for new, kind in _edits(node):
            if (start, end, new) in seen:
                continue
            try:
                ast.parse(source[:start] + new + source[end:])
            except SyntaxError:
                continue
            seen.add((start, end, new))
            first, last = offsets[node.lineno - 1], offsets[node.end_lineno]
            func, digest = owner.get(id(node), ("?", ""))
            before = " ".join(source[first:last].split())
            after = " ".join((source[first:start] + new + source[end:last]).split())
            found.append(
                {
                    "line": node.lineno,
                    "func": func,
                    "kind": kind,
                    "old": source[start:end],
                    "new": new,
                    "start": start,
                    "end": end,
                    "before": before,
                    "after": after,
                    # a result stays valid while the statement holding the mutant is unchanged
                    "key": [func, digest, before, after],
                }
            )
    found.sort(key=lambda m: (m["start"], m["kind"]))
    for i, m in enumerate(found):
        m["id"] = i
    return found


def equivalent(module: str) -> dict[tuple[str, str, str], str]:
    """(func, before, after) -> reason, for the module's survivors argued equivalent.

    ``before`` and ``after`` are the mutated line(s), whitespace collapsed, as in
    :func:`mutants`: unique per mutant and unaffected by lines moving.
    """
    if not EQUIVALENT_FILE.exists():
        return {}
    table = tomllib.loads(EQUIVALENT_FILE.read_text(encoding="utf-8"))
    return {(e["func"], e["before"], e["after"]): e["reason"] for e in table.get(module, [])}


def _copy_tree(out: Path, module: str) -> Path:
    """A scratch copy of the repository's files (tracked, and untracked ones git does not
    ignore), one per module so that runs of different modules may go on side by side."""
    tree = out / "trees" / module.replace("/", "_").removesuffix(".py")
    if tree.exists():
        shutil.rmtree(tree)
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    for rel in files:
        src = REPO / rel
        if src.is_file():
            (tree / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, tree / rel)
    return tree


def _swap_code(old: types.FunctionType, new: types.FunctionType) -> None:
    old.__code__ = new.__code__
    old.__defaults__ = new.__defaults__
    old.__kwdefaults__ = new.__kwdefaults__


def _swap_in(module_name: str, mutated: str) -> None:
    """Make the imported module behave as the mutated source.

    The code of each function and method is swapped in place, so every ``from … import``
    of it sees the mutant; a changed module-level constant is rebound wherever it was
    imported.
    """
    module = sys.modules[module_name]
    ns = {"__name__": module_name, "__file__": module.__file__}
    exec(compile(mutated, module.__file__, "exec"), ns)
    for key, new in ns.items():
        old = getattr(module, key, None)
        if isinstance(new, types.FunctionType) and isinstance(old, types.FunctionType):
            if old.__module__ == module_name:
                _swap_code(old, new)
        elif isinstance(new, type) and isinstance(old, type) and old.__module__ == module_name:
            for attr, value in vars(new).items():
                prev = vars(old).get(attr)
                if isinstance(value, types.FunctionType) and isinstance(prev, types.FunctionType):
                    _swap_code(prev, value)
                elif isinstance(value, classmethod | staticmethod) and type(prev) is type(value):
                    _swap_code(prev.__func__, value.__func__)
                elif isinstance(value, property) and isinstance(prev, property):
                    _swap_code(prev.fget, value.fget)
        elif not isinstance(new, types.ModuleType) and not key.startswith("__"):
            try:
                same = bool(old is new or (type(old) is type(new) and old == new))
            except Exception:  # arrays: ambiguous truth value
                same = False
            if not same:
                for other in list(sys.modules.values()):
                    if other is not None and getattr(other, key, None) is old:
                        setattr(other, key, new)


def _run_one(tree: Path, module: str, source: str, mutant: dict | None, timeout: float) -> dict:
    """Fork, apply ``mutant`` (None: the unmutated module), run the selection; the verdict."""
    target = tree / module
    text = (
        source
        if mutant is None
        else source[: mutant["start"]] + mutant["new"] + source[mutant["end"] :]
    )
    started = time.monotonic()
    pid = os.fork()
    if pid == 0:
        try:
            sys.dont_write_bytecode = True
            target.write_text(text, encoding="utf-8")
            _swap_in(module[:-3].replace("/", "."), text)
            import pytest

            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
            os._exit(int(pytest.main(["-x", "-q", "-p", "no:cacheprovider", *SELECTION[module]])))
        except BaseException:
            import traceback

            (tree / "mutate-child-error.txt").write_text(traceback.format_exc(), encoding="utf-8")
            os._exit(99)
    status: int | str = "timeout"
    while time.monotonic() < started + timeout:
        done, raw = os.waitpid(pid, os.WNOHANG)
        if done:
            status = os.waitstatus_to_exitcode(raw)
            break
        time.sleep(0.1)
    else:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    target.write_text(source, encoding="utf-8")
    if status == 0:
        verdict = "survived"
    elif status == 1:
        verdict = "killed"
    elif status == "timeout":
        verdict = "killed (timeout)"  # an infinite loop, or a machine too loaded: look again
    else:
        verdict = f"error (exit {status})"  # a crash of the tool itself: not counted as killed
    record = {k: mutant[k] for k in ("id", "line", "func", "kind", "old", "new")} if mutant else {}
    return {**record, "verdict": verdict, "seconds": round(time.monotonic() - started, 1)}


def _preimport(tree: Path) -> None:
    """Import the stack once in the parent so that each forked child starts warm."""
    sys.path.insert(0, str(tree))
    os.chdir(tree)
    os.environ["PYTHONPATH"] = str(tree)
    for name in (
        "numpy",
        "scipy.integrate",
        "scipy.linalg",
        "pytest",
        "jax",
        "jax.numpy",
        "control",
        "runtime.physics.plant",
        "runtime.control.schedule",
        "runtime.control.mpc",
        "runtime.control.nmpc",
        "synthesis.closed_loop",
        "synthesis.linearize",
        "synthesis.lqg",
        "synthesis.mpc",
        "synthesis.simulate",
        "synthesis.cli",
    ):
        __import__(name)


def _results_path(out: Path, module: str) -> Path:
    return out / "results" / (module.replace("/", "_") + ".jsonl")


def _current_results(path: Path, generated: list[dict]) -> dict[int, dict]:
    """Mutant id -> its latest result, for the mutants ``generated`` (from :func:`mutants`).

    A result counts while the top-level statement holding its mutant is unchanged (its
    ``key``); edits elsewhere in the module do not void it.
    """
    by_key = {tuple(m["key"]): m for m in generated}
    latest = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        r = json.loads(line)
        m = by_key.get(tuple(r.get("key", ())))
        if m is not None:
            latest[m["id"]] = {**r, "id": m["id"], "line": m["line"]}
    return latest


def _prepare_out(out: Path) -> None:
    if out.exists() and not (out / MARKER).exists():
        if any(out.iterdir()):
            raise UsageError(
                f"--out {out}: exists and was not written by this tool; pick a new directory"
            )
    (out / "results").mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("tools/mutate.py\n", encoding="utf-8")


def _module(name: str) -> str:
    if name not in SELECTION:
        raise UsageError(f"module {name!r}: no test selection; one of {', '.join(SELECTION)}")
    return name


def cmd_list(args) -> int:
    for m in mutants((REPO / _module(args.module)).read_text(encoding="utf-8")):
        print(m["id"], m["line"], m["func"], m["kind"], repr(m["old"]), "->", repr(m["new"]))
    return 0


def cmd_run(args) -> int:
    module = _module(args.module)
    source = (REPO / module).read_text(encoding="utf-8")
    todo = mutants(source)
    random.Random(args.seed).shuffle(todo)  # any prefix is a uniform random sample
    if args.sample is not None:
        todo = todo[: args.sample]
    out = Path(args.out)
    _prepare_out(out)
    results = _results_path(out, module)
    current = _current_results(results, todo) if results.exists() else {}
    if args.survivors:  # after a new test: run again what survived and is not argued equivalent
        argued = equivalent(module)
        todo = [
            m
            for m in todo
            if current.get(m["id"], {}).get("verdict") == "survived"
            and (m["func"], m["before"], m["after"]) not in argued
        ]
        current = {}
    tree = _copy_tree(out, module)
    _preimport(tree)
    null = _run_one(tree, module, source, None, args.timeout)
    if null["verdict"] != "survived":
        raise UsageError(
            f"{module}: its selected tests fail on the unmutated source ({null['verdict']})"
        )
    print(f"{module}: unmutated source passes its selection in {null['seconds']} s", flush=True)
    with results.open("a", encoding="utf-8") as sink:
        for m in todo:
            if m["id"] in current:
                continue
            r = _run_one(tree, module, source, m, args.timeout)
            r["key"] = m["key"]
            sink.write(json.dumps(r) + "\n")
            sink.flush()
            print(
                r["id"],
                r["verdict"],
                r["seconds"],
                r["func"],
                r["kind"],
                r["old"],
                "->",
                r["new"],
                flush=True,
            )
    return 0


def summarize(out: Path) -> dict:
    """Per module: mutants generated and run, killed, survivors (equivalent or not)."""
    modules = {}
    for module in SELECTION:
        path = _results_path(out, module)
        if not path.exists():
            continue
        source = (REPO / module).read_text(encoding="utf-8")
        found = mutants(source)
        latest = _current_results(path, found)
        generated = len(found)
        argued = equivalent(module)
        lines = {m["id"]: (m["func"], m["before"], m["after"]) for m in found}
        survivors = [r for r in latest.values() if r["verdict"] == "survived"]
        eq = [r for r in survivors if lines[r["id"]] in argued]
        live = [
            {**r, "before": lines[r["id"]][1], "after": lines[r["id"]][2]}
            for r in survivors
            if lines[r["id"]] not in argued
        ]
        errors = [r for r in latest.values() if r["verdict"].startswith("error")]
        killed = sum(r["verdict"].startswith("killed") for r in latest.values())
        modules[module] = {
            "generated": generated,
            "run": len(latest),
            "killed": killed,
            "equivalent": len(eq),
            "errors": len(errors),
            "surviving": [
                {k: r[k] for k in ("id", "line", "func", "kind", "old", "new", "before", "after")}
                for r in live
            ],
        }
    killed = sum(m["killed"] for m in modules.values())
    live = sum(len(m["surviving"]) for m in modules.values())
    total = {
        "generated": sum(m["generated"] for m in modules.values()),
        "run": sum(m["run"] for m in modules.values()),
        "killed": killed,
        "equivalent": sum(m["equivalent"] for m in modules.values()),
        "surviving": live,
        "kill_rate_non_equivalent": killed / (killed + live) if killed + live else None,
    }
    return {"modules": modules, "total": total}


def cmd_summary(args) -> int:
    summary = summarize(Path(args.out))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for module, m in summary["modules"].items():
            print(
                f"{module}: {m['run']}/{m['generated']} run, {m['killed']} killed, "
                f"{m['equivalent']} equivalent, {len(m['surviving'])} surviving, "
                f"{m['errors']} errors"
            )
            for r in m["surviving"]:
                print(
                    f"    #{r['id']} line {r['line']} {r['func']}: {r['kind']}: "
                    f"{r['old']} -> {r['new']}"
                )
        t = summary["total"]
        rate = (
            "n/a"
            if t["kill_rate_non_equivalent"] is None
            else f"{100 * t['kill_rate_non_equivalent']:.1f}%"
        )
        print(
            f"total: {t['run']}/{t['generated']} run, {t['killed']} killed, "
            f"{t['equivalent']} equivalent, "
            f"{t['surviving']} surviving: {rate} of non-equivalent mutants killed"
        )
    return 1 if summary["total"]["surviving"] else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tools/mutate.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("list", help="print a module's mutants")
    p.add_argument("module", help="e.g. runtime/physics/plant.py")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser(
        "run", help="run a module's mutants (resumes: results already there are kept)"
    )
    p.add_argument("module")
    p.add_argument("--out", required=True, help="directory for the scratch tree and results")
    p.add_argument("--sample", type=int, help="run only this many mutants, drawn uniformly")
    p.add_argument("--seed", type=int, default=0, help="seed of the draw order (default 0)")
    p.add_argument("--survivors", action="store_true", help="run again only the survivors")
    p.add_argument(
        "--timeout", type=float, default=300.0, help="seconds per mutant; a timeout kills"
    )
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("summary", help="kill rates and the survivors not argued equivalent")
    p.add_argument("--out", required=True)
    p.add_argument("--json", action="store_true", help="machine-readable summary on stdout")
    p.set_defaults(func=cmd_summary)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
