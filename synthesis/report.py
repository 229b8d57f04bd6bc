"""The study report: PNG figures and a self-contained ``report.html`` (images embedded)."""

from __future__ import annotations

import base64
import html
import math
import re
from pathlib import Path

import control
import numpy as np

from synthesis.plots import pyplot
from synthesis.select import AIR, Aggregate, Ranked, statistic

P_ATM = 101325.0


def plot_traces(traces: dict[str, dict[str, np.ndarray]], disturbances, path: Path) -> None:
    """Fig. 9 style: alpha and beta [deg] on top (and the arm reference where a trace has
    ``alpha_ref``), Delta p [bar] below, per candidate."""
    plt = pyplot()
    n = len(traces)
    fig, axes = plt.subplots(
        2, n, figsize=(4.2 * n, 5.5), sharex=True, squeeze=False, constrained_layout=True
    )
    for j, (name, tr) in enumerate(traces.items()):
        ax = axes[0, j]
        ax.plot(tr["t"], np.degrees(tr["alpha"]), label=r"$\alpha$")
        ax.plot(tr["t"], np.degrees(tr["beta"]), label=r"$\beta$")
        if "alpha_ref" in tr:
            ax.plot(tr["t"], np.degrees(tr["alpha_ref"]), "k--", lw=0.8, label=r"$\alpha_{ref}$")
        for t in disturbances:
            ax.axvline(t, color="grey", lw=0.6, ls=":")
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("angle [deg]")
        ax.set_ylim(-60, 60)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[1, j]
        ax.plot(tr["t"], (tr["p_a"] - tr["p_b"]) / 1e5, lw=0.8, label=r"$\Delta p$")
        ax.plot(
            tr["t"],
            (tr["p_a_des"] - tr["p_b_des"]) / 1e5,
            lw=0.6,
            alpha=0.7,
            label=r"$\Delta p_{des}$",
        )
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"$\Delta p$ [bar]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sweep_axes(names: list[str]) -> tuple[list[str], list[dict[str, float]]]:
    points = []
    for name in names:
        inner = re.search(r"\[(.*)\]", name).group(1)
        points.append({k: float(v) for k, v in (kv.split("=") for kv in inner.split(","))})
    return sorted(points[0]), points


def plot_sweep_heatmaps(ranked: list[Ranked], group: str, path: Path) -> bool:
    """Heatmaps of alpha p2p and air over a two-axis sweep; False if the sweep is not 2-D."""
    plt = pyplot()
    members = [r for r in ranked if r.group == group]
    if not members:
        return False
    axes_names, points = _sweep_axes([r.name for r in members])
    if len(axes_names) != 2:
        return False
    xs = sorted({p[axes_names[0]] for p in points})
    ys = sorted({p[axes_names[1]] for p in points})
    fig, axs = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, metric, label in (
        (axs[0], "alpha_p2p_deg", r"$\alpha$ p2p [deg]"),
        (axs[1], "air_g", "air [g]"),
    ):
        grid = np.full((len(ys), len(xs)), np.nan)
        for r, p in zip(members, points, strict=True):
            grid[ys.index(p[axes_names[1]]), xs.index(p[axes_names[0]])] = r.heldout[metric].mean
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        ax.set_xlabel(axes_names[0])
        ax.set_ylabel(axes_names[1])
        ax.set_title(f"{group} sweep: {label} (held-out mean; blank = fell)", fontsize=9)
        fig.colorbar(im, ax=ax)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_pareto(
    ranked: list[Ranked], front: list[Ranked], metric: str, budget: float, path: Path
) -> None:
    """``metric`` (a statistic, e.g. alpha p2p) against the mean air rate [g/s], one point
    per candidate where both are defined; the Pareto front (:func:`synthesis.select.
    pareto_front`) joined by a line, the air budget [g/s] (when finite) dashed."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 5), constrained_layout=True)
    for r in ranked:
        x, y = r.heldout[AIR].mean, statistic(r.heldout, metric)
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        marker = "o" if r.group == "candidate" else "."
        ax.plot(x, y, marker, color="C0" if r.qualified else "C3")
        if r.group in ("candidate", "tuned") or r in front:
            ax.annotate(r.name, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
    if front:
        xs = [r.heldout[AIR].mean for r in front]
        ys = [statistic(r.heldout, metric) for r in front]
        ax.step(xs, ys, where="post", color="C2", lw=1.2, label="Pareto front")
    if math.isfinite(budget):
        ax.axvline(budget, color="k", ls="--", lw=0.8, label=f"air budget {budget:.3g} g/s")
    ax.set_xlabel("air rate [g/s] (held-out mean, bypass losses included)")
    ax.set_ylabel(f"{metric} (held-out)")
    ax.set_title("performance vs air (blue: meets requirements; red: does not)", fontsize=9)
    ax.grid(alpha=0.3)
    if front or math.isfinite(budget):
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_bode(plant: control.StateSpace, path: Path) -> None:
    """Bode plot of the design model, u (Delta p / p_bar) to alpha and beta (normalised)."""
    plt = pyplot()
    w = np.logspace(-1, 2.5, 400)
    fig, axs = plt.subplots(2, 1, figsize=(7, 6), sharex=True, constrained_layout=True)
    for i, label in ((0, r"$\alpha$"), (1, r"$\beta$")):
        sub = control.ss(plant.A, plant.B, plant.C[i : i + 1, :], plant.D[i : i + 1, :])
        resp = sub(1j * w)
        h = np.asarray(resp).reshape(-1)
        axs[0].semilogx(w, 20 * np.log10(np.abs(h)), label=label)
        axs[1].semilogx(w, np.degrees(np.unwrap(np.angle(h))), label=label)
    axs[0].set_ylabel("magnitude [dB]")
    axs[1].set_ylabel("phase [deg]")
    axs[1].set_xlabel("frequency [rad/s]")
    for ax in axs:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    axs[0].set_title("design model (normalised u to y)", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def img_tag(path: Path) -> str:
    """An <img> element with the PNG at ``path`` embedded (base64)."""
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}"/>'


def _fmt(a: Aggregate, q: int) -> str:
    """Mean ± 95% CI and the ``q``-th percentile, "–" when undefined, and "(n/runs)" when
    some runs had no value."""
    if not math.isfinite(a.mean):
        text = "–"
    else:
        text = f"{a.mean:.3g}" + (f" ± {a.ci95:.2g}" if math.isfinite(a.ci95) else "")
        text += f" · q{q} {a.quantiles[q]:.3g}"
    return text + (f" ({a.n}/{a.runs})" if a.n < a.runs else "")


def write_html(
    path: Path,
    *,
    title: str,
    summary_lines: list[str],
    ranked: list[Ranked],
    figures: list[Path],
    columns: tuple[str, ...],
    quantile: int,
) -> None:
    """A self-contained report: summary, ranked table (held-out means ± 95% CI and the
    ``quantile``-th percentile), figures."""
    rows = []
    for i, r in enumerate(ranked, 1):
        cells = "".join(f"<td>{_fmt(r.heldout[c], quantile)}</td>" for c in columns)
        why = html.escape("; ".join(r.reasons)) or "meets requirements"
        style = "" if r.qualified else ' class="fail"'
        rows.append(
            f"<tr{style}><td>{i}</td><td>{html.escape(r.name)}</td>{cells}<td>{why}</td></tr>"
        )
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "\n".join(f"<p>{html.escape(line)}</p>" for line in summary_lines)
    figs = "\n".join(
        f"<figure>{img_tag(f)}<figcaption>{html.escape(f.stem)}</figcaption></figure>"
        for f in figures
    )
    path.write_text(
        f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}}table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}td:nth-child(2){{text-align:left}}
tr.fail{{color:#999}}img{{max-width:100%}}figure{{margin:1.5em 0}}</style></head><body>
<h1>{html.escape(title)}</h1>{body}
<h2>Ranking (held-out seeds and draws; mean ± 95% CI · q{quantile}: percentile)</h2>
<p>(n/N): the mean and the percentile are over the n of N runs with a value (alpha p2p,
beta and recovery have one only for a run that balanced); –: undefined, no run had a value.</p>
<table><tr><th>#</th><th>candidate</th>{head}<th>requirements</th></tr>
{"".join(rows)}</table>
<h2>Figures</h2>{figs}
</body></html>"""
    )
