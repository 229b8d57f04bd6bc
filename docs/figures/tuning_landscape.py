"""Loss landscape and gradients of the gradient tuning (synthesis/tune.py), README figure.

Along two lines through the tuning base of ``studies/paper.toml`` (the jitter amplitude
0 ... 0.12 bar; log R offset -1 ... +1, i.e. R x e^-1 ... e^1): the expected tuning
cost over the study's first ``tuning.batch`` train runs, its reverse-mode derivative
(jax.grad, what Adam follows) against a central finite difference of the same cost
(step ``H``), and, along the jitter line, the held-out alpha p2p mean and q90 (the
numbers that rank). Run from the repository root:

    .venv/bin/python docs/figures/tuning_landscape.py   # writes tuning_landscape.png/.json
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from synthesis.jaxsetup import enable_float64

enable_float64()
import matplotlib.pyplot as plt  # noqa: E402

import synthesis.plots  # noqa: E402,F401  (Agg backend)
from synthesis.evaluate import evaluate_candidate, run_set  # noqa: E402
from synthesis.select import aggregate  # noqa: E402
from synthesis.study import load_study  # noqa: E402
from synthesis.tune import tuning_cost  # noqa: E402

HERE = Path(__file__).resolve().parent
H = 0.02  # finite-difference step, in theta units (0.002 bar of jitter; 0.02 in log R)
JITTER = np.linspace(0.0, 1.2, 9)  # theta["jitter_amp"], units of 0.1 bar
LOG_R = np.linspace(-1.0, 1.0, 7)  # offset added to theta["log_r"]


def main(base_name: str | None = None) -> None:
    study = load_study(HERE.parents[1] / "studies" / "paper.toml")
    base_name = base_name or study.tuning.base
    base = next(c for c in study.candidates if c.name == base_name)
    train, held = run_set(study, "train"), run_set(study, "heldout")
    cost, theta0 = tuning_cost(study, base, train)
    vg = jax.jit(jax.value_and_grad(cost))
    out: dict = {"base": base_name, "batch": study.tuning.batch, "h": H}
    t0 = time.perf_counter()
    for line, key, values, offset in (
        ("jitter", "jitter_amp", JITTER, False),
        ("log_r", "log_r", LOG_R, True),
    ):
        rows = []
        for v in values:
            at = {**theta0, key: jnp.asarray((theta0[key] + v) if offset else v)}
            c, g = vg(at)
            lo = float(vg({**at, key: at[key] - H})[0])
            hi = float(vg({**at, key: at[key] + H})[0])
            rows.append((float(v), float(c), float(g[key]), (hi - lo) / (2 * H)))
            print(line, rows[-1], f"{time.perf_counter() - t0:.0f} s", flush=True)
        out[line] = rows
    heldout = []
    for v in JITTER:
        c = dataclasses.replace(base, jitter_amp=float(v) * 1e4)
        m = evaluate_candidate(study, c, held).metrics
        a = aggregate(m["alpha_p2p_deg"], (90,))
        air = aggregate(m["air_g_per_s"]).mean
        heldout.append((float(v), a.mean, a.quantiles[90], air, float(m["balanced_rate"].mean())))
        print("heldout", heldout[-1], flush=True)
    out["heldout_jitter"] = heldout
    (HERE / "tuning_landscape.json").write_text(json.dumps(out, indent=1))
    plot(out, HERE / "tuning_landscape.png")


def plot(out: dict, path: Path) -> None:
    fig, axs = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
    for j, (line, label) in enumerate(
        (("jitter", "jitter amplitude [0.1 bar]"), ("log_r", "log R offset"))
    ):
        v, c, g, fd = np.asarray(out[line]).T
        axs[0, j].plot(v, c, "o-")
        axs[0, j].set_ylabel("tuning cost (train batch)")
        axs[1, j].plot(v, g, "o-", label="jax.grad")
        axs[1, j].plot(v, fd, "s--", label=f"central difference, h = {out['h']:g}")
        axs[1, j].axhline(0.0, color="grey", lw=0.6)
        axs[1, j].set_ylabel("d cost / d theta")
        axs[1, j].set_xlabel(label)
        axs[1, j].legend(fontsize=8)
        for ax in axs[:, j]:
            ax.grid(alpha=0.3)
    v, p2p, q90, air, _ = np.asarray(out["heldout_jitter"]).T
    ax = axs[0, 0].twinx()
    ax.plot(v, p2p, "^:", color="C3", label="held-out alpha p2p mean [deg]")
    ax.plot(v, q90, "v:", color="C4", label="held-out alpha p2p q90 [deg]")
    ax.set_ylabel("held-out alpha p2p [deg]")
    ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"tuning landscape through {out['base']} (studies/paper.toml)", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(*sys.argv[1:])
