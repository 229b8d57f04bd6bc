"""Controller artifacts: save/load, validation by field, two-engine replay, deploy command."""

import json
import shutil

import numpy as np
import pytest

from runtime import artifact
from runtime.cli import main as deploy_main
from runtime.control.pressure import default_pressure_params
from runtime.errors import ArtifactError
from runtime.loop import RunOptions
from runtime.physics.params import reference_params
from runtime.physics.plant import StepConfig
from synthesis.emit import emit
from synthesis.lqg import design

PLANT = reference_params()
STEP = StepConfig(substeps=5, history=14)


@pytest.fixture(scope="module")
def emitted(tmp_path_factory):
    """An lqg-aware artifact emitted after a 3 s two-engine replay."""
    out = tmp_path_factory.mktemp("art") / "controller"
    law = design("lqg-aware", u_max=3.0, delay=0.016).law
    controller, replay = emit(
        out,
        name="lqg-aware",
        law=law,
        pressure=default_pressure_params(PLANT, jitter_amp=4000.0),
        plant=PLANT,
        step=STEP,
        compute_delay_ticks=1,
        seed=0,
        options=RunOptions(duration=3.0),
        metrics={"note": "test"},
    )
    return out, controller, replay


def test_runtime_lockstep_reproduces_the_jax_evaluation(emitted):
    """One controller, two engines, one trace: max |dbeta| <= 1e-6 rad (issue: equivalence)."""
    _, _, replay = emitted
    assert replay.max_abs_dbeta <= 1e-6
    assert replay.beta_jax.shape == (600,) and np.max(np.abs(replay.beta_jax)) > 1e-3


def test_load_round_trips(emitted):
    out, controller, _ = emitted
    again = artifact.load(out)
    assert again.name == "lqg-aware" and again.outer_every == 4
    np.testing.assert_array_equal(again.law.K, controller.law.K)
    assert again.pressure.jitter_amp == 4000.0
    assert again.meta["plant_digest"] == PLANT.digest()


def copy(emitted, tmp_path):
    dst = tmp_path / "a"
    shutil.copytree(emitted[0], dst)
    return dst


def edit_json(path, fn):
    doc = json.loads((path / "controller.json").read_text())
    fn(doc)
    (path / "controller.json").write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d.update(schema_version=2), "schema_version"),
        (lambda d: d.update(kind="pid"), "kind"),
        (lambda d: d["rates"].update(outer_hz=60.0), "rates.outer_hz"),
        (lambda d: d["timing"].update(compute_delay_ticks=9), "timing.compute_delay_ticks"),
        (lambda d: d["pressure_loop"].update(tau_p=-0.02), "pressure_loop.tau_p"),
        (lambda d: d["pressure_loop"]["valve"].pop("b"), "pressure_loop.valve"),
        # finite but outside what a plant file admits: the 200 Hz law would divide by zero
        (lambda d: d["pressure_loop"]["valve"].update(r_lam=1.0), "pressure_loop.valve.r_lam"),
        (lambda d: d["pressure_loop"]["valve"].update(r_lam=0.2), "pressure_loop.valve.r_lam"),
        (lambda d: d["pressure_loop"]["gas"].update(T0=-273.0), "pressure_loop.gas.T0"),
        (lambda d: d["pressure_loop"]["bladder"].update(V_min=0.0), "pressure_loop.bladder.V_min"),
        (lambda d: d["limits"].update(p_trip="high"), "limits.p_trip"),
    ],
)
def test_bad_json_fields_are_named(emitted, tmp_path, edit, field):
    path = copy(emitted, tmp_path)
    edit_json(path, edit)
    with pytest.raises(ArtifactError) as info:
        artifact.load(path)
    assert info.value.key == field


def test_duplicate_key_in_controller_json_is_refused(emitted, tmp_path):
    """Issue item 3: an appended "alpha_max": 1.6 would relax the limit; it is refused."""
    path = copy(emitted, tmp_path)
    text = (path / "controller.json").read_text()
    assert text.count('"alpha_max": ') == 1
    text = text.replace('"alpha_max": ', '"alpha_max": 1.6, "alpha_max": ')
    (path / "controller.json").write_text(text)
    with pytest.raises(ArtifactError, match="duplicate key 'alpha_max'") as info:
        artifact.load(path)
    assert info.value.key == "controller.json"


def test_nan_in_json_is_rejected(emitted, tmp_path):
    path = copy(emitted, tmp_path)
    text = (path / "controller.json").read_text().replace('"tau_p": 0.02', '"tau_p": NaN')
    (path / "controller.json").write_text(text)
    with pytest.raises(ArtifactError, match="non-finite"):
        artifact.load(path)


def rewrite_npz(path, **changes):
    with np.load(path / "controller.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(changes)
    np.savez(path / "controller.npz", **arrays)


def test_unstable_gain_and_tampered_answers_are_rejected(emitted, tmp_path):
    path = copy(emitted, tmp_path)
    rewrite_npz(path, K=-emitted[1].law.K)
    with pytest.raises(ArtifactError, match="unstable"):
        artifact.load(path)
    path2 = tmp_path / "b"
    shutil.copytree(emitted[0], path2)
    rewrite_npz(path2, known_u=emitted[1].law.K[0, :20] * 0.0 + 1.0)
    with pytest.raises(ArtifactError):
        artifact.load(path2)


def json_fields(node, prefix=()):
    """Every leaf path of controller.json (``meta.metrics`` as one: it is free-form)."""
    for key, value in node.items():
        path = prefix + (key,)
        if isinstance(value, dict) and path != ("meta", "metrics"):
            yield from json_fields(value, path)
        else:
            yield path


def test_a_thousand_mutated_artifacts_are_all_rejected(emitted, tmp_path):
    """Random corruptions of the arrays (scaled, NaN, reshaped) and of the JSON (any field,
    meta included, dropped or retyped; bytes truncated): every one refused with an
    ArtifactError."""
    rng = np.random.default_rng(0)
    with np.load(emitted[0] / "controller.npz") as data:
        arrays = {k: data[k] for k in data.files}
    text = (emitted[0] / "controller.json").read_text()
    doc = json.loads(text)
    path = tmp_path / "m"
    fields = list(json_fields(doc))
    assert {("meta", "evaluation", "substeps"), ("meta", "plant_digest")} <= set(fields)
    rejected = 0
    for i in range(1000):
        shutil.rmtree(path, ignore_errors=True)
        shutil.copytree(emitted[0], path)
        mode = i % 4
        if mode == 0:  # perturb one matrix
            key = rng.choice(["A_d", "B_d", "C", "K", "L"])
            arr = arrays[key].copy()
            arr.flat[rng.integers(arr.size)] += rng.choice([-1, 1]) * rng.uniform(0.01, 10)
            rewrite_npz(path, **{key: arr})
        elif mode == 1:  # NaN / inf, or a wrong shape
            key = rng.choice(["A_d", "K", "L", "y_scale", "known_y"])
            arr = arrays[key].astype(float).copy()
            if rng.random() < 0.5:
                arr.flat[rng.integers(arr.size)] = rng.choice([np.nan, np.inf])
            else:
                arr = arr.reshape(-1)[:-1]
            rewrite_npz(path, **{key: arr})
        elif mode == 2:  # drop or retype any JSON field, meta included
            mutated = json.loads(text)
            field = fields[rng.integers(len(fields))]
            node = mutated
            for part in field[:-1]:
                node = node[part]
            value = node[field[-1]]
            if rng.random() < 0.3:
                del node[field[-1]]
            elif isinstance(value, str):
                node[field[-1]] = [None, 5, [value], ""][rng.integers(4)]
            else:  # a number, list or object: retyped or pushed out of every range
                bad = ["x", None, [1, 2], True, -1e300, 10**400]
                node[field[-1]] = bad[rng.integers(len(bad))]
            (path / "controller.json").write_text(json.dumps(mutated))
        else:  # truncate a file
            name = rng.choice(["controller.json", "controller.npz"])
            blob = (path / name).read_bytes()
            (path / name).write_bytes(blob[: rng.integers(len(blob) - 1)])
        try:
            artifact.load(path)
        except ArtifactError:
            rejected += 1
    assert doc["schema_version"] == 1
    assert rejected == 1000


def test_deploy_lockstep_json_summary(emitted, capsys):
    out = emitted[0]
    assert (
        deploy_main([str(out), "--lockstep", "--duration", "1", "--json", "--substeps", "5"]) == 0
    )
    summary = json.loads(capsys.readouterr().out)
    for key in (
        "balanced",
        "alpha_p2p_deg",
        "beta_rms_deg",
        "ticks",
        "late_ticks",
        "safe_state_entered",
    ):
        assert key in summary
    assert summary["ticks"] == 200 and summary["late_ticks"] == 0


def test_deploy_refuses_a_missing_or_bad_artifact(tmp_path, capsys):
    assert deploy_main([str(tmp_path / "nothing"), "--lockstep"]) == 2
    assert "not an artifact" in capsys.readouterr().err


@pytest.mark.slow
def test_mpc_artifact_round_trip_and_deploy(tmp_path, capsys):
    """An MPC artifact (MPC on the aware LQG's estimate, LQG fallback): emitted after the
    two-engine replay, loaded, deployed in lockstep; a tampered terminal weight is refused."""
    from synthesis.candidates import mpc_params, outer_design, pressure_loop
    from synthesis.study import Candidate

    cand = Candidate(name="mpc", design="mpc", jitter_amp=4000.0)
    law = outer_design(cand).law
    out = tmp_path / "mpc"
    _, replay = emit(
        out, name="mpc", law=law, pressure=pressure_loop(cand, PLANT), plant=PLANT, step=STEP,
        compute_delay_ticks=1, seed=0, options=RunOptions(duration=1.0), metrics={},
        mpc=mpc_params(cand, PLANT, law),
    )  # fmt: skip
    controller = artifact.load(out)
    assert controller.kind == "mpc" and controller.mpc.horizon == 25
    print(f"MPC replay max |dbeta| = {replay.max_abs_dbeta:.2e} rad")
    capsys.readouterr()
    assert (
        deploy_main([str(out), "--lockstep", "--duration", "1", "--json", "--substeps", "5"]) == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["mpc_solves"] == 50 and summary["balanced"]
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    with np.load(bad / "controller.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["mpc_P"] = arrays["mpc_P"] * 1.1
    np.savez(bad / "controller.npz", **arrays)
    with pytest.raises(ArtifactError, match="mpc"):
        artifact.load(bad)
