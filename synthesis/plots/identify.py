"""Plots of the identification results: the valve model of Fig. 4 and the arm's Bode plot
of Fig. 6, drawn from a fit (``synthesis.identify``) and its summary
(``synthesis.identify.summary``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.colors import ListedColormap

from runtime.units import BAR, DEG_PER_RAD, LITRE_PER_SECOND_BAR, P_ATM
from synthesis.identify.summary import eq4_response
from synthesis.identify.valve import iso6358_standard, valve_model_flow
from synthesis.plots import pyplot


def plot_valve(data, fit, path: Path, *, gas, truth: dict | None = None) -> None:
    """Fig. 4 in three panels: the model over (dc, mdot_f0) with the dead band in red and
    the samples; a zoom on the dead band line; the dc = 1 samples against ISO 6358."""
    plt = pyplot()
    g = 1e3  # kg/s -> g/s
    m_top = 1.08 * float(np.max(fit.mdot_f0))
    dc_grid, m_grid = np.meshgrid(np.linspace(0.0, 1.0, 401), np.linspace(0.0, m_top, 201))
    flow = valve_model_flow(dc_grid, m_grid, fit)
    dead = np.where(dc_grid < fit.a0 + fit.a1 * m_grid, 1.0, np.nan)
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.0), constrained_layout=True)
    for ax, dc_max in ((axes[0], 1.0), (axes[1], 0.205)):
        mesh = ax.pcolormesh(dc_grid, m_grid * g, flow * g, cmap="plasma", shading="auto")
        ax.pcolormesh(
            dc_grid, m_grid * g, dead, cmap=ListedColormap(["#d62728"]), shading="auto", alpha=0.8
        )
        line_m = np.array([0.0, m_top])
        ax.plot(fit.a0 + fit.a1 * line_m, line_m * g, "w-", lw=1.5, label="fitted boundary")
        if truth is not None:
            ax.plot(truth["a0"] + truth["a1"] * line_m, line_m * g, "c--", lw=1.2, label="true")
        fl = fit.flowing
        ax.plot(data.dc[fl], fit.mdot_f0[fl] * g, "k.", ms=3, label="flowing sample")
        ax.plot(
            data.dc[~fl],
            fit.mdot_f0[~fl] * g,
            "o",
            mfc="none",
            mec="w",
            ms=3.5,
            mew=0.7,
            label="zero-flow sample",
        )
        ax.plot(
            data.dc[~fit.decided],
            fit.mdot_f0[~fit.decided] * g,
            "x",
            color="lime",
            ms=4,
            label=r"left out: $dc\,\dot m_{f0}$ < 8$\sigma$ noise",
        )
        ax.set_xlim(0.0, dc_max)
        ax.set_ylim(0.0, m_top * g)
        ax.set_xlabel("duty cycle dc [-]")
        ax.set_ylabel(r"$\dot m_{f0}$ (ISO 6358 fit at the measured pressures) [g/s]")
    fig.colorbar(mesh, ax=axes[:2], label=r"model $\dot m$ [g/s]", shrink=0.9)
    axes[0].set_title(r"eq. (3): $\dot m = dc\,\dot m_{f0}$, dead band red")
    axes[1].set_title(
        f"dead band: dc < {fit.a0:.4f} + {fit.a1:.2f} s/kg " + r"$\cdot\,\dot m_{f0}$"
    )
    axes[1].legend(loc="upper right", fontsize=8, facecolor="0.85")
    _plot_iso_fit(axes[2], data, fit, gas=gas, truth=truth)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_iso_fit(ax, data, fit, *, gas, truth: dict | None) -> None:
    """The dc = 1 flows against the upstream pressure, with the ISO 6358 fit (drawn at the
    median downstream pressure of those samples)."""
    full = data.dc == 1.0
    p_g = (data.p_up[full] - P_ATM) / BAR
    order = np.argsort(p_g)
    p_dn = np.median(data.p_down[full])
    p_up = np.linspace(p_dn * 1.001, float(np.max(data.p_up[full])) * 1.05, 200)
    curve = iso6358_standard(p_up, p_dn, fit.C, fit.b, gas)
    ax.plot(p_g[order], data.mdot[full][order] * 1e3, "ko", ms=4, label="measured, dc = 1")
    ax.plot((p_up - P_ATM) / BAR, curve * 1e3, "C0-", label="ISO 6358 fit")
    if truth is not None:
        true_curve = iso6358_standard(p_up, p_dn, truth["C_si"], truth["b"], gas)
        ax.plot((p_up - P_ATM) / BAR, true_curve * 1e3, "C1--", lw=1, label="true")
    ax.set_xlabel("upstream pressure [bar gauge] (outlet at ambient)")
    ax.set_ylabel(r"$\dot m_{f0}$ [g/s]")
    ax.set_title(f"ISO 6358: C = {fit.C / LITRE_PER_SECOND_BAR:.4f} l/(s bar), b = {fit.b:.4f}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)


def _db(G) -> np.ndarray:
    """Magnitude of G [rad/Pa] in dB re 1 rad/bar."""
    return 20.0 * np.log10(np.abs(G) * BAR)


def plot_bode(est, summary: dict, path: Path) -> None:
    """Fig. 6: Bode plot Delta p [bar] -> alpha [rad], estimated lines against eq. (4) with
    the reported fit (``summary`` of ``arm_summary``), the linear fit when the reported one
    is friction-aware, and the true plant's eq. (4) when ``summary`` has a ``truth``."""
    plt = pyplot()
    f = np.geomspace(0.8 * est.freqs[0], 1.25 * est.freqs[-1], 400)
    curves = [(summary, "C0-", "fitted")]
    if summary["model"] == "friction":
        curves = [
            (summary, "C0-", "friction-aware fit, its eq. 4"),
            (summary["linear"], "C2-.", "linear fit of eq. 4"),
        ]
    if "truth" in summary:
        curves.append((summary["truth"], "k--", "true plant (eq. 4)"))
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 7), sharex=True, constrained_layout=True)
    ax_m.semilogx(est.freqs, _db(est.G), "o", color="C3", ms=4, label="estimated")
    ax_p.semilogx(est.freqs, np.unwrap(np.angle(est.G)) * DEG_PER_RAD, "o", color="C3", ms=4)
    for values, style, label in curves:
        G = eq4_response(f, values) / BAR
        ax_m.semilogx(f, _db(G), style, lw=1.3, label=label)
        ax_p.semilogx(f, np.unwrap(np.angle(G)) * DEG_PER_RAD, style, lw=1.3)
    ax_m.set_ylabel(r"$|G|$ [dB re 1 rad/bar]")
    ax_m.set_title(
        f"{summary['model']}: k = {summary['k']:.3f} rad/bar, "
        f"$\\omega_0$ = {summary['omega0']:.2f} rad/s, $\\delta$ = {summary['delta']:.3f}, "
        f"T = {1e3 * summary['T']:.2f} ms (crest factor {est.crest_factor:.2f})"
    )
    ax_m.legend(loc="lower left")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p):
        ax.grid(which="both", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
