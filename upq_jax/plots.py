"""Training curves like the paper's Figure 2: return vs environment steps, one line per method,
shaded over seeds (mean +- std). Written atomically as PNG."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from upq_jax.checkpoint import write_atomic


def plot_curves(
    curves: dict[str, tuple[np.ndarray, np.ndarray]],
    path: str | Path,
    title: str,
    reference: dict[str, float] | None = None,
    ylabel: str = "average return",
) -> Path:
    """curves: method -> (env_steps [T], returns [S, T]); reference: method -> a dashed level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (method, (steps, returns)) in enumerate(curves.items()):
        returns = np.atleast_2d(np.asarray(returns, np.float64))
        mean, std = returns.mean(0), returns.std(0)
        c = colors[i % len(colors)]
        ax.plot(steps, mean, color=c, label=f"{method} (n={returns.shape[0]})")
        if returns.shape[0] > 1:
            ax.fill_between(steps, mean - std, mean + std, color=c, alpha=0.2, linewidth=0)
        if reference and method in reference and reference[method] is not None:
            ax.axhline(reference[method], color=c, linestyle="--", linewidth=0.8, alpha=0.7)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    if reference:
        ax.text(0.99, 0.01, "dashed: paper, Table 1", transform=ax.transAxes, ha="right",
                va="bottom", fontsize=7, alpha=0.7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return write_atomic(path, buf.getvalue())
