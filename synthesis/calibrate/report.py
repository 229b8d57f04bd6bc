"""``DIR/report.html``: each fit against its data (one PNG per experiment, beside the
page and embedded in it) and the table of parameters (value, unit, interval, source)."""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Any

import numpy as np

from runtime.units import BAR
from synthesis import identify as ident
from synthesis.plots import pyplot


def plot_valve(result, path: Path) -> None:
    """Measured flow over the model's open flow dc * mdot_f0, and the (dc, mdot_f0) plane
    with flowing / blocked samples and the identified dead band line (Fig. 4)."""
    plt = pyplot()

    d, fit = result.data, result.fit
    fig, (ax, ax_db) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    model = ident.valve_model_flow(d.dc, fit.mdot_f0, fit)
    ax.plot(1e3 * model, 1e3 * d.mdot, "k.", ms=3, label="measured")
    top = 1e3 * float(np.max(model))
    ax.plot([0, top], [0, top], "C1-", lw=1, label="eq. (3) with the fit")
    ax.set_xlabel("model flow [g/s]")
    ax.set_ylabel("measured flow [g/s]")
    ax.set_title(f"{result.path.name}: ISO 6358 + eq. (3)")
    ax.legend()
    m = 1e3 * fit.mdot_f0
    flowing, blocked = fit.decided & fit.flowing, fit.decided & ~fit.flowing
    ax_db.plot(m[flowing], d.dc[flowing], "C0.", ms=3, label="flowing")
    ax_db.plot(m[blocked], d.dc[blocked], "C3x", ms=4, label="blocked")
    undecided = ~fit.decided
    ax_db.plot(m[undecided], d.dc[undecided], ".", color="0.7", ms=3, label="below 8 sigma")
    grid = np.linspace(0.0, float(np.max(fit.mdot_f0)), 50)
    ax_db.plot(1e3 * grid, fit.a0 + fit.a1 * grid, "k-", label="dead band line")
    ax_db.set_ylim(0.0, 0.25)
    ax_db.set_xlabel(r"$\dot m_{f0}$ [g/s]")
    ax_db.set_ylabel("duty [-]")
    ax_db.set_title("dead band (Fig. 4), duties <= 0.25")
    ax_db.legend()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_arm(result, path: Path) -> None:
    """Bode plot of the measured response and eq. (4) with the refined (k, omega0, delta,
    T) and with the linear fit (Fig. 6)."""
    plt = pyplot()

    r = result.result
    est, lin, fr = r.est, r.linear, r.friction
    f = np.geomspace(est.freqs[0], est.freqs[-1], 300)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
    ax_m.loglog(est.freqs, np.abs(est.G) * BAR, "k.", label="measured")
    ax_p.semilogx(est.freqs, np.degrees(np.unwrap(np.angle(est.G))), "k.")
    for fit, style, name in (
        (fr, "C0-", "refined: its eq. (4) part (friction apart)"),
        (lin, "C1--", "eq. (4) linear"),
    ):
        g = ident.second_order_delay(f, fit.k, fit.omega0, fit.delta, fit.T)
        ax_m.loglog(f, np.abs(g) * BAR, style, label=name)
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(g))), style)
    ax_m.set_ylabel("|G| [rad/bar]")
    ax_m.set_title(f"{result.path.name}: arm frequency response (Fig. 6)")
    ax_m.legend()
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_steps(result, path: Path) -> None:
    """Measured and simulated bladder pressures over the fitted windows (Fig. 8)."""
    plt = pyplot()

    d, rows, sim = result.data, result.rows, result.simulated
    p0 = float(np.mean(d.p_a[:5]))
    fig, (ax, ax_r) = plt.subplots(
        2,
        1,
        figsize=(11, 6),
        sharex=True,
        gridspec_kw={"height_ratios": [3, 1]},
        constrained_layout=True,
    )
    ax.plot(d.t, (d.p_a - p0) / BAR, "k.", ms=1.5, label="measured p_A")
    ax.plot(d.t, (d.p_b - p0) / BAR, ".", color="0.6", ms=1.5, label="measured p_B")
    for w, r in enumerate(rows):
        ax.plot(d.t[r], (sim[w, :, 0] - p0) / BAR, "C0-", lw=0.9, label="model" if w == 0 else None)
        ax.plot(d.t[r], (sim[w, :, 1] - p0) / BAR, "C1-", lw=0.9)
        meas = np.stack([d.p_a[r], d.p_b[r]], axis=-1)
        ax_r.plot(d.t[r], (meas[:, 0] - sim[w, :, 0]) / 100.0, "C0.", ms=1)
    on = d.bypass > 0
    if on.any():
        ax.axvspan(d.t[on][0], d.t[on][-1], color="C3", alpha=0.08, label="bypass open")
    ax.set_ylabel("pressure [bar, from the first reading]")
    ax.set_title(f"{result.path.name}: pressure steps, eq. (1) driven by the logged duties")
    ax.legend(loc="upper right")
    ax_r.set_ylabel("p_A residual [mbar]")
    ax_r.set_xlabel("time [s]")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_log(result, path: Path) -> None:
    """The shooting windows: measured and simulated alpha and p_A over the log, and the
    log-alone identifiability (relative 95 % half-widths)."""
    plt = pyplot()

    log, sim, starts = result.log, result.simulated, result.starts
    fig, (ax, ax_p) = plt.subplots(2, 1, figsize=(11, 6), sharex=True, constrained_layout=True)
    ax.plot(log.t, np.degrees(log.alpha), "k.", ms=1.5, label="measured alpha")
    ax_p.plot(log.t, (log.p_a - log.p_a.min()) / BAR, "k.", ms=1.5, label="measured p_A")
    for w, k in enumerate(starts):
        t = log.t[k : k + sim.shape[1]]
        ax.plot(
            t,
            np.degrees(sim[w, :, 2]),
            "C0-",
            lw=1,
            label="model, logged duties" if w == 0 else None,
        )
        ax_p.plot(t, (sim[w, :, 0] - log.p_a.min()) / BAR, "C0-", lw=1)
    widths = result.identifiability["log_alone_rel_halfwidth"]
    text = ", ".join(f"{k.split('.')[-1]} {100 * v:.2g}%" for k, v in widths.items())
    ax.set_title(
        f"{result.path.name}: windows from the logged state; log-alone 95%: {text}", fontsize=8
    )
    ax.set_ylabel("alpha [deg]")
    ax.legend(loc="upper right")
    ax_p.set_ylabel("p_A [bar, from the lowest]")
    ax_p.set_xlabel("time [s]")
    fig.savefig(path, dpi=100)
    plt.close(fig)


PLOTS = {"valve": plot_valve, "arm": plot_arm, "steps": plot_steps, "log": plot_log}


def _cell(x: float) -> str:
    return f"{x + 0.0:.5g}"  # + 0.0: no "-0"


def write_report(out: Path, results: dict[str, Any], mapping: dict, truth: dict | None) -> None:
    """Write ``out/<kind>_fit.png`` per source and ``out/report.html``.

    ``mapping``: the calibrated plant mapping (entries in the file's units); ``truth``:
    the hidden plant's mapping in the same units (``--simulate``) or None."""
    figures = []
    for kind, result in results.items():
        png = out / f"{kind}_fit.png"
        PLOTS[kind](result, png)
        data = base64.b64encode(png.read_bytes()).decode()
        figures.append(
            f"<h2>{html.escape(kind)}: {html.escape(result.path.name)}</h2>"
            f'<img src="data:image/png;base64,{data}" alt="{kind} fit" style="max-width:100%">'
        )
    head = (
        ["parameter", "value", "unit", "95% interval"] + (["truth"] if truth else []) + ["source"]
    )
    rows = []
    for group, table in mapping.items():
        for key, e in table.items():
            ci = e.get("ci95")
            cells = [f"{group}.{key}", _cell(e["value"]), e["unit"]]
            cells.append(f"[{_cell(ci[0])}, {_cell(ci[1])}]" if ci else "")
            if truth:
                cells.append(_cell(truth[group][key]["value"]))
            cells.append(e["source"])
            style = ' class="id"' if ci else ""
            rows.append(
                f"<tr{style}>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>"
            )
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>calibration report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}
table{{border-collapse:collapse;font-size:13px}}td,th{{border:1px solid #ccc;padding:3px 6px}}
tr.id{{background:#eef6ee}}</style></head><body>
<h1>Calibration report</h1>
<p>Fits against their data (one figure per experiment), then every entry of
<code>plant.toml</code>: identified entries (green) with their 95% interval; the others keep
the prior's value.</p>
{"".join(figures)}
<h2>Parameters</h2>
<table><tr>{"".join(f"<th>{h}</th>" for h in head)}</tr>
{chr(10).join(rows)}
</table></body></html>
"""
    (out / "report.html").write_text(page)
