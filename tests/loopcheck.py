"""The checks every ``synthesize calibrate --simulate --quick`` loop must pass (issue 12),
shared by the loop's tests (``test_calibrate``, ``test_calibrate_log``)."""

from __future__ import annotations

from pathlib import Path

from runtime.physics.params import load_params


def check_loop(summary: dict, out: Path, hidden: Path) -> None:
    """What every ``--simulate --quick`` loop must show: the closed-loop fit ran, what the
    log pins comes from it and what it does not is said with its number, and the loop's
    alpha p2p figures meet issue 12's targets on the hidden plant, whose dead band differs
    from the calibrated set's by >= 2x: deployed within 1.5x of predicted, and at most half
    the default artifact's."""
    cl = summary["closed_loop"]
    assert summary["balancing_log"]["used"] and cl["windows"] >= 10
    optimizer = cl["optimizer"]  # a fit that stops at its evaluation limit is refused
    assert optimizer["evaluations"] >= 5 and optimizer["converged"] is True
    widths, pinned = cl["log_alone_rel_halfwidth_95"], cl["pinned_by_log"]
    assert set(widths) == set(pinned) >= {"valve.a0", "friction.Fs", "T"}
    p = summary["parameters"]
    bristles = ("friction.sigma0", "friction.sigma1")  # pinned only both at once
    for key, yes in pinned.items():
        together = bristles if key in bristles else (key,)
        key = "arm.delay" if key == "T" else key
        assert yes == p[key]["source"].startswith("identified from balancing.mcap"), key
        assert yes == all(widths.get(k, widths["T"]) <= 0.5 for k in together), key
    assert pinned["sensors.mocap_latency"]  # the log separates latency from delay
    h = load_params(hidden).as_dict()
    assert abs(p["arm.delay"]["value"] - h["arm.delay"]) < 1e-3
    predicted, deployed = summary["predicted_alpha_p2p_deg"], summary["deployed_alpha_p2p_deg"]
    default = summary["default_artifact_alpha_p2p_deg"]
    assert deployed is not None and deployed <= 1.5 * predicted and predicted <= 1.5 * deployed
    assert default is not None and deployed <= 0.5 * default
    assert (out / "log_fit.png").stat().st_size > 10_000
