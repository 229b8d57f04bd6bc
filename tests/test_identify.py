"""Identification of the valve (paper Sec. III-A, Fig. 4) and the arm (Sec. III-B, eq. (4)).

On experiments simulated on the reference plant (truth known): the valve fit recovers C
and b within 5 % and the dead band line within 0.01 duty; the linear arm fit (eq. (4) on
the frequency response) recovers k, omega0, delta within 3 % and T within 1 ms when joint
friction is negligible, while the reference LuGre friction biases delta (and T) upwards;
the friction-aware time-domain refinement (eq. (5) plus friction) meets that target with
the reference friction too (issue #6). Bad input exits 2 naming what is wrong.
"""

import argparse
import contextlib
import io
import json

import numpy as np
import pytest
from mcap.writer import Writer

import synthesis.cli
from runtime.cliutil import run_main
from runtime.errors import ConfigError
from runtime.outdir import MANIFEST
from runtime.physics.params import reference_params
from runtime.tables import read_parquet
from runtime.telemetry import TelemetryWriter
from synthesis import identify as ident
from synthesis.commands import identify as command

P = reference_params()


def cli(argv: list[str]) -> int:
    """``synthesize ARGV``: through synthesis.cli once it lists identify, else a parser
    built from this command module alone."""
    if "identify" in synthesis.cli.COMMAND_MODULES:
        return synthesis.cli.main(argv)
    parser = argparse.ArgumentParser(prog="synthesize")
    command.add_parser(parser.add_subparsers(dest="command", required=True))
    return run_main(parser, argv)


@pytest.fixture(scope="module")
def arm_frictionless():
    """The paper's experiment (0.1-4 Hz, 1 + 12 periods of 10 s) with sensor noise, on the
    reference plant with negligible joint friction."""
    excitation = ident.newman_multisine()
    plant = ident.negligible_friction(P)
    return ident.simulate_arm_experiment(plant, excitation, n_periods=13, noise=True, seed=1)


@pytest.fixture(scope="module")
def arm_reference_run(tmp_path_factory):
    """``identify arm --simulate`` on the reference plant (reference friction): JSON, dir."""
    out = tmp_path_factory.mktemp("arm") / "run"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = cli(["identify", "arm", "--simulate", "--seed", "3", "--out", str(out), "--json"])
    assert code == 0
    return json.loads(buffer.getvalue()), out


# ----------------------------------------------------------------------------- arm


def test_newman_multisine_covers_the_band_with_a_low_crest_factor():
    ms = ident.newman_multisine()
    np.testing.assert_allclose(ms.freqs, np.arange(1, 41) / 10.0)  # 0.1 ... 4 Hz
    n = ms.freqs.size
    np.testing.assert_allclose(ms.phases, np.pi * np.arange(1, n + 1) ** 2 / n)
    assert ms.signal.size == 2000 and np.max(np.abs(ms.signal)) == pytest.approx(0.3e5)
    zero_phase = np.cos(2 * np.pi * ms.freqs[:, None] * np.arange(2000)[None, :] / 200).sum(0)
    assert ident.crest_factor(zero_phase) == pytest.approx(np.sqrt(2 * n))  # all phases 0
    assert ms.crest_factor < 1.8
    assert ms.crest_factor == pytest.approx(ident.crest_factor(ms.signal))


def test_fit_recovers_eq4_exactly_from_an_exact_periodic_response():
    ms = ident.newman_multisine()
    truth = dict(k=1.86e-5, omega0=22.36, delta=0.40, T=0.006)
    spectrum = np.fft.rfft(ms.signal)
    freqs = np.fft.rfftfreq(ms.signal.size, 1 / 200)
    alpha_period = np.fft.irfft(spectrum * ident.second_order_delay(freqs, **truth), 2000)
    t = np.arange(3 * 2000) / 200
    data = ident.ArmData(t=t, dp=np.tile(ms.signal, 3), alpha=np.tile(alpha_period, 3))
    est = ident.estimate_frf(data, n_average=2, n_discard=1)
    fit = ident.fit_second_order_delay(est.freqs, est.G)
    assert est.freqs.size == 40
    for name, value in truth.items():
        assert getattr(fit, name) == pytest.approx(value, rel=1e-7)


def test_arm_without_friction_is_recovered_within_3_percent_and_1_ms(arm_frictionless):
    est = ident.estimate_frf(arm_frictionless)
    fit = ident.fit_second_order_delay(est.freqs, est.G)
    err = ident.arm_errors(fit, P)
    print("arm errors, negligible friction, noisy:", err)
    assert abs(err["k_rel"]) < 0.03
    assert abs(err["omega0_rel"]) < 0.03
    assert abs(err["delta_rel"]) < 0.03
    assert abs(err["T"]) < 1e-3
    assert est.alpha_peak < 0.8 * P.arm.alpha_stop  # the end stops are not excited


def test_reference_friction_biases_the_linear_fit_damping_and_delay_up(arm_reference_run):
    summary, out = arm_reference_run
    err = summary["errors_linear"]
    print("linear arm fit errors, reference friction, noisy:", err)
    assert summary["friction"] == "reference"
    # static gain and natural frequency survive the LuGre friction ...
    assert abs(err["k_rel"]) < 0.03
    assert abs(err["omega0_rel"]) < 0.03
    # ... the resonance is damped: delta overestimated by more than 10 %, T by > 1 ms
    assert err["delta_rel"] > 0.10
    assert err["T"] > 1e-3
    # unlike the paper's Fig. 6, the fit does not underestimate the low-frequency magnitude
    frf = read_parquet(out / "arm_frf.parquet")
    assert np.mean(frf["G_abs"][:5] / frf["linear_abs"][:5]) < 1.0


def _assert_within_target(err: dict) -> None:
    """Issue #6 target (paper Sec. III-B, eq. (4)): k, omega0, delta within 3 %, T 1 ms."""
    assert abs(err["k_rel"]) < 0.03
    assert abs(err["omega0_rel"]) < 0.03
    assert abs(err["delta_rel"]) < 0.03
    assert abs(err["T"]) < 1e-3


def test_friction_aware_fit_meets_the_target_with_reference_friction(arm_reference_run):
    """Issue #6 target on the reference plant with its LuGre friction (paper Sec. III-B):
    the time-domain refinement recovers k, omega0, delta within 3 % and T within 1 ms,
    where the linear fit it starts from misses delta by > 5 % (the friction it absorbs)."""
    summary, _ = arm_reference_run
    err, friction = summary["errors"], summary["friction_fit"]
    print("friction-aware arm fit errors, reference friction, noisy:", err, friction)
    assert summary["model"] == "friction" and friction["converged"]
    _assert_within_target(err)
    assert summary["errors_linear"]["delta_rel"] > 0.05
    assert abs(summary["errors_linear"]["delta_rel"]) > 3 * abs(err["delta_rel"])
    assert friction["Fc"] == pytest.approx(summary["truth"]["Fc"], rel=0.05)  # bar
    assert friction["rms"] < 0.1 * friction["rms_linear"]  # the friction explains the data


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_friction_aware_fit_meets_the_target_for_other_noise_seeds(seed):
    excitation = ident.newman_multisine()
    data = ident.simulate_arm_experiment(P, excitation, n_periods=13, noise=True, seed=seed)
    result = ident.identify_arm(data)
    print(f"seed {seed}: linear", ident.arm_errors(result.linear, P))
    print(f"seed {seed}: friction", ident.arm_errors(result.fit, P))
    _assert_within_target(ident.arm_errors(result.fit, P))
    assert ident.arm_errors(result.linear, P)["delta_rel"] > 0.05


def test_both_fits_meet_the_target_with_negligible_friction(arm_frictionless):
    result = ident.identify_arm(arm_frictionless, model="friction")
    for fit in (result.linear, result.friction):
        err = ident.arm_errors(fit, P)
        print(f"{type(fit).__name__} errors, negligible friction, noisy:", err)
        _assert_within_target(err)
    assert result.friction.Fc < 0.01 * P.friction.Fc  # none found (noise level)


def test_arm_cli_outputs_and_csv_round_trip(arm_reference_run, capsys):
    summary, out = arm_reference_run
    for key in ("k", "omega0", "delta", "T", "crest_factor"):
        assert np.isfinite(summary[key])
    assert summary["k"] == pytest.approx(1.86, rel=0.03)  # rad/bar
    # crest factor of the measured (noisy, averaged) input = that of the ideal Newman
    # multisine, max |x| / rms(x) computed here from its samples
    ideal = ident.newman_multisine().signal
    crest = np.max(np.abs(ideal)) / np.sqrt(np.mean(ideal**2))
    assert summary["crest_factor"] == pytest.approx(crest, rel=0.01)
    names = sorted(p.name for p in out.iterdir())
    assert names == [MANIFEST, "arm_bode.png", "arm_data.csv", "arm_fit.json", "arm_frf.parquet"]
    assert (out / "arm_bode.png").stat().st_size > 20_000
    assert json.loads((out / "arm_fit.json").read_text())["k"] == summary["k"]
    assert cli(["identify", "arm", str(out / "arm_data.csv"), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    for key in ("k", "omega0", "delta", "T", "crest_factor"):
        assert again[key] == pytest.approx(summary[key], rel=1e-9)
    assert again["friction_fit"]["Fc"] == pytest.approx(summary["friction_fit"]["Fc"], rel=1e-9)
    assert cli(["identify", "arm", str(out / "arm_data.csv"), "--model", "linear", "--json"]) == 0
    linear = json.loads(capsys.readouterr().out)
    assert linear["model"] == "linear" and "friction_fit" not in linear
    for key in ("k", "omega0", "delta", "T"):
        assert linear[key] == pytest.approx(summary["linear"][key], rel=1e-9)


def _write_tick_log(path, data, fields=("t", "p_a", "p_b", "alpha")):
    with TelemetryWriter(
        path, tick_fields={f: "number" for f in fields}, queue_size=data.t.size + 10
    ) as log:
        for t, dp, alpha in zip(data.t, data.dp, data.alpha, strict=True):
            row = {"t": t, "p_a": P.gas.p0 + 0.5 * dp, "p_b": P.gas.p0 - 0.5 * dp, "alpha": alpha}
            log.log_tick(**{f: float(row[f]) for f in fields})


def test_arm_from_a_telemetry_log_matches_the_direct_fit(arm_frictionless, tmp_path, capsys):
    path = tmp_path / "run.mcap"
    _write_tick_log(path, arm_frictionless)
    assert cli(["identify", "arm", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    result = ident.identify_arm(arm_frictionless)
    for values, fit in ((summary, result.fit), (summary["linear"], result.linear)):
        assert values["k"] == pytest.approx(fit.k * 1e5, rel=1e-6)
        assert values["omega0"] == pytest.approx(fit.omega0, rel=1e-6)
        assert values["T"] == pytest.approx(fit.T, rel=1e-6)


# ----------------------------------------------------------------------------- valve


def test_valve_is_recovered_within_5_percent_and_the_line_within_a_hundredth():
    data = ident.simulate_valve_experiment(P, noise=True, seed=0)
    fit = ident.identify_valve(data, gas=P.gas)
    err = ident.valve_errors(fit, P)
    print("valve errors, noisy:", err)
    assert abs(err["C_rel"]) < 0.05
    assert abs(err["b_rel"]) < 0.05
    assert err["line_max"] < 0.01
    assert fit.line_spread < 0.01  # every separating line is within one duty step


def test_valve_pwm_models_agree_and_noise_free_data_give_c_and_b_exactly():
    resolved = ident.simulate_valve_experiment(P, noise=False)
    averaged = ident.simulate_valve_experiment(P, pwm="averaged", noise=False)
    np.testing.assert_allclose(resolved.mdot, averaged.mdot, rtol=1e-12, atol=1e-18)
    fit = ident.identify_valve(resolved, gas=P.gas)
    assert fit.C == pytest.approx(P.valve.C, rel=1e-7)
    assert fit.b == pytest.approx(P.valve.b, rel=1e-7)
    assert fit.bilinear_rms < 1e-12  # eq. (3) is exact outside the dead band
    assert fit.decided.all()  # no noise: every sample enters the dead band fit
    assert ident.valve_errors(fit, P)["line_max"] < 0.005  # half a duty step


def test_valve_cli_writes_fit_data_and_plot(tmp_path, capsys):
    out = tmp_path / "valve"
    assert cli(["identify", "valve", "--simulate", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["C"] == pytest.approx(1.0, rel=0.05)  # l/(s bar)
    assert summary["C_si"] == pytest.approx(1e-8, rel=0.05)
    assert abs(summary["errors"]["line_max"]) < 0.01
    for key in ("b", "a0", "a1"):
        assert np.isfinite(summary[key])
    assert sorted(p.name for p in out.iterdir()) == [
        MANIFEST,
        "valve_data.csv",
        "valve_fit.json",
        "valve_model.png",
    ]
    assert (out / "valve_model.png").stat().st_size > 20_000
    assert cli(["identify", "valve", str(out / "valve_data.csv"), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    for key in ("C", "b", "a0", "a1"):
        assert again[key] == pytest.approx(summary[key], rel=1e-9)


# ----------------------------------------------------------------------------- bad input


def _csv(path, columns):
    ident.write_csv(path, {k: np.asarray(v, dtype=float) for k, v in columns.items()})
    return str(path)


def _valve_csv(tmp_path, keep):
    data = ident.simulate_valve_experiment(P, noise=False)
    cols = {k: v[keep(data)] for k, v in data.columns().items()}
    return _csv(tmp_path / "valve.csv", cols)


def _expect_exit_2(argv, capsys, needle, tmp_path):
    out = tmp_path / "out"
    try:
        code = cli([*argv, "--out", str(out)])
    except SystemExit as usage_error:  # argparse: a flag's value out of its type's range
        code = usage_error.code
    assert code == 2
    captured = capsys.readouterr()
    assert needle in captured.err
    assert captured.out == ""  # no fit reported
    assert not out.exists()


def test_valve_csv_missing_a_column_exits_2(tmp_path, capsys):
    path = _csv(tmp_path / "v.csv", {"dc": [1.0], "p_up": [3e5], "p_down": [1e5]})
    _expect_exit_2(["identify", "valve", path], capsys, "mdot", tmp_path)


def test_valve_without_dead_band_samples_exits_2(tmp_path, capsys):
    path = _valve_csv(tmp_path, lambda d: d.dc >= 0.3)
    _expect_exit_2(["identify", "valve", path], capsys, "mdot: need both", tmp_path)


def test_valve_with_only_choked_samples_exits_2(tmp_path, capsys):
    path = _valve_csv(tmp_path, lambda d: d.p_up > 3.5e5)
    _expect_exit_2(["identify", "valve", path], capsys, "p_up", tmp_path)


def test_valve_with_one_bracketed_level_exits_2(tmp_path, capsys):
    path = _valve_csv(tmp_path, lambda d: np.isclose(d.p_up, P.gas.p0 + 1e5) | (d.dc == 1.0))
    _expect_exit_2(["identify", "valve", path], capsys, "line is not determined", tmp_path)


def test_arm_csv_with_non_monotonic_time_exits_2(arm_frictionless, tmp_path, capsys):
    cols = arm_frictionless.columns()
    t = cols["t"].copy()
    t[500], t[501] = t[501], t[500]
    path = _csv(tmp_path / "arm.csv", cols | {"t": t})
    _expect_exit_2(["identify", "arm", path], capsys, "t: time must be strictly", tmp_path)


def test_arm_csv_with_too_few_periods_exits_2(arm_frictionless, tmp_path, capsys):
    cols = {k: v[: 12 * 2000] for k, v in arm_frictionless.columns().items()}
    path = _csv(tmp_path / "arm.csv", cols)
    _expect_exit_2(["identify", "arm", path], capsys, "need 1 discarded + 12 averaged", tmp_path)


def test_arm_csv_missing_alpha_exits_2(tmp_path, capsys):
    path = _csv(tmp_path / "arm.csv", {"t": [0.0, 0.005], "dp": [0.0, 1.0]})
    _expect_exit_2(["identify", "arm", path], capsys, "alpha", tmp_path)


def test_mcap_without_tick_channel_exits_2(tmp_path, capsys):
    path = tmp_path / "events.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        sid = writer.register_schema("softarm.Event", "jsonschema", b'{"type": "object"}')
        channel = writer.register_channel("/event", "json", sid)
        writer.add_message(channel, 0, b'{"kind": "start"}', 0)
        writer.finish()
    _expect_exit_2(["identify", "arm", str(path)], capsys, "/tick", tmp_path)


def test_mcap_without_alpha_exits_2(tmp_path, capsys):
    data = ident.ArmData(t=np.arange(10) / 200, dp=np.zeros(10), alpha=np.zeros(10))
    path = tmp_path / "run.mcap"
    _write_tick_log(path, data, fields=("t", "p_a", "p_b"))
    _expect_exit_2(["identify", "arm", str(path)], capsys, "/tick.alpha", tmp_path)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["identify", "valve"], "source: missing"),
        (["identify", "valve", "x.csv", "--simulate"], "not both"),
        (["identify", "arm", "x.csv", "--seed", "2"], "--seed: only applies with --simulate"),
        (["identify", "arm", "x.csv", "--friction", "negligible"], "--friction"),
        (["identify", "valve", "missing.csv"], "missing.csv: file not found"),
        (["identify", "arm", "--simulate", "--average", "0"], "--average: 0 is not in [1, 1000]"),
        (["identify", "arm", "--simulate", "--dp-peak", "-1"], "--dp-peak: '-1' is not in (0,"),
        (["identify", "arm", "--simulate", "--model", "cubic"], "--model: 'cubic' is not"),
    ],
)
def test_bad_command_lines_exit_2(argv, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _expect_exit_2(argv, capsys, needle, tmp_path)


def test_friction_model_refuses_an_arm_its_step_cannot_resolve():
    """A linear fit at 1000 rad/s (160 Hz) is beyond the grey-box model's 1 ms RK4 step:
    a ConfigError naming omega0 and the way out, not a math error."""
    excitation = ident.newman_multisine()
    avg = ident.PeriodAverage(excitation.period, excitation.signal, 1e-5 * excitation.signal)
    start = ident.ArmFit(k=1e-5, omega0=1000.0, delta=0.4, T=0.0, rms_log_mag=0.0, rms_phase=0.0)
    with pytest.raises(ConfigError, match="omega0.*--model linear"):
        ident.fit_friction_model(avg, start)
