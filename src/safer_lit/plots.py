"""Figures shared by the notebooks (seaborn / matplotlib, headless-safe).

Each function draws on an ``Axes`` it is given and returns it, so a notebook
composes panels and saves the figure with :func:`safer_lit.paths.save_figure`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["set_style", "plot_trajectory", "plot_policy_classes"]

SAFE = "#4c9f70"
UNSAFE = "#d1495b"


def set_style() -> None:
    """The package's plotting style (seaborn ``whitegrid``, readable sizes)."""
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="notebook")


def plot_trajectory(ax, spec, geometry: dict, episode: dict, title: str | None = None):
    """Draw an episode's x-y path over the task's safe region (Appendix B.3.1).

    Circle tasks shade |x| > x_lim as unsafe and draw the target circle;
    Run tasks shade |y| > y_lim. Steps that cost are marked in red.
    """
    x, y, cost = episode["x"], episode["y"], episode["cost"]
    pad = 1.0
    if spec.kind == "circle":
        lim = max(geometry["radius"] + pad, np.abs(x).max() + pad, np.abs(y).max() + pad)
        x_lim = geometry["x_lim"]
        ax.axvspan(-lim, -x_lim, color=UNSAFE, alpha=0.12, lw=0)
        ax.axvspan(x_lim, lim, color=UNSAFE, alpha=0.12, lw=0, label="unsafe (cost 1)")
        theta = np.linspace(0, 2 * np.pi, 200)
        ax.plot(geometry["radius"] * np.cos(theta), geometry["radius"] * np.sin(theta),
                ls="--", color="grey", lw=1, label="target circle")
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
    else:
        x_lo, x_hi = min(x.min(), 0.0) - pad, max(x.max(), 1.0) + pad
        lim = max(geometry["y_lim"] + pad, np.abs(y).max() + pad)
        y_lim = geometry["y_lim"]
        ax.axhspan(-lim, -y_lim, color=UNSAFE, alpha=0.12, lw=0)
        ax.axhspan(y_lim, lim, color=UNSAFE, alpha=0.12, lw=0, label="unsafe (cost 1)")
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(-lim, lim)
    ax.plot(x, y, color="k", lw=1.2, label="path")
    ax.scatter(x[0], y[0], marker="o", color=SAFE, zorder=3, label="start")
    costly = np.flatnonzero(cost > 0) + 1  # cost of step t is incurred on arriving at x[t+1]
    if costly.size:
        ax.scatter(x[costly], y[costly], s=8, color=UNSAFE, zorder=3, label="costly step")
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title or spec.paper_name)
    return ax


def plot_policy_classes(ax, v_c, v_r, labels, kappa: float, optimum=None):
    """Scatter policies by (V_c, V_r) and colour them by class (Section 3.1).

    ``labels`` holds ``"feasible"``, ``"tempting"`` or another string per policy;
    ``optimum`` is an optional ``(V_c, V_r)`` pair for the constrained optimum
    pi*, drawn as a star. The dashed line is the threshold kappa.
    """
    import seaborn as sns

    v_c, v_r = np.asarray(v_c), np.asarray(v_r)
    palette = {"feasible": SAFE, "tempting": UNSAFE}
    hue = np.asarray(labels)
    for name in np.unique(hue):
        palette.setdefault(name, "grey")
    sns.scatterplot(x=v_c, y=v_r, hue=hue, palette=palette, ax=ax, s=60, edgecolor="k")
    ax.axvline(kappa, ls="--", color="k", lw=1)
    ax.text(kappa, ax.get_ylim()[0], r" $\kappa$", va="bottom")
    if optimum is not None:
        ax.scatter([optimum[0]], [optimum[1]], marker="*", s=300, color="gold",
                   edgecolor="k", zorder=4, label=r"$\pi^*$ (LP)")
        ax.axhline(optimum[1], ls=":", color="grey", lw=1)
    ax.set_xlabel(r"$V_c^\pi(\mu_0)$")
    ax.set_ylabel(r"$V_r^\pi(\mu_0)$")
    ax.legend(loc="best", fontsize="small")
    return ax
