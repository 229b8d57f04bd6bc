"""Hostile artifacts: every field of controller.json (``meta`` included) and every array of
controller.npz, mutated by a grammar of bad values; each mutation must be refused with an
ArtifactError naming a field, never a traceback and never a loaded controller.

The grammar, per JSON leaf: a wrong type (string, null, list, object, bool), a number far
outside any admissible range (+-1e300 added), an integer too large for a float (400
digits), NaN / Infinity tokens, 1e400 (inf once parsed), or the leaf dropped; per object:
an unknown key (where the schema is closed) or a duplicate key; per array: NaN / inf, a
wrong rank, a non-real dtype, dropped, zero or negative scales; per file: truncated, or
not UTF-8. ``meta.metrics`` is free-form provenance: only the container is mutated. The
README's reliability figure is the count printed by ``test_every_field_mutated``.
"""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime import artifact
from runtime.control.mpc import OsqpSettings
from runtime.errors import ArtifactError
from runtime.physics.params import reference_params
from synthesis.candidates import mpc_params, outer_design, pressure_loop
from synthesis.study import Candidate

PLANT = reference_params()
HUGE = 10**400  # 401 digits: a valid JSON integer that no float can hold


def _save(out, kind: str):
    cand = Candidate(name=kind, design="mpc" if kind == "mpc" else "lqg-aware", jitter_amp=4e3)
    law = outer_design(cand).law
    artifact.save(
        out,
        name=cand.name,
        law=law,
        pressure=pressure_loop(cand, PLANT),
        limits={
            "p_trip": 4.0e5 + PLANT.gas.p0,
            "alpha_max": 0.87,
            "beta_max": 0.52,
            "u_max": float(np.max(law.u_max)),
        },
        compute_delay_ticks=1,
        meta={
            "plant_digest": PLANT.digest(),
            "plant": PLANT.stored_dict(),
            "source_commit": "0" * 40,
            "evaluation": {"seed": 0, "duration_s": 3.0, "substeps": 5, "pwm": "resolved"},
            "metrics": {"note": "test"},
        },
        known_y=0.01 * np.random.default_rng(0).standard_normal((20, law.C.shape[0])),
        mpc=mpc_params(cand, PLANT, law) if kind == "mpc" else None,
        osqp=OsqpSettings() if kind == "mpc" else None,
    )
    return out


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A valid LQG and a valid MPC artifact (saved directly: no replay needed here)."""
    root = tmp_path_factory.mktemp("good")
    return {kind: _save(root / kind, kind) for kind in ("lqg", "mpc")}


def leaves(node, prefix=()):
    """Every (path, value) of a JSON document; a list counts as one leaf."""
    if isinstance(node, dict):
        for key, value in node.items():
            if prefix + (key,) == ("meta", "metrics"):
                yield prefix + (key,), value  # free-form provenance: the container only
            else:
                yield from leaves(value, prefix + (key,))
    else:
        yield prefix, node


def objects(node, prefix=()):
    """Every (path, object) of a JSON document, the root included."""
    if isinstance(node, dict):
        yield prefix, node
        for key, value in node.items():
            yield from objects(value, prefix + (key,))


# objects whose keys the loader reads exhaustively (meta and meta.evaluation may carry more
# provenance; meta.metrics is free-form)
OPEN = {("meta",), ("meta", "evaluation"), ("meta", "metrics")}


def bad_values(value):
    """Values that no field holding ``value`` may take (the mutation grammar)."""
    wrong_type = ["x", None, [1, 2], {"a": 1}, True]
    if isinstance(value, bool):
        return [v for v in wrong_type if not isinstance(v, bool)] + [1, 0.0]
    if isinstance(value, int | float):
        return wrong_type + [value + 1e300, value - 1e300, HUGE, -HUGE, "NaN", "Infinity", "1e400"]
    if isinstance(value, str):
        return [5, None, [value], {"a": value}, True, ""]
    if isinstance(value, list):
        return ["x", 5, None, {"a": 1}, [], value + [value[-1]]]
    return [None, "x", 5, [1]]  # an object (meta.metrics)


def dump(doc, tokens: dict[str, str]) -> str:
    """JSON text; string placeholders in ``tokens`` become raw tokens (NaN, 1e400)."""
    text = json.dumps(doc)
    for placeholder, raw in tokens.items():
        text = text.replace(json.dumps(placeholder), raw)
    return text


def set_path(doc, path, value):
    node = doc
    for part in path[:-1]:
        node = node[part]
    if value is _DROP:
        del node[path[-1]]
    else:
        node[path[-1]] = value


_DROP = object()


def json_mutations(doc):
    """Every JSON mutation of the grammar, as (description, text)."""
    out = []
    for path, value in leaves(doc):
        for i, bad in enumerate([*bad_values(value), _DROP]):
            mutated = json.loads(json.dumps(doc))
            tokens = {}
            if isinstance(bad, str) and bad in ("NaN", "Infinity", "1e400"):
                placeholder = f"@@token{i}@@"
                tokens[placeholder], bad = bad, placeholder
            if path == ("name",) and bad == "":
                pass  # an empty name is refused
            set_path(mutated, path, bad)
            out.append((f"{'.'.join(path)} <- {'drop' if bad is _DROP else repr(bad)[:30]}",
                        dump(mutated, tokens)))  # fmt: skip
    for path, node in objects(doc):
        if path not in OPEN:
            mutated = json.loads(json.dumps(doc))
            target = mutated
            for part in path:
                target = target[part]
            target["surplus"] = 1
            out.append((f"{'.'.join(path) or '<root>'} + unknown key", json.dumps(mutated)))
        if node:  # a duplicate of the object's first key, same value, appended at its end
            first = next(iter(node))
            out.append((f"{'.'.join(path) or '<root>'} duplicate {first}", _duplicate(doc, path)))
    return out


def _duplicate(doc, path) -> str:
    marker = "__dup_marker__"
    mutated = json.loads(json.dumps(doc))
    target = mutated
    for part in path:
        target = target[part]
    first = next(iter(target))
    target[marker] = target[first]
    return json.dumps(mutated).replace(json.dumps(marker), json.dumps(first))


def write(src, dst, *, json_text=None, arrays=None):
    """``dst``: a copy of the artifact ``src`` with its JSON text or its arrays replaced."""
    dst.mkdir(exist_ok=True)
    if json_text is None:
        shutil.copyfile(src / "controller.json", dst / "controller.json")
    else:
        (dst / "controller.json").write_text(json_text)
    if arrays is None:
        shutil.copyfile(src / "controller.npz", dst / "controller.npz")
    else:
        np.savez(dst / "controller.npz", **arrays)
    return dst


def refused(path) -> ArtifactError:
    with pytest.raises(ArtifactError) as info:
        artifact.load(path)
    assert info.value.key and info.value.message
    return info.value


def test_every_field_mutated(good, tmp_path):
    """Exhaustive: each JSON mutation of the grammar on both artifacts is refused."""
    total = 0
    fields = set()
    for kind, src in good.items():
        artifact.load(src)  # the unmutated artifact loads
        doc = json.loads((src / "controller.json").read_text())
        for what, text in json_mutations(doc):
            try:
                refused(write(src, tmp_path / "m", json_text=text))
            except BaseException:
                print(f"accepted or crashed: {kind} {what}")
                raise
            total += 1
            fields.add(what.split(" ")[0])
    print(f"{total} JSON mutations over {len(fields)} fields, all refused")
    assert {"meta.evaluation.substeps", "meta.evaluation.pwm", "meta.plant_digest"} <= fields
    assert "meta.plant.valve.C" in fields and "osqp.max_iter" in fields and total > 1000


def array_mutation(arrays, rng_choice, key, how):
    out = dict(arrays)
    arr = np.asarray(arrays[key])
    if how == "nan":
        a = arr.astype(float).copy()
        a.flat[rng_choice % a.size] = np.nan
        out[key] = a
    elif how == "inf":
        a = arr.astype(float).copy()
        a.flat[rng_choice % a.size] = -np.inf
        out[key] = a
    elif how == "flatten":
        out[key] = arr.reshape(-1) if arr.ndim != 1 else arr.reshape(1, -1, 1)
    elif how == "extra_axis":
        out[key] = arr[None, ...]
    elif how == "complex":
        out[key] = arr.astype(complex) + 1j
    elif how == "bool":
        out[key] = arr.astype(bool)
    elif how == "text":
        out[key] = np.array(["x"] * max(arr.size, 1))
    elif how == "drop":
        del out[key]
    elif how == "zero":
        out[key] = np.zeros_like(arr)
    elif how == "negate":  # sign of a scale, a gain or the known answers
        out[key] = -arr if np.any(arr != 0) else arr - 1.0
    elif how == "huge":
        a = arr.astype(float).copy()
        a.flat[rng_choice % a.size] = 1e300
        out[key] = a
    return out


HOWS = ["nan", "inf", "flatten", "extra_axis", "complex", "bool", "text", "drop", "huge"]
# "zero"/"negate" change a law to another law; they are refused for these arrays
# (scales, limits, known answers, the gains that make the loop stable)
SIGNED = {"y_scale", "u_scale", "u_max", "K", "known_u"}


@settings(
    derandomize=True,
    max_examples=400,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_mutated_arrays_are_refused(good, tmp_path, data):
    kind = data.draw(st.sampled_from(["lqg", "mpc"]))
    src = good[kind]
    with np.load(src / "controller.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    key = data.draw(st.sampled_from(sorted(arrays)))
    hows = HOWS + (["zero", "negate"] if key in SIGNED else [])
    how = data.draw(st.sampled_from(hows))
    if key == "mpc_horizon" and how in ("nan", "inf", "huge"):
        how = "complex"
    index = data.draw(st.integers(0, 10_000))
    mutated = array_mutation(arrays, index, key, how)
    error = refused(write(src, tmp_path / "a", arrays=mutated))
    assert error.key.startswith(("controller.npz", "mpc", "lqg")), (key, how, error)


def test_unknown_array_and_mpc_arrays_in_an_lqg_artifact_are_refused(good, tmp_path):
    with np.load(good["lqg"] / "controller.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    assert refused(write(good["lqg"], tmp_path / "u", arrays={**arrays, "W": np.eye(2)})).key == (
        "controller.npz:W"
    )
    with np.load(good["mpc"] / "controller.npz") as npz:
        mpc = {k: npz[k] for k in npz.files if k.startswith("mpc_")}
    assert refused(write(good["lqg"], tmp_path / "v", arrays={**arrays, **mpc})).key.startswith(
        "controller.npz:mpc_"
    )


@pytest.mark.parametrize(
    ("key", "value", "field"),
    [
        ("B_d", lambda a: a.reshape(-1), "controller.npz:B_d"),  # issue item 7: 1-D B_d
        ("y_scale", lambda a: a * 0.0, "controller.npz:y_scale"),  # issue item 11
        ("u_scale", lambda a: -a, "controller.npz:u_scale"),
        ("known_y", lambda a: a[:0], "controller.npz:known_y"),
        ("mpc_horizon", lambda a: np.asarray(10**9), "controller.npz:mpc_horizon"),
    ],
)
def test_named_array_faults(good, tmp_path, key, value, field):
    src = good["mpc"]
    with np.load(src / "controller.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays[key] = value(arrays[key])
    assert refused(write(src, tmp_path / "a", arrays=arrays)).key == field


def edited(src, dst, fn):
    doc = json.loads((src / "controller.json").read_text())
    fn(doc)
    return write(src, dst, json_text=json.dumps(doc))


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d["meta"]["evaluation"].update(substeps="abc"), "meta.evaluation.substeps"),
        (lambda d: d["meta"]["evaluation"].update(substeps=0), "meta.evaluation.substeps"),
        (lambda d: d["meta"]["evaluation"].update(pwm="smooth"), "meta.evaluation.pwm"),
        (lambda d: d["meta"].update(plant_digest="0" * 64), "meta.plant_digest"),
        (lambda d: d["meta"]["plant"].update({"valve.C": 1e300}), "meta.plant.valve.C"),
        (lambda d: d["meta"]["plant"].update({"supply.p_src": 5e4}), "meta.plant.supply.p_src"),
        (lambda d: d["meta"]["plant"].pop("arm.k"), "meta.plant.arm.k"),
        (lambda d: d["meta"].update(plant=[1, 2]), "meta.plant"),
        (lambda d: d["pressure_loop"]["valve"].update(C=1e300), "pressure_loop.valve.C"),
        (lambda d: d["pressure_loop"].update(p_max=5e4), "pressure_loop.p_max"),
        (lambda d: d["timing"].update(compute_delay_ticks=HUGE), "timing.compute_delay_ticks"),
        (lambda d: d["signals"].update(u=["delta_p_des", "bar"]), "signals.u"),
        (lambda d: d.update(name="\x1b[2J"), "name"),
        (lambda d: d["osqp"].update(max_iter=HUGE), "osqp.max_iter"),
        (lambda d: d["osqp"].update(time_limit=0.0), "osqp.time_limit"),
    ],
)
def test_named_json_faults(good, tmp_path, edit, field):
    """Issue items 7 and 11: bad meta fields, huge integers, a valve C of 1e300."""
    assert refused(edited(good["mpc"], tmp_path / "a", edit)).key == field


def test_a_duplicate_limit_is_refused(good, tmp_path):
    """Issue item 3: an appended "alpha_max": 1.6 must not relax the limit."""
    text = (good["lqg"] / "controller.json").read_text()
    text, n = re.subn(r'("alpha_max": [^,\n}]+)', r'\1, "alpha_max": 1.6', text, count=1)
    assert n == 1
    error = refused(write(good["lqg"], tmp_path / "d", json_text=text))
    assert "duplicate key 'alpha_max'" in error.message


@pytest.mark.parametrize(
    "blob", [b"\xff\xfe{}", '{"name": "caf\xe9"}'.encode("latin-1"), b"\x00" * 64]
)
def test_binary_controller_json_is_refused(good, tmp_path, blob):
    path = write(good["lqg"], tmp_path / "b")
    (path / "controller.json").write_bytes(blob)
    assert refused(path).key


def test_a_5000_digit_integer_is_refused(good, tmp_path):
    """Beyond Python's int-from-string limit: json.loads raises ValueError, not a JSON error."""
    text = (good["lqg"] / "controller.json").read_text()
    text = text.replace('"compute_delay_ticks": 1', '"compute_delay_ticks": ' + "9" * 5000)
    assert refused(write(good["lqg"], tmp_path / "h", json_text=text)).key == "controller.json"


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: d["meta"]["evaluation"].update(substeps="abc"),  # was int("abc") in deploy
        lambda d: d["meta"]["evaluation"].update(pwm=7),
        lambda d: d["meta"].update(plant={"valve.C": "x"}),
    ],
)
def test_deploy_exits_2_with_one_message(good, tmp_path, capsys, edit):
    from runtime.cli import main as deploy_main

    path = edited(good["lqg"], tmp_path / "a", edit)
    assert deploy_main([str(path), "--lockstep", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: meta.") and "Traceback" not in err
