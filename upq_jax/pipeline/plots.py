"""Training curves like the paper's Figure 2: return vs online environment steps, one line per
method (the mean over seeds), shaded by the sample standard deviation over seeds (mean +- std);
a panel without curves says "not run yet" or what it is given instead (e.g. a pretraining's
result). Written atomically as PNG."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from upq_jax.checkpoint import write_atomic
from upq_jax.envs import TASKS

Curves = dict[str, tuple[np.ndarray, np.ndarray]]  # method -> (env_steps [T], returns [S, T]; NaN: not evaluated)
# (curves, reference levels drawn dashed); a note shown in an empty panel; or None: "not run yet"
Panel = tuple[Curves, dict[str, float] | None] | str | None


def _thousands(x: float, _pos=None) -> str:
    """Tick label: 150000 -> "150k" (full numbers run into each other at 200k steps); 40 -> "40"."""
    return f"{x / 1000:g}k" if abs(x) >= 1000 else f"{x:g}"


def seed_std(returns: np.ndarray) -> np.ndarray:
    """[S, T] -> [T] sample standard deviation (ddof 1) over the evaluated seeds; 0 under two."""
    ok = np.isfinite(returns)
    dev = np.where(ok, returns - np.nanmean(returns, 0), 0.0)
    return np.sqrt((dev**2).sum(0) / np.maximum(ok.sum(0) - 1, 1))


def _draw(ax, curves: Curves, title: str, reference: dict[str, float] | None, color: dict[str, str]) -> None:
    for method, (steps, returns) in curves.items():
        returns = np.atleast_2d(np.asarray(returns, np.float64))
        keep = np.isfinite(returns).any(0)  # steps at which some seed has evaluated
        steps, returns = np.asarray(steps)[keep], returns[:, keep]
        mean, std = np.nanmean(returns, 0), seed_std(returns)
        c = color[method]
        ax.plot(steps, mean, color=c, label=f"{method} (n={returns.shape[0]})")
        if returns.shape[0] > 1:
            ax.fill_between(steps, mean - std, mean + std, color=c, alpha=0.2, linewidth=0)
        if reference and reference.get(method) is not None:
            ax.axhline(reference[method], color=c, linestyle="--", linewidth=0.8, alpha=0.7)
    ax.set_title(title, fontsize=9)
    ax.xaxis.set_major_formatter(_thousands)
    ax.set_xlabel("online environment steps", fontsize=8)
    ax.set_ylabel("average return", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="best")


def figure_panels(panels: dict[str, Panel], ncols: int = 3):
    """A matplotlib Figure with one axis per panel title, in order; one colour per method in
    every panel; a None panel is an empty axis saying "not run yet", a str panel one saying that."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    ncols = min(ncols, n)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.3 * nrows), dpi=120, squeeze=False)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    methods = dict.fromkeys(m for p in panels.values() if p and not isinstance(p, str) for m in p[0])
    color = {m: palette[i % len(palette)] for i, m in enumerate(methods)}
    for ax, (title, panel) in zip(axes.flat, panels.items(), strict=False):
        if panel and not isinstance(panel, str):
            _draw(ax, panel[0], title, panel[1], color)
        else:
            ax.set_title(title, fontsize=9)
            ax.text(0.5, 0.5, panel or "not run yet", ha="center", va="center", transform=ax.transAxes, alpha=0.6,
                    fontsize=8 if panel else None)
            ax.set_xticks([])
            ax.set_yticks([])
    for ax in list(axes.flat)[n:]:
        fig.delaxes(ax)
    notes = ["shaded: mean +- std over seeds"]
    if any(p and not isinstance(p, str) and p[1] for p in panels.values()):
        notes.append("dashed: paper, Table 1")
    fig.text(0.995, 0.005, "; ".join(notes), ha="right", va="bottom", fontsize=7, alpha=0.7)
    fig.tight_layout(rect=(0, 0.015, 1, 1))
    plt.close(fig)  # the caller saves it; the Figure stays usable
    return fig


def save_png(fig, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return write_atomic(path, buf.getvalue())


def plot_panels(panels: dict[str, Panel], path: str | Path, ncols: int = 3) -> Path:
    """One axis per panel title -> (curves, reference levels drawn dashed, e.g. the paper's)."""
    return save_png(figure_panels(panels, ncols), path)


def plot_figure2(panels: dict[str, Panel], path: str | Path, labels: dict[str, str] | None = None):
    """The paper's Figure 2: the 12 tasks (rows random / medium / medium-replay / medium-expert,
    columns halfcheetah / hopper / walker2d); tasks missing from `panels` say "not run yet", a
    str panel says that text (e.g. a pretraining alone);
    `labels` titles a task's panel otherwise than by its name. Writes `path` and returns the Figure."""
    labels = labels or {}
    fig = figure_panels({labels.get(task, task): panels.get(task) for task in TASKS}, ncols=3)
    save_png(fig, path)
    return fig


def plot_curves(curves: Curves, path: str | Path, title: str,
                reference: dict[str, float] | None = None) -> Path:
    """A single panel."""
    return plot_panels({title: (curves, reference)}, path, ncols=1)
