"""Plot of a simulated trace: angles, pressures, valve duties (or imposed Delta p)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.units import BAR, DEG_PER_RAD, P_ATM
from synthesis.plots import pyplot


def plot_trace(columns: dict[str, np.ndarray], path: Path, *, title: str = "") -> None:
    """Three panels sharing the time axis: alpha/beta [deg], p_A/p_B [bar gauge], inputs."""
    plt = pyplot()
    t = columns["t"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True, constrained_layout=True)
    ax = axes[0]
    ax.plot(t, columns["alpha"] * DEG_PER_RAD, label=r"$\alpha$ arm")
    ax.plot(t, columns["beta"] * DEG_PER_RAD, label=r"$\beta$ pendulum")
    ax.plot(
        t,
        columns["alpha_meas"] * DEG_PER_RAD,
        lw=0.5,
        alpha=0.5,
        color="C0",
        label=r"$\alpha$ measured",
    )
    ax.set_ylabel("angle [deg]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    ax.plot(t, (columns["p_a"] - P_ATM) / BAR, label="$p_A$")
    ax.plot(t, (columns["p_b"] - P_ATM) / BAR, label="$p_B$")
    ax.plot(t, (columns["p_a"] - columns["p_b"]) / BAR, "k--", lw=0.8, label=r"$\Delta p$")
    ax.set_ylabel("pressure [bar gauge]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[2]
    if "dp_imposed" in columns:
        ax.plot(t, columns["dp_imposed"] / BAR, label=r"$\Delta p$ imposed")
        ax.set_ylabel(r"$\Delta p$ [bar]")
    else:
        labels = ("1: src→A", "2: A→amb", "3: src→B", "4: B→amb")
        for j, label in enumerate(labels):
            ax.step(t, columns[f"duty_{j + 1}"], where="post", lw=0.8, label=label)
        ax.set_ylabel("duty [-]")
        ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=120)
    plt.close(fig)
