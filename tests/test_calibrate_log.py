"""``synthesize calibrate --log``: the closed-loop balancing log as a calibration source
(issue 12, deliverable 2), its refusals, and the whole ``--simulate`` loop (deliverable 4).

The log is the default artifact balancing the hidden plant tests/data/hidden_plant.toml
in the runtime loop, written as ``deploy --log`` writes it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from loopcheck import check_loop

from runtime.physics.params import load_params
from runtime.telemetry import TelemetryWriter, read_log
from synthesis import identify as ident
from synthesis.calibrate.balancing import read_balancing_log
from synthesis.calibrate.experiments import simulate_balancing
from synthesis.cli import main

DATA = Path(__file__).parent / "data"
HIDDEN = DATA / "hidden_plant.toml"
ARTIFACT = DATA / "lqg-aware-artifact"


@pytest.fixture(scope="module")
def balancing(tmp_path_factory):
    """A 2.1 s balancing log of the stored artifact on the hidden plant (MCAP)."""
    path = tmp_path_factory.mktemp("log") / "balancing.mcap"
    summary = simulate_balancing(load_params(HIDDEN), ARTIFACT, path, seconds=2.1, seed=0)
    assert summary["end_reason"] == "completed" and summary["balanced"]
    return path


def _refused(argv, out: Path, capsys, *expected: str) -> None:
    code = main([*argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    for text in expected:
        assert text in err, err
    assert not out.exists()


def _csv(balancing, tmp_path, edit, name="bad_log.csv") -> Path:
    log = read_balancing_log(balancing, ARTIFACT, load_params(None))
    path = tmp_path / name
    ident.write_csv(path, edit(log.columns()))
    return path


def _rewrite(balancing, tmp_path, edit, metadata=None) -> Path:
    """The MCAP log rewritten tick by tick with ``edit(k, record) -> record``."""
    log = read_log(balancing)
    path = tmp_path / "edited.mcap"
    fields = {k: v for k, v in log.fields.items()}
    writer = TelemetryWriter(path, tick_fields=fields, metadata=metadata or log.metadata)
    n = log.ticks["t"].size
    for k in range(n):
        record = {f: log.ticks[f][k] for f in fields}
        record = {f: (v.tolist() if isinstance(v, np.ndarray) else v) for f, v in record.items()}
        writer.log_tick(**edit(k, record))
    writer.close()
    return path


def test_log_replays_the_artifact_and_carries_its_digest(balancing):
    from runtime.control.nmpc import sha256_file

    log = read_balancing_log(balancing, ARTIFACT, load_params(None))
    assert read_log(balancing).metadata["artifact_sha256"] == sha256_file(
        ARTIFACT / "controller.json"
    )
    assert len(log.ctrl) == log.t.size == 420
    assert log.ctrl[4].pressure.tick == 4.0  # the state before tick 4, as replayed


def test_bad_logs_are_refused_naming_file_and_field(balancing, tmp_path, capsys):
    out = tmp_path / "never"
    log = ["calibrate", "--log"]
    _refused([*log, str(balancing)], out, capsys, "--artifact", "needs the controller")
    _refused([*log, str(balancing), "--artifact", str(tmp_path)], out, capsys, "artifact missing")
    _refused(["calibrate", "--artifact", str(ARTIFACT), "--valve", "x.csv"], out, capsys, "--log")

    def gap(c):
        keep = np.ones(c["t"].size, bool)
        keep[300:305] = False
        return {k: v[keep] for k, v in c.items()}

    def stuck(c):
        c["alpha"][200:215] = c["alpha"][200]
        return c

    def degrees(c):
        return c | {"alpha": np.degrees(c["alpha"]) * 20.0}

    def short(c):
        return {k: v[:300] for k, v in c.items()}

    def other_duties(c):
        c["dc_1"][250:] = np.clip(c["dc_1"][250:] + 0.01, 0.0, 1.0)
        return c

    cases = (
        (gap, "bad_log.csv:t", "gap"),
        (stuck, "bad_log.csv:alpha", "stuck"),
        (degrees, "bad_log.csv:alpha", "units"),
        (short, "bad_log.csv:t", "too short"),
        (other_duties, "bad_log.csv:dc_1", "not recorded with this controller"),
    )
    for edit, *expected in cases:
        path = _csv(balancing, tmp_path, edit)
        _refused([*log, str(path), "--artifact", str(ARTIFACT)], out, capsys, *expected)

    def trip(k, r):
        return r | ({"mode": "tripped", "reason": "overpressure"} if k >= 350 else {})

    path = _rewrite(balancing, tmp_path, trip)
    _refused(
        [*log, str(path), "--artifact", str(ARTIFACT)], out, capsys,
        "edited.mcap:mode", "tripped", "overpressure",
    )  # fmt: skip

    def lost(k, r):
        return r | {"fresh": k != 320}

    path = _rewrite(balancing, tmp_path, lost)
    _refused([*log, str(path), "--artifact", str(ARTIFACT)], out, capsys, "edited.mcap:fresh")
    other = tmp_path / "other-artifact"
    shutil.copytree(ARTIFACT, other)
    doc = json.loads((other / "controller.json").read_text())
    doc["pressure_loop"]["jitter_amp"] = 4100.0
    (other / "controller.json").write_text(json.dumps(doc, indent=2))
    _refused(
        [*log, str(balancing), "--artifact", str(other)], out, capsys,
        "balancing.mcap:metadata.artifact_sha256",
    )  # fmt: skip


@pytest.mark.slow
@pytest.mark.loop
def test_simulate_closes_the_loop(tmp_path, capsys):
    """``--simulate --quick``: the default study's artifact is the robot's controller first
    (the main study runs twice); the same targets (``loopcheck.check_loop``)."""
    out = tmp_path / "loop"
    code = main(["calibrate", "--simulate", str(HIDDEN), "--quick", "--json", "--out", str(out)])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    assert summary["default_artifact_predicted_alpha_p2p_deg"] is not None
    check_loop(summary, out, HIDDEN)


def test_limit_cycle_figures_of_a_known_sine():
    """A 3.8 Hz, 2 deg p2p sine in alpha and a 0.1 bar amplitude sine in Delta p."""
    from synthesis.calibrate.closedloop import limit_cycle

    t = np.arange(2000) / 200.0
    alpha = np.radians(1.0) * np.sin(2 * np.pi * 3.8 * t)
    dp = 1e4 * np.sin(2 * np.pi * 3.8 * t + 1.0)
    lc = limit_cycle(t, alpha, dp)
    assert lc["alpha_p2p_deg"] == pytest.approx(2.0, rel=1e-3)
    assert lc["frequency_hz"] == pytest.approx(3.8, abs=0.1)  # the 0.1 Hz line spacing
    assert lc["dp_rms_bar"] == pytest.approx(0.1 / np.sqrt(2), rel=1e-2)


def test_marginal_information_matches_the_full_inverse():
    """The Schur complement over each window's nuisances equals the THETA block of the
    full (J^T J)^-1 (the oracle: one dense inverse), and s^2 is RSS / (n - p)."""
    from synthesis.calibrate import closedloop as cl

    rng = np.random.default_rng(1)
    w, m, p, q = 6, cl.WINDOW * 4, len(cl.THETA), cl.N_NUISANCE
    jac_t = rng.standard_normal((w * m, p))
    jac_n = rng.standard_normal((w, m, q))
    r = rng.standard_normal(w * m)
    full = np.zeros((w * m, p + w * q))
    full[:, :p] = jac_t
    for j in range(w):
        full[j * m : (j + 1) * m, p + j * q : p + (j + 1) * q] = jac_n[j]
    theta = np.ones(p)
    info = cl._information(r, jac_t, jac_n, np.full(p, 1e12), theta)
    s2 = float(r @ r) / (w * m - p - w * q)
    assert info["s2"] == pytest.approx(s2, rel=1e-12)
    oracle = s2 * np.linalg.inv(full.T @ full)[:p, :p]
    np.testing.assert_allclose(info["cov"], oracle, rtol=1e-6)


def test_sigma1_is_fitted_and_a_collinear_pair_is_not_pinned():
    """The sigma0 mechanism (README, coverage): the log sees the bristle stiffness sigma0
    nearly only together with the damping sigma1, so sigma1 is a fitted coordinate that
    reaches the plant, and the log-alone half-width is marginal over it: with the two
    Jacobian columns nearly collinear neither is pinned, with independent columns of the
    same size both are (the other coordinates pinned throughout)."""
    from synthesis.calibrate import closedloop as cl

    plant = load_params(HIDDEN)
    i0, i1 = cl.NAMES.index("friction.sigma0"), cl.NAMES.index("friction.sigma1")
    theta = np.array([cl._si_values(plant)[p.name] / p.scale for p in cl.THETA])
    theta[i1] *= 2.0
    moved = cl._with_theta(plant, theta)
    assert moved.friction.sigma1 == pytest.approx(2.0 * plant.friction.sigma1, rel=1e-12)
    assert moved.friction.sigma0 == pytest.approx(plant.friction.sigma0, rel=1e-12)
    assert moved.arm.delay == pytest.approx(plant.arm.delay, rel=1e-12)

    rng = np.random.default_rng(2)
    w, m, p, q = 6, cl.WINDOW * 4, len(cl.THETA), cl.N_NUISANCE
    jac_n = rng.standard_normal((w, m, q))
    r = rng.standard_normal(w * m)
    pair = {cl.NAMES[i0], cl.NAMES[i1]}
    for case in ("collinear", "independent", "sigma0 weak"):
        jac_t = rng.standard_normal((w * m, p))
        if case == "collinear":
            jac_t[:, i1] = jac_t[:, i0] + 0.01 * rng.standard_normal(w * m)
        if case == "sigma0 weak":  # sigma1 alone would be pinned: not without sigma0
            jac_t[:, i0] *= 1e-3
        info = cl._information(r, jac_t, jac_n, np.full(p, 1e12), np.ones(p))
        alone = info["log_alone_rel_halfwidth"]
        assert (alone[cl.NAMES[i1]] <= cl.UNPINNED) == (case != "collinear"), (case, alone)
        pinned = info["pinned"]
        assert all(pinned[n] != (case != "independent" and n in pair) for n in cl.NAMES), case
