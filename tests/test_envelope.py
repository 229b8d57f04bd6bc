"""Disturbance envelope (issue 13, item 3): the study in quick form, a level no candidate
survives, bad envelope studies, the reachability bound against closed forms, and the
scenario (kick, arm push, supply drop) seen alike by the jax loop and the runtime."""

import json
import math
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import runtime.loop
from runtime.control.mpc import DaqpMpc, DaqpSettings
from runtime.loop import RunOptions, SimPlant, noise_rows
from runtime.physics.params import load_params
from runtime.physics.plant import StepConfig, initial_state
from synthesis import mpc as synthesis_mpc
from synthesis.candidates import U_MAX, du_max, mpc_params, outer_design, pressure_loop
from synthesis.cli import main
from synthesis.closed_loop import LoopConfig, lqg_outer, simulate_closed_loop
from synthesis.emit import EQUIVALENCE_TOL, emit
from synthesis.envelope import kick_timing, load_envelope, reach_fields
from synthesis.linearize import STATE_SCALE
from synthesis.reachability import BETA_RATE_STATE, KickTiming, impulse_bound
from synthesis.study import Candidate, read_toml

STUDIES = Path(__file__).resolve().parents[1] / "studies"
ENVELOPE = STUDIES / "envelope.toml"
PLANT = load_params(STUDIES / "calibrated_plant.toml")


def _study(tmp_path, *edits) -> Path:
    """A copy of the envelope study (and its plant file) with text edits (old, new)."""
    text = ENVELOPE.read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    shutil.copy(STUDIES / "calibrated_plant.toml", tmp_path)
    path = tmp_path / "envelope.toml"
    path.write_text(text)
    return path


def _candidate_block(name: str) -> str:
    """The ``[[candidate]]`` block of ``name`` in the envelope study, as written there."""
    blocks = [
        "[[candidate]]" + b.split("\n\n")[0] for b in ENVELOPE.read_text().split("[[candidate]]")
    ]
    (block,) = [b for b in blocks[1:] if f'name = "{name}"' in b]
    return block


def _quick(tmp_path, capsys, study: Path) -> dict:
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "--quick", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {**json.loads((out / "summary.json").read_text()), "out": str(out)} == summary
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and (out / "envelope.png").stat().st_size > 0
    return summary


def _largest_passing_prefix(levels, balanced, runs, required):
    """The envelope by hand: walk up the levels while the share of runs up is enough."""
    best = None
    for level, up in zip(levels, balanced, strict=True):
        if up < required * runs:
            return best
        best = level
    return best


@pytest.mark.slow
def test_envelope_study_quick(tmp_path, capsys):
    """The quick envelope (2 held-out runs, 60 / 180 / 300 deg/s kicks) ranks the LQG, the
    linear MPC and the NMPC (issue 14's test list) on the same runs: every candidate
    recovers from 60, all fail at 300; envelopes, the all-fail level, the verdict and each
    MPC's comparison with the LQG follow from the counts. ``nmpc-fast`` stands for both
    NMPCs (a second one adds a build and a compilation and tests nothing new); the
    flow-slew MPC is left out (its compilation doubled the test's time; its closed loop is
    tested in the lockstep replay below)."""
    cut = [(_candidate_block(name), "") for name in ("nmpc-aware", "mpc-flow")]
    summary = _quick(tmp_path, capsys, _study(tmp_path, *cut))
    assert summary["levels_deg_s"] == [60.0, 180.0, 300.0]
    assert summary["held_out_runs"] == 2
    rows = {r["name"]: r for r in summary["candidates"]}
    assert set(rows) == {"aware-lqg", "mpc-aware", "nmpc-fast"}  # --quick: no sweep points
    assert rows["nmpc-fast"]["design"] == "nmpc"
    for r in rows.values():
        assert r["envelope_deg_s"] == _largest_passing_prefix(
            summary["levels_deg_s"], r["balanced_runs"], 2, 0.95
        )
        assert r["rates"] == [b / 2 for b in r["balanced_runs"]]
        assert [2 - sum(f) for f in r["fell_by_plant"]] == r["balanced_runs"]  # nominal only
        assert r["balanced_runs"][0] == 2 and r["balanced_runs"][-1] == 0
    first_all_fail = next(
        lv
        for i, lv in enumerate(summary["levels_deg_s"])
        if all(r["balanced_runs"][i] < 2 for r in rows.values())
    )
    assert summary["all_fail_level_deg_s"] == first_all_fail
    assert f"at {first_all_fail:g} deg/s every candidate fails" in summary["verdict"]
    best = summary["candidates"][0]
    assert summary["best"] == best["name"]
    assert f"up to {best['envelope_deg_s']:g} deg/s" in summary["verdict"]
    assert summary["target_deg_s"] == 180.0
    assert summary["target_met"] == any(r["envelope_deg_s"] >= 180.0 for r in rows.values())
    reach = summary["reachability"]
    assert 0 < reach["bound_deg_s"] < reach["bound_without_arm_travel_deg_s"] < math.inf
    lqg = rows["aware-lqg"]
    assert [c["mpc"] for c in summary["comparison"]] == ["mpc-aware", "nmpc-fast"]  # file order
    for comparison in summary["comparison"]:
        mpc = rows[comparison["mpc"]]
        expected = [
            lv
            for lv, a, b in zip(summary["levels_deg_s"], mpc["rates"], lqg["rates"], strict=True)
            if a != b
        ]
        assert [d["level_deg_s"] for d in comparison["levels"]] == expected


@pytest.mark.slow
def test_a_level_no_candidate_survives_still_reports(tmp_path, capsys):
    """400 and 500 deg/s kicks: every candidate falls at both, the study still reports
    (exit 0), with no envelope, no best candidate and the reasons (the LQG and the linear
    MPC: the NMPC's host-side ticks and a second MPC add time and nothing here)."""
    levels = "[60.0, 90.0, 120.0, 150.0, 180.0, 210.0, 240.0, 300.0]"
    cut = [(_candidate_block(name), "") for name in ("nmpc-aware", "nmpc-fast", "mpc-flow")]
    study = _study(tmp_path, (levels, "[400.0, 500.0]"), *cut)
    summary = _quick(tmp_path, capsys, study)
    assert {r["name"] for r in summary["candidates"]} == {"aware-lqg", "mpc-aware"}
    assert summary["levels_deg_s"] == [400.0, 500.0]
    assert all(r["balanced_runs"] == [0, 0] for r in summary["candidates"])
    assert all(r["envelope_deg_s"] is None for r in summary["candidates"])
    assert all(
        "0% of the held-out runs" in r["envelope_deg_s_reason"] for r in summary["candidates"]
    )
    assert summary["best"] is None and summary["best_reason"]
    assert summary["all_fail_level_deg_s"] == 400.0
    assert summary["target_met"] is False and summary["target_met_by"] == []
    assert "no candidate keeps 95% of its runs up at 400 deg/s" in summary["verdict"]


SUPPLY = 'supply_drop = { at = { value = 1.0, unit = "s" }, to = '


@pytest.mark.parametrize(
    ("edits", "key"),
    [
        ([('disturbance = "kick"', 'disturbance = "shove"')], "envelope.disturbance"),
        ([("required = 0.95", "required = 1.5")], "envelope.required"),
        ([("required = 0.95", "required = 0.0")], "envelope.required"),
        ([("required = 0.95", "required = 0.95\nspeed = 1")], "envelope.speed"),
        ([('baseline = "aware-lqg"', 'baseline = "ghost"')], "envelope.baseline"),
        ([("[60.0, 90.0,", "[90.0, 60.0,")], "envelope.levels"),
        ([(', unit = "deg/s" }\nrequired', ' }\nrequired')], "envelope.levels"),
        ([("[envelope]", "[envelopes]")], "envelope"),
        ([('kind = "envelope"', 'kind = "compare"')], "envelope"),
        ([("[envelope]", '[selection]\nminimize = "recovery_s"\n\n[envelope]')], "selection"),
        ([("[envelope]", "[tuning]\nenabled = true\n\n[envelope]")], "tuning.enabled"),
        ([("beta0 =", 'kick = { value = 30.0, unit = "deg/s" }\nbeta0 =')], "scenarios.kick"),
        ([("beta0 =", "push = 30.0\nbeta0 =")], "scenarios.push"),
        ([("beta0 =", SUPPLY + '{ value = 5.0, unit = "bar_g" } }\nbeta0 =')],
         "scenarios.supply_drop.to"),
        ([("beta0 =", SUPPLY + '{ value = -0.5, unit = "bar_g" } }\nbeta0 =')],
         "scenarios.supply_drop.to"),
        ([("beta0 =", SUPPLY + "{ value = 1.5 } }\nbeta0 =")], "scenarios.supply_drop.to"),
        ([("beta0 =", 'supply_drop = { at = { value = 1.0, unit = "s" } }\nbeta0 =')],
         "scenarios.supply_drop"),
        ([('design = "lqg-aware"', 'design = "lqg-aware"\nhorizon = 10')], "candidate[0].horizon"),
        ([('design = "mpc"', 'design = "mpc"\nhorizon = 0')], "candidate[1].horizon"),
        ([('design = "mpc"', 'design = "mpc"\nslew = "fast"')], "candidate[1].slew"),
        ([('design = "lqg-aware"', 'design = "lqg-aware"\nslew = "flow"')], "candidate[0].slew"),
        ([('design = "mpc"', 'design = "mpc"\nalpha_bound = { value = 80.0, unit = "deg" }')],
         "candidate[1].alpha_bound"),
        ([("horizon = [10, 25, 50]", "horizon = [10.5]")], "sweep[0].horizon"),
        ([("q_scale = [0.3, 3.0, 10.0]", "alpha_bound_deg = [30.0]")], "sweep[1].alpha_bound_deg"),
    ],
)  # fmt: skip
def test_bad_envelope_study_exits_2_naming_the_key(tmp_path, capsys, edits, key):
    out = tmp_path / "out"
    assert main(["run", str(_study(tmp_path, *edits)), "--out", str(out)]) == 2
    assert key in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibrated_plant.toml", "envelope.toml"]


@pytest.mark.parametrize("path", sorted(STUDIES.glob("envelope*.toml")), ids=lambda p: p.stem)
def test_every_envelope_study_validates(path):
    study, spec = load_envelope(read_toml(path), base_dir=path.parent, quick=False)
    assert study.candidates and spec.levels and spec.baseline in {c.name for c in study.candidates}


@pytest.mark.parametrize("flags", [["--cluster", "local:1"], ["--resume"]])
def test_cluster_flags_on_an_envelope_study_are_refused(tmp_path, capsys, flags):
    out = tmp_path / "out"
    assert main(["run", str(ENVELOPE), "--out", str(out), *flags]) == 2
    assert flags[0] in capsys.readouterr().err and not out.exists()


def test_candidate_defaults_are_the_main_study_mpc():
    """A candidate's MPC defaults are those studies/paper.toml's mpc-aware always had."""
    c = Candidate(name="m", design="mpc")
    params = mpc_params(c, PLANT, outer_design(c).law)
    assert params.horizon == synthesis_mpc.DEFAULT_HORIZON == 25
    assert params.x1_max == pytest.approx(math.radians(50.0) / STATE_SCALE[0], rel=1e-15)
    assert params.slew == "constant" and params.du_max == du_max(PLANT, 0.02)


def test_study_slew_key(tmp_path):
    """``slew = "flow"`` on an MPC candidate gives the flow slew; the default is constant."""
    path = _study(tmp_path, ('design = "mpc"', 'design = "mpc"\nslew = "flow"'))
    study, _ = load_envelope(read_toml(path), base_dir=tmp_path, quick=False)
    slews = {c.name: c.mpc_slew for c in study.candidates}
    assert slews["mpc-aware"] == "flow" and slews["aware-lqg"] == "constant"


# ----------------------------------------------------------------- reachability bound


def _one_mode(mu: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """A 4-state model in which only the pendulum rate moves: x3+ = mu x3 + b u."""
    a = np.diag([0.5, 0.5, 0.5, mu])
    return a, np.array([[0.0], [0.0], [0.0], [b]])


@pytest.mark.parametrize(("mu", "b", "u_max"), [(1.1, 0.02, 3.0), (1.5, -0.3, 1.0)])
def test_impulse_bound_without_slew_is_the_null_controllable_limit(mu, b, u_max):
    """No slew, no arm motion: a kick is recoverable iff |z| <= |b| u_max / (mu - 1)."""
    a, bb = _one_mode(mu, b)
    bound = impulse_bound(
        a, bb, state=BETA_RATE_STATE, u_max=u_max, du_max=math.inf, alpha_max=0.1, steps=30
    )
    assert bound == pytest.approx(STATE_SCALE[3] * abs(b) * u_max / (mu - 1.0), rel=1e-7)


def test_impulse_bound_with_slew_is_the_ramped_sum():
    """A slew limit du from u = 0: the best input ramps, u_k = min(u_max, (k + 1) du), and
    what is left after N steps must lie in the null-controllable set:
    z0 <= |b| sum_k mu^(-k-1) min(u_max, (k + 1) du) + mu^-N |b| u_max / (mu - 1)."""
    mu, b, u_max, du, steps = 1.1, 0.02, 3.0, 0.4, 40
    a, bb = _one_mode(mu, b)
    ramp = sum(mu ** (-k - 1.0) * min(u_max, (k + 1) * du) for k in range(steps))
    z0 = abs(b) * (ramp + mu**-steps * u_max / (mu - 1.0))
    bound = impulse_bound(
        a, bb, state=BETA_RATE_STATE, u_max=u_max, du_max=du, alpha_max=0.1, steps=steps
    )
    assert bound == pytest.approx(STATE_SCALE[3] * z0, rel=1e-7)


def test_impulse_bound_on_the_design_model():
    """On the pressure-aware design model (one unstable real mode): without an arm-travel
    bound the LP equals the one-mode ramped sum on the left eigenvector; the arm's travel
    lowers it, the more the tighter (measured 126 / 203 / 221 deg/s at 30 / 50 / 55 deg)."""
    law = outer_design(Candidate(name="a", design="lqg-aware")).law
    a, b = np.asarray(law.A_d), np.asarray(law.B_d)
    du, steps = du_max(PLANT, law.dt), 200
    mu, left = np.linalg.eig(a.T)
    (i,) = np.flatnonzero(np.abs(mu) > 1.0)
    w, m = left[:, i].real, mu[i].real
    ramp = sum(m ** (-k - 1.0) * min(U_MAX, (k + 1) * du) for k in range(steps))
    reach = abs(w @ b[:, 0]) * (ramp + m**-steps * U_MAX / (m - 1.0))
    free = reach / abs(w[BETA_RATE_STATE] / STATE_SCALE[3])

    def bound(alpha_max):
        return impulse_bound(
            a, b, state=BETA_RATE_STATE, u_max=U_MAX, du_max=du, alpha_max=alpha_max, steps=steps
        )

    assert bound(1e3) == pytest.approx(free, rel=1e-6)
    tight, loose = bound(math.radians(30.0)), bound(math.radians(55.0))
    assert tight < loose < free


def _timing(**changes) -> KickTiming:
    """The envelope study's loop against the pressure-aware model (kick right after t_j)."""
    values = dict(
        dt=0.02, phase=0.0, capture_latency=0.005, compute_delay=0.005, transport_delay=0.001,
        model_delay=0.016,
    )  # fmt: skip
    return KickTiming(**{**values, **changes})


def test_kick_timing_of_the_envelope_study():
    """The study's kicks land right after an outer sample (2, 4.7, 8 s are multiples of
    20 ms): the input of that tick cannot see them, the next one can (5 ms capture < 20 ms),
    and they enter the 16 ms-delay model 16 - 5 - 1 = 10 ms after the sample. A kick 15 ms
    into the period is seen one tick later; a model delay longer than a tick beyond the
    plant's is refused (the kick would enter after the first input that sees it)."""
    study, spec = load_envelope(read_toml(ENVELOPE), base_dir=STUDIES, quick=False)
    baseline = next(c for c in study.candidates if c.name == spec.baseline)
    assert kick_timing(study, baseline) == _timing()
    assert (_timing().held, _timing().entry) == (1, pytest.approx(0.010, abs=1e-15))
    late = _timing(phase=0.015)
    assert (late.held, late.entry) == (2, pytest.approx(0.025, abs=1e-15))
    assert _timing(phase=0.010).held == 1
    with pytest.raises(ValueError, match="too long"):
        _timing(model_delay=0.040)
    with pytest.raises(ValueError, match="phase"):
        _timing(phase=0.02)


def test_the_input_of_the_kicks_tick_does_not_see_it():
    """The jax closed loop (LQG, no noise) with and without a kick right after an outer
    sample: the applied input is the same until the next outer tick's input takes effect
    (held = 1 tick of 4, plus the 1-tick compute delay), and differs from then on."""
    study, spec = load_envelope(read_toml(ENVELOPE), base_dir=STUDIES, quick=False)
    cand = next(c for c in study.candidates if c.name == spec.baseline)
    timing = kick_timing(study, cand)
    config = LoopConfig(step=StepConfig(substeps=2, history=14), n_outer=6)
    pressure = pressure_loop(cand, PLANT)
    s0 = initial_state(PLANT, config.step, xp=jnp, beta=0.0)
    kick_tick = 8  # right after the third outer sample
    kicks = jnp.zeros(config.n_ticks).at[kick_tick].set(math.radians(180.0))
    noise = jnp.zeros((config.n_ticks, 5))
    outer = lqg_outer(outer_design(cand).law)

    def applied(k):
        return simulate_closed_loop(PLANT, pressure, outer, s0, noise, k, config).u

    u = np.asarray(jax.jit(jax.vmap(applied))(jnp.stack([kicks, 0.0 * kicks])))
    first = kick_tick + timing.held * config.outer_every + config.compute_delay_ticks
    assert np.array_equal(u[0, :first], u[1, :first])
    assert np.all(u[0, first:] != u[1, first:])


def test_causal_bound_is_the_same_tick_bound_less_the_unstable_growth():
    """Without the arm-travel bound only the unstable mode limits the kick, so holding the
    first input and entering the kick 10 ms into the period scales the bound by exactly
    exp(-lambda (held dt - entry)), lambda the unstable pole; with the arm bound the causal
    bound is lower too. On the study: 210 deg/s causal, 221 same-tick (measured)."""
    study, spec = load_envelope(read_toml(ENVELOPE), base_dir=STUDIES, quick=False)
    reach = reach_fields(study, spec)
    result = outer_design(Candidate(name="a", design="lqg-aware"))
    lam = max(np.linalg.eigvals(np.asarray(result.plant.A)).real)
    timing = _timing()
    growth = math.exp(-lam * (timing.held * timing.dt - timing.entry))
    assert reach["bound_without_arm_travel_deg_s"] == pytest.approx(
        reach["bound_same_tick_without_arm_travel_deg_s"] * growth, rel=1e-6
    )
    assert reach["bound_deg_s"] < reach["bound_same_tick_deg_s"]
    assert reach["kick_timing"]["held_inputs"] == 1
    assert reach["kick_timing"]["entry_ms"] == pytest.approx(10.0, abs=1e-9)


# ----------------------------------------------------- the scenario in both engines


def test_sim_plant_sees_the_supply_drop_and_the_push():
    """The runtime's simulated plant: its source sensor reads the scenario's supply from the
    drop on, and a push changes the arm rate at the start of its tick."""
    step = StepConfig(substeps=2, history=14)
    n = 10
    supply = np.full(n, PLANT.supply.p_src)
    supply[5:] = PLANT.gas.p0 + 1.5e5
    pushes = np.zeros(n)
    pushes[3] = 1.0
    sim = SimPlant(PLANT, step, np.zeros((n, 5)), beta0=0.0, pushes=pushes, supply=supply)
    quiet = SimPlant(PLANT, step, np.zeros((n, 5)), beta0=0.0, supply=supply)
    readings, rate = [], runtime.loop.ALPHA_RATE
    for k in range(n):
        readings.append(sim.sample(k).p_src)
        sim.apply(k, np.zeros(4), None)
        quiet.apply(k, np.zeros(4), None)
        pushed = abs(sim.state.x[rate] - quiet.state.x[rate])
        if k < 3:
            assert pushed == 0.0
        elif k == 3:  # the push (1 rad/s) less one tick of friction
            assert pushed > 0.5
    assert readings == [PLANT.supply.p_src] * 5 + [PLANT.gas.p0 + 1.5e5] * 5


@pytest.mark.slow
def test_runtime_mpc_matches_jax_on_a_scenario_where_bounds_bind(tmp_path, monkeypatch):
    """The emitted MPC (soft |alpha| <= 30 deg, the flow slew: per-tick rate bounds from
    the valve flow at the measured bladder pressures) in the runtime's lockstep loop
    reproduces the jax evaluation within EQUIVALENCE_TOL on a scenario with a 1.5 bar_g
    supply from 0.3 s, a 120 deg/s kick at 0.5 s and a 90 deg/s arm push at 1 s (measured
    max |dbeta| 1.2e-9 rad): the alpha bound is active in 23 of 100 plans and the flow
    slew's fall bound in 3, at 0.63-0.69 per tick where the constant would allow 0.80
    (measured), and the runtime falls back to the LQG on none. (The constant slew's
    replay: tests/test_daqp.py.)"""
    records = []

    class Recording(DaqpMpc):
        def solve(self, x0, u_prev, *, slew):
            out = super().solve(x0, u_prev, slew=slew)
            p, plan = self.params, self.plan()
            before = np.concatenate([[np.clip(u_prev, p.u_min, p.u_max)], plan.u[:-1]])
            du = plan.u - before
            up, down = np.abs(du - slew[0]) < 1e-6, np.abs(du + slew[1]) < 1e-6
            alpha = np.any(np.abs(plan.x1) > p.x1_max - 1e-6)
            records.append((bool(up.any()), bool(down.any()), bool(alpha), *slew))
            return out

    untimed = DaqpSettings(time_limit=10.0)  # a loaded machine must not decide the test
    monkeypatch.setattr(
        runtime.loop, "MpcSolver", lambda m, settings: Recording(m, settings=untimed)
    )
    cand = Candidate(
        name="mpc30", design="mpc", mpc_alpha_bound=math.radians(30.0), mpc_slew="flow"
    )
    law = outer_design(cand).law
    options = RunOptions(duration=2.0, beta0=0.0)
    n = 400
    kicks, pushes = np.zeros(n), np.zeros(n)
    kicks[100], pushes[200] = math.radians(120.0), math.radians(90.0)
    supply = np.where(np.arange(n) >= 60, PLANT.gas.p0 + 1.5e5, PLANT.supply.p_src)
    controller, replay = emit(
        tmp_path / "controller", name=cand.name, law=law, pressure=pressure_loop(cand, PLANT),
        plant=PLANT, step=StepConfig(substeps=5, history=14), compute_delay_ticks=1, seed=0,
        options=options, metrics={}, mpc=mpc_params(cand, PLANT, law),
        scenario={"kicks": kicks, "pushes": pushes, "supply": supply},
    )  # fmt: skip
    plans = np.array(records)
    assert plans.shape[0] == replay.summary["mpc_solves"] == 100
    assert replay.summary["mpc_fallbacks"] == 0 and replay.summary["balanced"]
    binding = np.concatenate([plans[plans[:, 0] > 0, 3], plans[plans[:, 1] > 0, 4]])
    assert np.sum(binding < controller.mpc.du_max - 0.05) >= 1  # tighter than the constant
    assert plans[:, 2].sum() >= 10
    assert replay.max_abs_dbeta <= EQUIVALENCE_TOL  # emit gates it too
    quiet = noise_rows(0, n)  # the drop matters: without it the runtime's pendulum differs
    cols, _ = runtime.loop.run_simulated(
        controller, PLANT, StepConfig(substeps=5, history=14), quiet,
        options=options, kicks=kicks, pushes=pushes,
    )  # fmt: skip
    assert np.max(np.abs(cols["beta_true"] - replay.beta_numpy)) > 1e-3
