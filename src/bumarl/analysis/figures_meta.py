"""Figures of the chapter-3 experiments, drawn from ``epochs.csv`` and ``scores.csv`` only.

- :func:`alpha_vs_weight`: the learned alpha against ``w_wm``, mean and 95 % CI over trials,
  one line per method (Fig. 3.6 / 3.8).
- :func:`losses_vs_weight`: the mean and the worst loss against ``w_wm`` (Fig. 3.7 / 3.9), on
  the training split (solid, the dissertation's) and on the test split (dashed).
- :func:`alpha_curves`: ``E[alpha]`` over the epochs with a 95 % CI band, per setting
  (Fig. 3.10 / 3.14 / 3.18 / 3.22) or per method.
- :func:`score_boxes`: box plots of the test scores per method and setting (Fig. 3.11 / 3.13 /
  3.15 / 3.17 and their multi-agent twins, Fig. 3.19 / 3.21 / 3.23 / 3.25), with the test
  split's ``L_mean`` and ``L_worst`` beside them; the dissertation's loss figures (Fig. 3.12 /
  3.16 / 3.20 / 3.24) show training losses, which :func:`losses_vs_weight` plots for the sweep.

Both CSVs label a setting ``key=value`` (``w_wm=0.25``, ``H=10``), followed by ``agent=NAME``
where a data set has several agents (:func:`parse_setting`). :func:`alpha_vs_weight` puts the
agents' panels side by side, :func:`losses_vs_weight` and :func:`alpha_curves` give each agent
a row of panels, and :func:`score_boxes` one panel per setting and agent. "Final" values are
each trial's mean over its last ``last_epochs`` epochs, as the dissertation's figures show "the
values obtained in the final five epochs" (§3.5.2.1). The table helpers here (:func:`per_trial`,
:func:`settings_by_agent`) also serve the claims of :mod:`bumarl.experiments.meta`, so figures
and claims read the CSVs the same way. Figures are drawn on bare ``Figure`` objects (Agg canvas,
no pyplot), as in :mod:`bumarl.analysis.figures`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

from bumarl.analysis.stats import mean_ci
from bumarl.analysis.tables import Table, atomic_open, ordered_values, per_trial_mean

# One colour per method across every figure.
_COLOURS = {"SPMO+MO": "C3", "IDMO+MO": "C0", "Mean": "C2", "Worst": "C7"}
_DPI = 150


def parse_setting(label: str) -> dict[str, str]:
    """``"w_wm=0.25 agent=agent_0"`` -> ``{"w_wm": "0.25", "agent": "agent_0"}``."""
    return dict(token.split("=", 1) for token in label.split())


def setting_values(settings: Sequence[str]) -> tuple[str, list[str]]:
    """The key of settings like ``"w_wm=0.25"`` (the first token of the first) and each
    setting's value of it."""
    key = next(iter(parse_setting(settings[0])))
    return key, [parse_setting(s)[key] for s in settings]


def methods(table: Table, settings: list[str] | None = None) -> list[str]:
    """The methods of a table in the order they were run; with ``settings``, those with rows
    of these settings (in a partial run, an agent may not have reached every method)."""
    if settings is None:
        return ordered_values(table["method"])
    rows = np.isin(table["setting"].astype(str), settings)
    return ordered_values(table["method"][rows])


def settings_by_agent(table: Table) -> dict[str, list[str]]:
    """Setting labels grouped by agent (``""`` on single-agent data), in order of appearance."""
    groups: dict[str, list[str]] = {}
    for s in ordered_values(table["setting"]):
        groups.setdefault(parse_setting(s).get("agent", ""), []).append(s)
    return groups


def per_trial(
    table: Table, column: str, method: str, setting: str, rows: np.ndarray | None = None
) -> np.ndarray:
    """Per trial (in trial order), the mean of ``column`` over the rows of (method, setting).

    ``rows`` (a boolean mask) restricts the rows further, e.g. to the final epochs.
    """
    sel = (table["method"].astype(str) == method) & (table["setting"].astype(str) == setting)
    if rows is not None:
        sel &= rows
    return per_trial_mean(table, column, sel)


def final_window(
    epochs: Table, method: str, last_epochs: int, settings: list[str] | None = None
) -> tuple[np.ndarray, int, int]:
    """Mask of the rows of ``method`` (and ``settings``, e.g. one agent's; None: all) in their
    own last ``last_epochs`` epochs, and the first and last epoch of that window. In a complete
    run every window is the run's last epochs; in a partial run's report each method and agent
    is taken where it has got to (the units run one after another)."""
    own = epochs["method"].astype(str) == method
    if settings is not None:
        own &= np.isin(epochs["setting"].astype(str), settings)
    last = int(np.nanmax(epochs["epoch"][own]))
    first = max(0, last - last_epochs + 1)
    return own & (epochs["epoch"] >= first), first, last


def final_rows(epochs: Table, last_epochs: int) -> np.ndarray:
    """Mask of the rows of ``epochs`` in each method's and agent's last ``last_epochs`` epochs
    (:func:`final_window`)."""
    mask = np.zeros(len(epochs["epoch"]), dtype=bool)
    for rows, _, _ in _final_windows(epochs, last_epochs):
        mask |= rows
    return mask


def _final_windows(epochs: Table, last_epochs: int) -> Iterator[tuple[np.ndarray, int, int]]:
    """:func:`final_window` of every agent's every method."""
    for settings in settings_by_agent(epochs).values():
        for method in methods(epochs, settings):
            yield final_window(epochs, method, last_epochs, settings)


def final_label(epochs: Table, last_epochs: int) -> str:
    """How many epochs :func:`final_rows` averages, for a figure's label: ``"last 5 epochs"``;
    in a partial run, whose methods may have reached different epochs, the range of their
    windows' lengths (``"last 3-5 epochs per method"``)."""
    counts = {last - first + 1 for _, first, last in _final_windows(epochs, last_epochs)}
    lo, hi = min(counts, default=last_epochs), max(counts, default=last_epochs)
    if lo == hi:
        return f"last {lo} epoch{'s' if lo > 1 else ''}"
    return f"last {lo}-{hi} epochs per method"


def _weights(settings: list[str]) -> np.ndarray:
    return np.array([float(parse_setting(s)["w_wm"]) for s in settings])


def _ci_line(
    ax: Axes, x: np.ndarray, per_setting: list[np.ndarray], colour: str, ls: str, label: str
) -> None:
    """Mean and 95 % CI band over trials of one value per setting, at positions ``x``."""
    cis = np.array([[float(v) for v in mean_ci(t)] for t in per_setting])
    ax.plot(x, cis[:, 0], color=colour, ls=ls, marker="o", ms=3, lw=1.2, label=label)
    ax.fill_between(x, cis[:, 1], cis[:, 2], color=colour, alpha=0.15, lw=0)


def _grid(n_rows: int, n_cols: int, width: float, height: float) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(width * n_cols, height * n_rows), layout="constrained")
    return fig, fig.subplots(n_rows, n_cols, squeeze=False)


def _save(fig: Figure, out_png: str | os.PathLike[str]) -> Path:
    with atomic_open(out_png, "wb") as f:
        fig.savefig(f, format="png", dpi=_DPI)
    return Path(out_png)


def _log_y(ax: Axes) -> None:
    """A log y axis labelled at 1, 2, 5 x 10^k in plain numbers (also within one decade)."""
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _agent_title(agent: str, text: str) -> str:
    return f"{agent}: {text}" if agent else text


def alpha_vs_weight(epochs: Table, out_png: str | os.PathLike[str], last_epochs: int) -> Path:
    """Fig. 3.6 / 3.8: final ``E[alpha]`` against ``w_wm`` per method, mean and 95 % CI."""
    groups = settings_by_agent(epochs)
    final = final_rows(epochs, last_epochs)
    fig, axes = _grid(1, len(groups), 4.2, 3.4)
    for ax, (agent, settings) in zip(axes[0], groups.items(), strict=True):
        w = _weights(settings)
        for method in methods(epochs):
            values = [per_trial(epochs, "alpha_mean", method, s, final) for s in settings]
            _ci_line(ax, w, values, _COLOURS.get(method, "k"), "-", method)
        ax.set_xlabel("$w_{wm}$")
        ax.set_ylim(0.0, 1.0)
        ax.set_title(_agent_title(agent, "learned alpha"))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[0, 0].set_ylabel(f"E[alpha], {final_label(epochs, last_epochs)}")
    return _save(fig, out_png)


def losses_vs_weight(
    epochs: Table, scores: Table, out_png: str | os.PathLike[str], last_epochs: int
) -> Path:
    """Fig. 3.7 / 3.9: mean (a) and worst (b) loss against ``w_wm``, per method.

    Solid: the training split, each trial's epoch-mean minibatch ``L_mean`` / ``L_worst`` over
    its last ``last_epochs`` epochs (``epochs.csv``), as the dissertation plots them. Dashed:
    the test split, ``L_mean`` / ``L_worst`` of the final model over the whole split
    (``scores.csv``); its worst loss is a maximum over many more samples than a minibatch's, so
    the two are compared by their trend. Linear axes: a log axis would clip the lower end of a
    wide confidence interval.
    """
    groups = settings_by_agent(epochs)
    final = final_rows(epochs, last_epochs)
    fig, axes = _grid(len(groups), 2, 4.2, 3.4)
    for row, (agent, settings) in zip(axes, groups.items(), strict=True):
        w = _weights(settings)
        for ax, (panel, stat) in zip(row, (("(a)", "mean"), ("(b)", "worst")), strict=True):
            for method in methods(epochs):
                colour = _COLOURS.get(method, "k")
                train = [per_trial(epochs, f"train_{stat}", method, s, final) for s in settings]
                test = [per_trial(scores, f"test_{stat}", method, s) for s in settings]
                _ci_line(ax, w, train, colour, "-", f"{method} (training)")
                _ci_line(ax, w, test, colour, "--", f"{method} (test)")
            ax.set_xlabel("$w_{wm}$")
            ax.set_ylabel(f"$L_{{{stat}}}$ (utopia-shifted NLL)")
            ax.set_title(_agent_title(agent, f"{panel} {stat} loss"))
            ax.grid(alpha=0.3)
    axes[0, -1].legend(loc="best", fontsize="x-small")
    return _save(fig, out_png)


def _alpha_matrix(epochs: Table, method: str, setting: str) -> tuple[np.ndarray, np.ndarray]:
    """``alpha_mean`` of (method, setting) as ``[trial, epoch]``, and the epoch ids."""
    sel = (epochs["method"].astype(str) == method) & (epochs["setting"].astype(str) == setting)
    _, ti = np.unique(epochs["trial"][sel], return_inverse=True)
    eps, ei = np.unique(epochs["epoch"][sel], return_inverse=True)
    out = np.full((ti.max(initial=-1) + 1, eps.size), np.nan)
    out[ti, ei] = epochs["alpha_mean"][sel]
    return out, eps


_SHADES = ListedColormap(colormaps["viridis"](np.linspace(0.0, 0.9, 256)))
"""The settings' colours from the first to the last (viridis short of its palest yellow)."""
_MAX_LEGEND = 8
"""More curves than this (the paper's 21 w_wm) are named by a colour bar: a legend of them
covers the ends of the curves, and neighbouring shades cannot be told apart in it."""


def _setting_colour_bar(fig: Figure, ax: Axes, settings: list[str]) -> None:
    """A colour bar beside ``ax`` from the first setting's value to the last (the settings are
    evenly spaced in colour, as :func:`alpha_curves` draws them, and labelled by value)."""
    key, values = setting_values(settings)
    bar = fig.colorbar(
        ScalarMappable(norm=Normalize(0.0, len(settings) - 1), cmap=_SHADES), ax=ax, pad=0.02
    )
    ticks = np.unique(np.linspace(0, len(settings) - 1, min(len(settings), 6)).round())
    bar.set_ticks(list(ticks), labels=[values[int(k)] for k in ticks])
    bar.set_label(key)


def alpha_curves(epochs: Table, out_png: str | os.PathLike[str], panel: str = "setting") -> Path:
    """Fig. 3.10 / 3.14 / 3.18 / 3.22: ``E[alpha]`` per epoch, mean and 95 % CI over trials.

    ``panel="setting"``: one panel per setting, one curve per method (the long-term figures);
    ``panel="method"``: one panel per method, one curve per setting, coloured from the first
    setting to the last (the ``w_wm`` sweep). Methods without alpha (Mean, Worst) are left out.
    """
    if panel not in ("setting", "method"):
        raise ValueError(f"panel must be 'setting' or 'method', got {panel!r}")
    alpha_defined = np.isfinite(epochs["alpha_mean"])
    method_column = epochs["method"].astype(str)
    with_alpha = [m for m in methods(epochs) if alpha_defined[method_column == m].any()]
    groups = settings_by_agent(epochs)
    n_cols = max(len(s) for s in groups.values()) if panel == "setting" else len(with_alpha)
    fig, axes = _grid(len(groups), max(n_cols, 1), 4.0, 3.0)
    for row, (agent, settings) in zip(axes, groups.items(), strict=True):
        # Each panel: its title and its curves as (method, setting, label, colour).
        panels: list[tuple[str, list[tuple[str, str, str, Any]]]]
        if panel == "setting":
            panels = [(s, [(m, s, m, _COLOURS.get(m, "k")) for m in with_alpha]) for s in settings]
        else:
            shades = _SHADES(np.linspace(0.0, 1.0, len(settings)))
            panels = [
                (m, [(m, s, s.split()[0], shades[k]) for k, s in enumerate(settings)])
                for m in with_alpha
            ]
        for ax, (title, curves) in zip(row, panels, strict=False):
            for method, setting, label, colour in curves:
                alpha, eps = _alpha_matrix(epochs, method, setting)
                mean, lo, hi = mean_ci(alpha, axis=0)
                ax.plot(eps, mean, color=colour, lw=1.2, label=label)
                ax.fill_between(eps, lo, hi, color=colour, alpha=0.15, lw=0)
            ax.set_ylim(0.0, 1.0)
            ax.set_xlabel("epoch")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_title(_agent_title(agent, title))
            ax.grid(alpha=0.3)
            if panel == "method" and len(curves) > _MAX_LEGEND:
                _setting_colour_bar(fig, ax, settings)
            elif curves:  # a panel without alpha curves (only Mean, Worst) has nothing to name
                ax.legend(loc="best", fontsize="x-small", ncol=2 if len(curves) > 6 else 1)
        for ax in row[len(panels) :]:
            ax.set_axis_off()
        row[0].set_ylabel("E[alpha]")
    return _save(fig, out_png)


SCORE_COLUMNS = ("test_meta", "test_mean", "test_worst")
"""What :func:`score_boxes` shows by default: the meta-objective and both losses on test data."""


def score_boxes(
    scores: Table, out_png: str | os.PathLike[str], columns: tuple[str, ...] = SCORE_COLUMNS
) -> Path:
    """Fig. 3.11 / 3.13 / 3.15 / 3.17 (3.19 / 3.21 / 3.23 / 3.25 on tag): box plots over trials
    of test scores, per method.

    One row of panels per column of ``scores.csv`` and one panel per setting (and agent); a
    log axis where the values are positive and span more than a factor of 10, since Mean's and
    Worst's scores can lie orders of magnitude apart.
    """
    panels = [(agent, s) for agent, ss in settings_by_agent(scores).items() for s in ss]
    names = methods(scores)
    fig, axes = _grid(len(columns), len(panels), 0.6 * len(names) + 1.6, 2.8)
    for row, column in zip(axes, columns, strict=True):
        for ax, (agent, setting) in zip(row, panels, strict=True):
            data = [per_trial(scores, column, m, setting) for m in names]
            boxes = ax.boxplot(data, tick_labels=names, patch_artist=True, widths=0.6)
            for patch, m in zip(boxes["boxes"], names, strict=True):
                patch.set_facecolor(_COLOURS.get(m, "0.8"))
                patch.set_alpha(0.6)
            values = np.concatenate(data)
            if values.size and values.min() > 0 and values.max() > 10 * values.min():
                _log_y(ax)
            ax.tick_params(axis="x", labelsize="small", rotation=30)
            ax.set_title(_agent_title(agent, setting.split()[0]), fontsize="medium")
            ax.grid(axis="y", alpha=0.3, which="both")
        row[0].set_ylabel(column)
    return _save(fig, out_png)
