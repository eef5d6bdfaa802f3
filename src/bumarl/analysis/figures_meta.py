"""Figures of the chapter-3 experiments, drawn from ``epochs.csv`` and ``scores.csv`` only.

- :func:`alpha_vs_weight`: the learned alpha against ``w_wm``, mean and 95 % CI over trials,
  one line per method (Fig. 3.6 / 3.8).
- :func:`losses_vs_weight`: the mean and the worst loss against ``w_wm`` (Fig. 3.7 / 3.9), on
  the training split (solid, the dissertation's) and on the test split (dashed).
- :func:`alpha_curves`: ``E[alpha]`` over the epochs with a 95 % CI band, per setting
  (Fig. 3.10 / 3.14 / 3.18 / 3.22) or per method.
- :func:`score_boxes`: box plots of the test scores per method and setting (Fig. 3.11 / 3.13 /
  3.15 / 3.17 and the losses of Fig. 3.12 / 3.16).

Both CSVs label a setting ``key=value`` (``w_wm=0.25``, ``H=10``), followed by ``agent=NAME``
where a data set has several agents (:func:`parse_setting`); each agent gets its own row of
panels. "Final" values are each trial's mean over its last ``last_epochs`` epochs, as the
dissertation's figures show "the values obtained in the final five epochs" (§3.5.2.1). The
table helpers here (:func:`per_trial`, :func:`settings_by_agent`) also serve the claims of
:mod:`bumarl.experiments.meta`, so figures and claims read the CSVs the same way. Figures are
drawn on bare ``Figure`` objects (Agg canvas, no pyplot), as in :mod:`bumarl.analysis.figures`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from bumarl.analysis.figures import _save
from bumarl.analysis.stats import mean_ci
from bumarl.analysis.tables import Table

# One colour per method across every figure.
_COLOURS = {"SPMO+MO": "C3", "IDMO+MO": "C0", "Mean": "C2", "Worst": "C7"}


def parse_setting(label: str) -> dict[str, str]:
    """``"w_wm=0.25 agent=agent_0"`` -> ``{"w_wm": "0.25", "agent": "agent_0"}``."""
    return dict(token.split("=", 1) for token in label.split())


def _ordered(column: np.ndarray) -> list[str]:
    """Distinct values of a column as strings, in order of first appearance."""
    names, first = np.unique(column.astype(str), return_index=True)
    return [str(n) for n in names[np.argsort(first)]]


def methods(table: Table) -> list[str]:
    """The methods of a table in the order they were run."""
    return _ordered(table["method"])


def settings_by_agent(table: Table) -> dict[str, list[str]]:
    """Setting labels grouped by agent (``""`` on single-agent data), in order of appearance."""
    groups: dict[str, list[str]] = {}
    for s in _ordered(table["setting"]):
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
    trials = table["trial"][sel].astype(int)
    sums = np.bincount(trials, weights=table[column][sel])
    counts = np.bincount(trials)
    return sums[counts > 0] / counts[counts > 0]


def final_rows(epochs: Table, last_epochs: int) -> np.ndarray:
    """Mask of the rows of ``epochs`` in the run's last ``last_epochs`` epochs."""
    n_epochs = int(np.nanmax(epochs["epoch"])) + 1
    return epochs["epoch"] >= n_epochs - last_epochs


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
    axes[0, 0].set_ylabel(f"E[alpha], last {last_epochs} epochs")
    return _save(fig, out_png)


def losses_vs_weight(
    epochs: Table, scores: Table, out_png: str | os.PathLike[str], last_epochs: int
) -> Path:
    """Fig. 3.7 / 3.9: mean (a) and worst (b) loss against ``w_wm``, per method.

    Solid: the training split, each trial's epoch-mean minibatch ``L_mean`` / ``L_worst`` over
    its last ``last_epochs`` epochs (``epochs.csv``), as the dissertation plots them. Dashed:
    the test split, ``L_mean`` / ``L_worst`` of the final model over the whole split
    (``scores.csv``); its worst loss is a maximum over many more samples than a minibatch's, so
    the two are compared by their trend, on a log axis.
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
            ax.set_yscale("log")
            ax.set_xlabel("$w_{wm}$")
            ax.set_ylabel(f"$L_{{{stat}}}$ (utopia-shifted NLL)")
            ax.set_title(_agent_title(agent, f"{panel} {stat} loss"))
            ax.grid(alpha=0.3, which="both")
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


def alpha_curves(epochs: Table, out_png: str | os.PathLike[str], panel: str = "setting") -> Path:
    """Fig. 3.10 / 3.14 / 3.18 / 3.22: ``E[alpha]`` per epoch, mean and 95 % CI over trials.

    ``panel="setting"``: one panel per setting, one curve per method (the long-term figures);
    ``panel="method"``: one panel per method, one curve per setting, coloured from small to
    large (the ``w_wm`` sweep). Methods without alpha (Mean, Worst) are left out.
    """
    if panel not in ("setting", "method"):
        raise ValueError(f"panel must be 'setting' or 'method', got {panel!r}")
    with_alpha = [
        m for m in methods(epochs) if np.isfinite(epochs["alpha_mean"][epochs["method"] == m]).any()
    ]
    groups = settings_by_agent(epochs)
    n_cols = max(len(s) for s in groups.values()) if panel == "setting" else len(with_alpha)
    fig, axes = _grid(len(groups), n_cols, 4.0, 3.0)
    cmap = fig.colormaps["viridis"] if hasattr(fig, "colormaps") else None
    for row, (agent, settings) in zip(axes, groups.items(), strict=True):
        if panel == "setting":
            pairs = [(s, [(m, m, _COLOURS.get(m, "k")) for m in with_alpha]) for s in settings]
        else:
            shades = np.linspace(0.0, 0.9, len(settings))
            pairs = [
                (m, [(s, parse_setting(s).popitem()[1], shades[k]) for k, s in enumerate(settings)])
                for m in with_alpha
            ]
        for ax, (title, curves) in zip(row, pairs, strict=False):
            for key, label, colour in curves:
                method, setting = (key, title) if panel == "setting" else (title, key)
                alpha, eps = _alpha_matrix(epochs, method, setting)
                mean, lo, hi = mean_ci(alpha, axis=0)
                c = colour if isinstance(colour, str) else _viridis(float(colour))
                ax.plot(eps, mean, color=c, lw=1.2, label=label)
                ax.fill_between(eps, lo, hi, color=c, alpha=0.15, lw=0)
            ax.set_ylim(0.0, 1.0)
            ax.set_xlabel("epoch")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_title(_agent_title(agent, title))
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize="x-small", ncol=2 if len(curves) > 6 else 1)
        for ax in row[len(pairs) :]:
            ax.set_axis_off()
        row[0].set_ylabel("E[alpha]")
    del cmap
    return _save(fig, out_png)
