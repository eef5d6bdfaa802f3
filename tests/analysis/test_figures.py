"""Figures 2.6-2.8 rendered from synthetic CSVs; the helpers they rest on, by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bumarl.analysis.figures import (
    interest_matrices,
    learning_curves,
    moving_average,
    policy_scales,
)
from bumarl.analysis.tables import read_csv

from .conftest import INITIAL_SCALE

MIN_PNG_BYTES = 10_000


def test_moving_average_is_trailing_and_nan_aware() -> None:
    x = np.array([[1.0, 3.0, np.nan, 5.0, 7.0]])
    np.testing.assert_allclose(moving_average(x, 2), [[1.0, 2.0, 3.0, 5.0, 6.0]])
    np.testing.assert_allclose(moving_average(x, 1)[0, [0, 1, 3, 4]], [1.0, 3.0, 5.0, 7.0])
    assert np.isnan(moving_average(x, 1)[0, 2])
    with pytest.raises(ValueError):
        moving_average(x, 0)


def test_all_three_figures_render(run_dir: Path) -> None:
    figures = run_dir / "figures"
    episodes = read_csv(run_dir / "episodes.csv")  # a Table works as well as a path
    written = [
        learning_curves(run_dir / "episodes.csv", figures / "learning_curves.png"),
        policy_scales(episodes, figures / "policy_scales.png", INITIAL_SCALE),
        interest_matrices(run_dir / "interests.csv", figures / "interest_matrices.png"),
    ]
    for png in written:
        assert png.is_file() and png.stat().st_size > MIN_PNG_BYTES, png
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in figures.iterdir()) == sorted(p.name for p in written)


def test_figures_accept_a_single_trial_and_no_smoothing(run_dir: Path, tmp_path: Path) -> None:
    table = read_csv(run_dir / "episodes.csv")
    one = {k: v[table["trial"] == 0] for k, v in table.items()}
    # One trial: no confidence interval to draw, but the means still plot.
    assert learning_curves(one, tmp_path / "a.png", smooth=1).is_file()
    assert policy_scales(one, tmp_path / "b.png", None).is_file()


def test_policy_scales_refuses_runs_without_scales(run_dir: Path, tmp_path: Path) -> None:
    table = read_csv(run_dir / "episodes.csv")
    table["policy_scale"] = np.full_like(table["policy_scale"], np.nan)
    with pytest.raises(ValueError, match="policy_scale"):
        policy_scales(table, tmp_path / "x.png", INITIAL_SCALE)


def _interest_table() -> dict[str, np.ndarray]:
    """Two trials, episodes 0 and 1, three agents; zeta = (10 obs + tgt + 100 trial + 1000 ep)
    / 2000, so that every entry tells its observer, target, trial and episode apart."""
    rows = [
        (t, e, o, g, (10 * o + g + 100 * t + 1000 * e) / 2000)
        for t in range(2)
        for e in range(2)
        for o in range(3)
        for g in range(3)
    ]
    cols = list(zip(*rows, strict=True))
    table = {"condition": np.array(["interests"] * len(rows), dtype=object)}
    for name, values in zip(("trial", "episode", "observer", "target", "zeta"), cols, strict=True):
        table[name] = np.array(values, dtype=float)
    return table


def test_the_interest_matrices_show_the_trial_mean_of_the_first_and_final_episodes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Fig. 2.8's panels by hand: row = observer, column = target, averaged over trials."""
    from bumarl.analysis import figures

    shown: list[np.ndarray] = []
    heatmap = figures._heatmap
    monkeypatch.setattr(figures, "_heatmap", lambda ax, m: shown.append(m) or heatmap(ax, m))
    interest_matrices(_interest_table(), tmp_path / "m.png")
    obs, tgt = np.meshgrid(range(3), range(3), indexing="ij")
    for m, episode in zip(shown, (0, 1), strict=True):
        np.testing.assert_allclose(m, (10 * obs + tgt + 50 + 1000 * episode) / 2000)


def test_the_policy_scales_are_each_trials_last_defined_value() -> None:
    from bumarl.analysis.figures import _final_values

    table = {
        "trial": np.array([0, 0, 0, 1, 1, 1], dtype=float),
        "episode": np.array([0, 1, 2, 0, 1, 2], dtype=float),
        "policy_scale": np.array([1.0, 2.0, 3.0, 4.0, 5.0, np.nan]),
    }
    rows = np.arange(6)
    np.testing.assert_array_equal(_final_values(table, rows, "policy_scale"), [3.0, 5.0])
