"""Figures of the chapter-2 experiments, drawn from the results CSVs only (SPEC §6).

- :func:`learning_curves`: each agent's return per episode, mean and 95 % CI over trials,
  one panel per condition (Fig. 2.6).
- :func:`policy_scales`: each agent's policy scale at the final episode (Fig. 2.7).
- :func:`interest_matrices`: the trial-mean interest matrices after the first and the final
  episode (Fig. 2.8).

Agents are 0-based in the CSVs and labelled "agent 1".."agent N" here, as in the dissertation.
Conditions appear in the order of their first row in the CSV, so an experiment decides the
panel order (a), (b), ... by the order it writes them. Figures are drawn on bare
``matplotlib.figure.Figure`` objects (Agg canvas, no pyplot): no global backend switch, no
figure registry to leak memory in long sessions, safe from threads and without a display.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from matplotlib.ticker import MaxNLocator

from bumarl.analysis.stats import mean_ci
from bumarl.analysis.tables import Table, atomic_open, ordered_values, read_csv

SMOOTH_EPISODES = 10
"""Window of the trailing moving average applied to each trial's learning curve."""

_DPI = 150


def _table(source: Table | str | os.PathLike[str]) -> Table:
    return source if isinstance(source, dict) else read_csv(source)


def _conditions(table: Table) -> tuple[list[str], np.ndarray]:
    """Distinct conditions in order of first appearance, and the condition column as strings.

    As strings, because a condition column of numbers alone is read back as floats.
    """
    column = table["condition"].astype(str)
    return ordered_values(column), column


def _panel(k: int) -> str:
    return f"({chr(ord('a') + k)})"


def _agent_label(k: int) -> str:
    return f"agent {k + 1}"


def _pivot(table: Table, rows: np.ndarray, value: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``table[value]`` of the selected rows as a ``[trial, episode]`` matrix (NaN if missing).

    Returns the matrix, its trial ids and its episode ids.
    """
    trial = table["trial"][rows]
    episode = table["episode"][rows]
    trials, ti = np.unique(trial, return_inverse=True)
    episodes, ei = np.unique(episode, return_inverse=True)
    out = np.full((trials.size, episodes.size), np.nan)
    out[ti, ei] = table[value][rows]
    return out, trials, episodes


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing NaN-aware moving average along the last axis.

    Entry ``t`` averages the finite entries among ``t - window + 1 .. t``, so the first
    episodes average over fewer and the curve never looks into the future.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    finite = ~np.isnan(x)
    pad = [(0, 0)] * (x.ndim - 1) + [(1, 0)]
    total = np.pad(np.cumsum(np.where(finite, x, 0.0), axis=-1), pad)
    count = np.pad(np.cumsum(finite, axis=-1), pad)
    lag = np.maximum(np.arange(1, x.shape[-1] + 1) - window, 0)
    n = count[..., 1:] - count[..., lag]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (total[..., 1:] - total[..., lag]) / n, np.nan)


def _save(fig: Figure, out_png: str | os.PathLike[str]) -> Path:
    with atomic_open(out_png, "wb") as f:
        fig.savefig(f, format="png", dpi=_DPI)
    return Path(out_png)


def _panels(n: int, width: float, height: float, sharey: bool) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(width * n, height), layout="constrained")
    axes = fig.subplots(1, n, sharey=sharey, squeeze=False)[0]
    return fig, list(axes)


def learning_curves(
    episodes: Table | str | os.PathLike[str],
    out_png: str | os.PathLike[str],
    smooth: int = SMOOTH_EPISODES,
) -> Path:
    """Fig. 2.6: return vs episode of each agent, mean and 95 % CI over trials, per condition.

    Each trial's curve is first smoothed by a trailing moving average over ``smooth`` episodes
    (1 disables it), because single-episode returns of the ball game are very noisy; the band
    is the t-interval over trials of the smoothed curves. Returns the PNG's path.
    """
    table = _table(episodes)
    conditions, condition = _conditions(table)
    agents = np.unique(table["agent"]).astype(int)
    fig, axes = _panels(len(conditions), 5.0, 3.6, sharey=True)
    for k, (ax, cond) in enumerate(zip(axes, conditions, strict=True)):
        in_cond = condition == cond
        for j, agent in enumerate(agents):
            rows = np.flatnonzero(in_cond & (table["agent"] == agent))
            curves, _, eps = _pivot(table, rows, "return")
            mean, lo, hi = mean_ci(moving_average(curves, smooth), axis=0)
            # Every other agent dashed: agents with identical returns (teammates of the ball
            # game) would otherwise hide one another's curves.
            style = "--" if j % 2 else "-"
            (line,) = ax.plot(eps, mean, style, label=_agent_label(agent), lw=1.2)
            ax.fill_between(eps, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_title(f"{_panel(k)} {cond}")
        ax.set_xlabel("episode")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("return" + (f" (moving average of {smooth})" if smooth > 1 else ""))
    axes[-1].legend(loc="best", fontsize="small")
    return _save(fig, out_png)


def _final_values(table: Table, rows: np.ndarray, value: str) -> np.ndarray:
    """Per trial, ``value`` at the trial's last episode where it is defined."""
    curves, _, _ = _pivot(table, rows, value)
    defined = ~np.isnan(curves)
    last = curves.shape[1] - 1 - np.argmax(defined[:, ::-1], axis=1)
    return np.where(defined.any(axis=1), curves[np.arange(curves.shape[0]), last], np.nan)


def policy_scales(
    episodes: Table | str | os.PathLike[str],
    out_png: str | os.PathLike[str],
    initial_scale: float | None,
) -> Path:
    """Fig. 2.7: each agent's policy scale at the final episode, mean and 95 % CI over trials.

    One panel per condition; the dashed line marks ``initial_scale`` (omitted if ``None``), so
    that a scale left at its start value — a policy that never became deterministic, Fig. 2.7(a)
    — is visible at a glance. A trial cut short contributes its last defined scale.
    """
    table = _table(episodes)
    if not np.any(np.isfinite(table["policy_scale"])):
        raise ValueError("episodes table has no policy_scale values (not a Gaussian-policy run)")
    conditions, condition = _conditions(table)
    agents = np.unique(table["agent"]).astype(int)
    fig, axes = _panels(len(conditions), 0.8 * agents.size + 1.6, 3.2, sharey=True)
    x = np.arange(agents.size)
    for k, (ax, cond) in enumerate(zip(axes, conditions, strict=True)):
        in_cond = condition == cond
        finals = [
            _final_values(table, np.flatnonzero(in_cond & (table["agent"] == a)), "policy_scale")
            for a in agents
        ]
        cis = np.array([[float(v) for v in mean_ci(f)] for f in finals])  # [agent, (mean, lo, hi)]
        mean = cis[:, 0]
        err = np.stack([mean - cis[:, 1], cis[:, 2] - mean])
        ax.bar(x, mean, yerr=err, capsize=4, color=[f"C{a % 10}" for a in agents], alpha=0.85)
        if initial_scale is not None:
            ax.axhline(initial_scale, color="k", ls="--", lw=1.0, label="initial scale")
            ax.legend(loc="best", fontsize="small")
        ax.set_xticks(x, [_agent_label(a) for a in agents])
        ax.set_title(f"{_panel(k)} {cond}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("policy scale, final episode")
    return _save(fig, out_png)


def _mean_matrix(table: Table, rows: np.ndarray, n_agents: int) -> np.ndarray:
    """Trial-mean ``zeta[observer, target]`` over the selected rows."""
    trials, ti = np.unique(table["trial"][rows], return_inverse=True)
    stack = np.full((trials.size, n_agents, n_agents), np.nan)
    obs = table["observer"][rows].astype(int)
    tgt = table["target"][rows].astype(int)
    stack[ti, obs, tgt] = table["zeta"][rows]
    mean, _, _ = mean_ci(stack, axis=0)
    return mean


def _heatmap(ax: Axes, m: np.ndarray) -> AxesImage:
    image = ax.imshow(m, cmap="RdBu_r", vmin=-1.0, vmax=1.0)
    for (i, j), v in np.ndenumerate(m):
        if np.isfinite(v):
            # White text on the saturated ends of the colormap, black in its pale middle.
            colour = "w" if abs(v) > 0.6 else "k"
            ax.text(j, i, f"{v:.2f}", ha="center", va="center", color=colour, fontsize=9)
    labels = [_agent_label(k) for k in range(m.shape[0])]
    ax.set_xticks(range(m.shape[1]), labels, fontsize="small")
    ax.set_yticks(range(m.shape[0]), labels, fontsize="small")
    ax.set_xlabel("target j")
    ax.set_ylabel("observer i")
    return image


def interest_matrices(
    interests: Table | str | os.PathLike[str], out_png: str | os.PathLike[str]
) -> Path:
    """Fig. 2.8: interest matrices ``zeta_ij`` after the first and after the final episode.

    One row per condition, two annotated heatmaps: the mean over trials of each observer's
    (row) interest in each target (column), colour scale fixed to [-1, 1] so that allies (+1),
    opponents (-1) and irrelevant agents (0) read the same in every panel.
    """
    table = _table(interests)
    conditions, condition = _conditions(table)
    n_agents = int(max(np.max(table["observer"]), np.max(table["target"]))) + 1
    side = 0.7 * n_agents + 1.2
    fig = Figure(figsize=(2 * side + 1.0, side * len(conditions)), layout="constrained")
    axes = fig.subplots(len(conditions), 2, squeeze=False)
    for k, cond in enumerate(conditions):
        in_cond = condition == cond
        episode = table["episode"][in_cond]
        for col, (which, ep) in enumerate((("first", episode.min()), ("final", episode.max()))):
            rows = np.flatnonzero(in_cond & (table["episode"] == ep))
            ax = axes[k, col]
            image = _heatmap(ax, _mean_matrix(table, rows, n_agents))
            ax.set_title(f"{_panel(2 * k + col)} {cond}: after the {which} episode")
    fig.colorbar(image, ax=axes, shrink=0.8, label="interest $\\zeta_{ij}$")
    return _save(fig, out_png)
