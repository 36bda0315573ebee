"""Training curves like the paper's Figure 2: return vs environment steps, one line per method,
shaded over seeds (mean +- std). Written atomically as PNG."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from upq_jax.checkpoint import write_atomic

Curves = dict[str, tuple[np.ndarray, np.ndarray]]  # method -> (env_steps [T], returns [S, T])


def _thousands(x: float, _pos=None) -> str:
    """Tick label: 150000 -> "150k" (full numbers run into each other at 200k steps); 40 -> "40"."""
    return f"{x / 1000:g}k" if abs(x) >= 1000 else f"{x:g}"


def _draw(ax, curves: Curves, title: str, reference: dict[str, float] | None, colors) -> None:
    for i, (method, (steps, returns)) in enumerate(curves.items()):
        returns = np.atleast_2d(np.asarray(returns, np.float64))
        mean, std = returns.mean(0), returns.std(0)
        c = colors[i % len(colors)]
        ax.plot(steps, mean, color=c, label=f"{method} (n={returns.shape[0]})")
        if returns.shape[0] > 1:
            ax.fill_between(steps, mean - std, mean + std, color=c, alpha=0.2, linewidth=0)
        if reference and reference.get(method) is not None:
            ax.axhline(reference[method], color=c, linestyle="--", linewidth=0.8, alpha=0.7)
    ax.set_title(title, fontsize=9)
    ax.xaxis.set_major_formatter(_thousands)
    ax.set_xlabel("environment steps", fontsize=8)
    ax.set_ylabel("average return", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="best")


def plot_panels(panels: dict[str, tuple[Curves, dict[str, float] | None]], path: str | Path,
                ncols: int = 3) -> Path:
    """One axis per panel title -> (curves, reference levels drawn dashed, e.g. the paper's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    ncols = min(ncols, n)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.3 * nrows), dpi=120, squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (title, (curves, ref)) in zip(axes.flat, panels.items(), strict=False):
        _draw(ax, curves, title, ref, colors)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    if any(ref for _, ref in panels.values()):
        fig.text(0.995, 0.005, "dashed: paper, Table 1", ha="right", va="bottom", fontsize=7, alpha=0.7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return write_atomic(path, buf.getvalue())


def plot_curves(curves: Curves, path: str | Path, title: str,
                reference: dict[str, float] | None = None) -> Path:
    """A single panel."""
    return plot_panels({title: (curves, reference)}, path, ncols=1)
