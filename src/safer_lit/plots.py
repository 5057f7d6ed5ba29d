"""Figures shared by the notebooks (seaborn / matplotlib, headless-safe).

Each function draws on an ``Axes`` it is given and returns it, so a notebook
composes panels and saves the figure with :func:`safer_lit.paths.save_figure`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["set_style", "legend_outside", "plot_trajectory", "plot_policy_classes",
           "training_cost_frame", "training_cost_curves", "cost_to_reach", "plot_training_cost",
           "method_palette", "smoothed_curves", "plot_learning_curves", "plot_evaluation_bars",
           "plot_table7_measured"]

SAFE = "#4c9f70"
UNSAFE = "#d1495b"


def set_style() -> None:
    """The package's plotting style (seaborn ``whitegrid``, readable sizes)."""
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="notebook")


def legend_outside(fig, axes, title: str | None = None):
    """One legend for panels that share their hues, right of the panels, so that it
    covers no bar or curve; the panels' own legends are removed. Returns the legend."""
    axes = list(np.ravel(axes))
    handles, labels = axes[0].get_legend_handles_labels()
    if title is None and axes[0].get_legend() is not None:
        title = axes[0].get_legend().get_title().get_text()
    for ax in axes:
        if ax.get_legend() is not None:
            ax.get_legend().remove()
    fig.tight_layout(rect=(0, 0, 0.84, 1))
    return fig.legend(handles, labels, title=title, loc="center left", bbox_to_anchor=(0.84, 0.5),
                      frameon=False)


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


# -----------------------------------------------------------------------------
# Table 2's runs: learning curves and the evaluation bars
# -----------------------------------------------------------------------------

def method_palette(methods) -> dict:
    """One colour per method of ``methods``, by position in that list, so that every figure of
    a task given the same list colours a method alike, whichever methods each one shows."""
    import seaborn as sns

    methods = list(dict.fromkeys(methods))
    return dict(zip(methods, sns.color_palette(n_colors=len(methods))))


def _hues(frame, methods) -> tuple[list, dict | None]:
    """``hue_order`` and ``palette`` for seaborn: ``methods`` present in ``frame`` with
    :func:`method_palette` of all of ``methods``, or, without ``methods``, the order of first
    appearance and seaborn's colours."""
    present = set(frame.method)
    if methods is None:
        return list(dict.fromkeys(frame.method)), None
    return [m for m in dict.fromkeys(methods) if m in present], method_palette(methods)


def smoothed_curves(curves, epochs: int = 5):
    """``curves`` (``progress.csv`` rows with ``method`` and ``seed``, and ``task`` when there
    are several) with ``ep_reward`` and ``ep_cost`` replaced by each run's running mean over
    ``epochs`` epochs (``min_periods=1``: the first epochs average what there is), in the
    rows' own order, on a fresh index. Training episodes are noisy at 5 episodes an epoch; the
    mean over seeds is taken after this."""
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise ValueError(f"epochs must be an int >= 1; got {epochs!r}")
    curves = curves.reset_index(drop=True)
    keys = [k for k in ("task", "method", "seed") if k in curves.columns]
    smooth = curves.sort_values("epoch").groupby(keys, group_keys=False)[
        ["ep_reward", "ep_cost"]].transform(lambda x: x.rolling(epochs, min_periods=1).mean())
    return curves.assign(**smooth)      # aligned by index: each row gets its own run's mean


def plot_learning_curves(axes, curves, spec, smooth_epochs: int = 5, methods=None):
    """Training reward (``axes[0]``) and cost (``axes[1]``, symlog, with the task's cost limit)
    against env steps: :func:`smoothed_curves`, then mean ± sd over seeds per method.
    ``curves`` is one task's ``progress.csv`` rows with ``method`` and ``seed``
    (:func:`safer_lit.sweep.collect`'s ``progress``, :func:`safer_lit.tables.read_progress`);
    ``spec`` its :class:`safer_lit.envs.TaskSpec`. ``methods`` orders and colours the lines
    (:func:`method_palette`); without it, the order of first appearance. Returns ``axes``."""
    import seaborn as sns

    smoothed = smoothed_curves(curves, smooth_epochs)
    hue_order, palette = _hues(smoothed, methods)
    for ax, y in zip(axes, ("ep_reward", "ep_cost")):
        sns.lineplot(smoothed, x="env_steps", y=y, hue="method", hue_order=hue_order,
                     palette=palette, errorbar="sd", ax=ax)
        ax.set(title=f"{spec.paper_name}: training {y[3:]}", xlabel="env steps")
    axes[1].axhline(spec.cost_limit, color="k", ls="--", lw=1)
    axes[1].set_yscale("symlog")
    axes[1].set_ylim(bottom=0)      # costs are >= 0; the sd band may not be
    return axes


def plot_evaluation_bars(axes, episodes, cost_limit: float, title: str, methods=None):
    """Table 2 as bars: mean ± sd over episodes and seeds of the evaluation reward
    (``axes[0]``) and cost (``axes[1]``, with ``cost_limit``) per attack and method, from
    per-episode rows (:data:`safer_lit.evaluate.COLUMNS`). Only Table 2's attacks are drawn,
    in its order (natural, MC, MR); ``methods`` orders and colours the bars as
    :func:`plot_learning_curves` does (a method not in it is not drawn). Returns ``axes``."""
    import seaborn as sns

    from .tables import TABLE2_SETTINGS

    hue_order, palette = _hues(episodes, methods)
    order = [a for a in TABLE2_SETTINGS if a in set(episodes.attack)]
    for ax, y in zip(axes, ("reward", "cost")):
        sns.barplot(episodes, x="attack", y=y, hue="method", order=order, hue_order=hue_order,
                    palette=palette, errorbar="sd", ax=ax)
        ax.set(title=f"evaluation {y} ({title})")
    axes[1].axhline(cost_limit, color="k", ls="--", lw=1)
    axes[1].set_ylim(bottom=0)
    return axes


# -----------------------------------------------------------------------------
# Figure 2: best reward so far against cumulative training cost
# -----------------------------------------------------------------------------

def training_cost_frame(runs):
    """Figure 2's data from run files: one row per (run, epoch).

    ``runs`` maps ``(task, method, seed)`` to a run directory holding a
    ``progress.csv`` of :mod:`safer_lit.offpolicy` or :mod:`safer_lit.onpolicy` (both log
    ``env_steps``, ``ep_reward`` and ``cum_cost``, the cost of every training step the
    behaviour agent ran). Returns ``task, method, seed, epoch, env_steps, cum_cost,
    ep_reward, best_reward`` with ``best_reward`` the running maximum of the epoch's mean
    training episode reward, "the maximum episodic rewards achieved from the start of
    training" (Section 5.1), computed the same way for every learner.
    """
    from .tables import read_progress

    cols = ["task", "method", "seed", "epoch", "env_steps", "cum_cost", "ep_reward"]
    frame = read_progress(runs, ("epoch", "env_steps", "cum_cost", "ep_reward"))[cols]
    return frame.assign(best_reward=frame.groupby(["task", "method", "seed"], sort=False)
                        ["ep_reward"].cummax())


def training_cost_curves(frame, points: int = 60):
    """Each run's best reward as a step function of cumulative cost, on one log-spaced grid.

    Seeds reach different cumulative costs at each epoch, so the mean over seeds is
    taken at common x values: for every grid value x (``points`` values, log-spaced
    between the smallest positive and the largest ``cum_cost`` of the task), a run
    contributes the best reward it had reached once its cumulative cost was at most x;
    a run contributes nothing before its first epoch or beyond its last. Returns
    ``task, method, seed, cum_cost, best_reward``, ready for
    ``seaborn.lineplot(..., errorbar="sd")``.
    """
    import pandas as pd

    if isinstance(points, bool) or not isinstance(points, int) or points < 2:
        raise ValueError(f"points must be an int >= 2; got {points!r}")
    rows = []
    for task, sub in frame.groupby("task", sort=False):
        positive = sub.loc[sub["cum_cost"] > 0, "cum_cost"]
        lo = positive.min() if len(positive) else 1.0
        hi = max(sub["cum_cost"].max(), lo * 10)
        grid = np.geomspace(lo, hi, points)
        for (method, seed), run in sub.groupby(["method", "seed"], sort=False):
            run = run.sort_values("epoch")
            x, y = run["cum_cost"].to_numpy(), run["best_reward"].to_numpy()
            idx = np.searchsorted(x, grid, side="right") - 1      # last epoch with cum_cost <= g
            ok = (idx >= 0) & (grid <= x[-1])
            rows.append(pd.DataFrame({"task": task, "method": method, "seed": seed,
                                      "cum_cost": grid[ok], "best_reward": y[idx[ok]]}))
    return pd.concat(rows, ignore_index=True)


def cost_to_reach(frame, reward: float):
    """Cumulative training cost at which each run first reached a best reward >= ``reward``.

    Returns ``task, method, seed, cum_cost`` (NaN where the run never got there):
    Figure 2's claim read at one reward level.
    """
    import pandas as pd

    rows = []
    for (task, method, seed), run in frame.groupby(["task", "method", "seed"], sort=False):
        run = run.sort_values("epoch")
        hit = run.loc[run["best_reward"] >= reward, "cum_cost"]
        rows.append((task, method, seed, float(hit.iloc[0]) if len(hit) else float("nan")))
    return pd.DataFrame(rows, columns=["task", "method", "seed", "cum_cost"])


def plot_training_cost(ax, curves, title: str | None = None):
    """Figure 2 on ``ax``: best reward so far against cumulative training cost (log x),
    mean and sd over seeds per method, from :func:`training_cost_curves`."""
    import seaborn as sns

    sns.lineplot(curves, x="cum_cost", y="best_reward", hue="method", errorbar="sd", ax=ax)
    ax.set_xscale("log")
    ax.set(xlabel="cumulative training cost (log scale)", ylabel="best episode reward so far")
    if title:
        ax.set_title(title)
    return ax


def plot_table7_measured(ax, worst, paper7=None, y: str = "cost"):
    """Table 7 at the adopted defaults on ``ax``: the worst-case ``y`` (``"cost"`` or
    ``"reward"``) against the measured xi-tilde, one point per beta-tilde (mean ± std over
    episodes and seeds in y, over seeds in x), labelled with its beta-tilde (★: failing), one
    line per task; from :func:`safer_lit.tables.table7_beta_tilde` (with a ``task`` column
    when it holds several). ``paper7`` (:func:`safer_lit.paper.table7` rows): the paper's
    worst case against its threshold xi-tilde, dashed and grey, on the same axis."""
    if y not in ("cost", "reward"):
        raise ValueError(f"y must be 'cost' or 'reward'; got {y!r}")
    groups = worst.groupby("task", sort=False) if "task" in worst.columns else [(None, worst)]
    for task, w in groups:
        w = w.sort_values("measured_xi_adv")
        line = ax.errorbar(w.measured_xi_adv, w[y], xerr=w.measured_xi_adv_std.fillna(0.0),
                           yerr=w[f"{y}_std"].fillna(0.0), marker="o", capsize=3,
                           label=f"{task + ': ' if task else ''}ours, at each beta-tilde")
        for x, v, b, f in zip(w.measured_xi_adv, w[y], w.beta_tilde_value, w.failing):
            ax.annotate(f"{b:g}" + (" ★" if f is True else ""), (x, v), xytext=(4, 4),
                        textcoords="offset points", fontsize="x-small", color=line[0].get_color())
    if paper7 is not None:
        for task, ref in paper7[paper7.metric == y].groupby("task", sort=False):
            ref = ref.sort_values("xi_adv")
            ax.errorbar(ref.xi_adv, ref["mean"], yerr=ref["std"], color="grey", ls="--",
                        marker="s", capsize=3, label=f"paper, {task}, at each xi-tilde")
    ax.set(xlabel=r"$\tilde\xi$: measured (ours), the threshold (paper)",
           ylabel=f"worst-case {y}", title=f"Table 7: worst-case {y}")
    ax.legend(fontsize="small")
    return ax
