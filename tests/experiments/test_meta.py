"""meta-weighted and meta-longterm (§3.5.2-3.5.3): smoke runs, claims from hand-made CSVs."""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from scipy import stats as st
from tests.conftest import files as _files

from bumarl.analysis.tables import read_csv, write_csv
from bumarl.cli import main
from bumarl.dynamics.meta import longterm_objective, weighted_objective
from bumarl.dynamics.model import GaussianDynamicsModel
from bumarl.dynamics.trainer import EpochLog, ModelTrainer
from bumarl.errors import StopRequested
from bumarl.experiments import checkpoint, meta
from bumarl.experiments.base import RunError, get_experiment, resolve_config
from bumarl.experiments.meta import (
    EPOCH_COLUMNS,
    MO_METHODS,
    SCORE_COLUMNS,
    MetaLongtermConfig,
    MetaWeightedConfig,
    longterm_claims,
    nll_statistics,
    per_setting,
    weighted_claims,
)

# Tiny budget: a few hundred transitions (generated in well under a second), 2 epochs.
TINY = ["--trials", "2", "--no-progress", "--set", "epochs=2", "--set", "last_epochs=1"]


@pytest.fixture(autouse=True)
def _data_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Generated data sets go to the test's folder, not to the user's cache.
    monkeypatch.setenv("BUMARL_CACHE", str(tmp_path / "cache"))


def _run_and_rebuild(args: list[str], out: Path, contract_problems: Callable) -> dict:
    """Run, check the contract, delete the derived files and rebuild them with ``report``."""
    assert main(["run", *args, *TINY, "--out", str(out)]) == 0
    assert contract_problems(out) == []
    summary = json.loads((out / "summary.json").read_text())
    for f in [out / "summary.json", out / "report.md", *(out / "figures").glob("*.png")]:
        f.unlink()
    assert main(["report", str(out)]) == 0
    assert contract_problems(out) == []
    assert json.loads((out / "summary.json").read_text())["claims"] == summary["claims"]
    return summary


def test_meta_weighted_smoke(tmp_path: Path, contract_problems: Callable) -> None:
    out = tmp_path / "run"
    args = ["meta-weighted", "--set", "n_transitions=1500", "--set", "w_wm=0,0.5,1"]
    summary = _run_and_rebuild(args, out, contract_problems)
    epochs, scores = read_csv(out / "epochs.csv"), read_csv(out / "scores.csv")
    assert list(epochs) == EPOCH_COLUMNS and list(scores) == SCORE_COLUMNS
    assert len(epochs["epoch"]) == 2 * 3 * 2 * 2  # methods x settings x trials x epochs
    assert len(scores["trial"]) == 2 * 3 * 2
    assert set(scores["setting"]) == {"w_wm=0", "w_wm=0.5", "w_wm=1"}
    assert bool((np.abs(scores["alpha"] - 0.5) < 0.1).all())  # 2 epochs barely move it
    ids = [c["id"] for c in summary["claims"]]
    assert ids[:3] == [
        "alpha_rises_with_w_wm[IDMO+MO]",
        "mean_loss_rises_with_w_wm[IDMO+MO]",
        "worst_loss_falls_with_w_wm[IDMO+MO]",
    ]
    assert len(ids) == 6
    # eq. 3.17 at w_wm = 0 is the mean loss, at w_wm = 1 the worst loss.
    w0, w1 = scores["setting"] == "w_wm=0", scores["setting"] == "w_wm=1"
    np.testing.assert_allclose(scores["test_meta"][w0], scores["test_mean"][w0], rtol=1e-5)
    np.testing.assert_allclose(scores["test_meta"][w1], scores["test_worst"][w1], rtol=1e-5)
    assert bool((scores["test_nll_max"] >= scores["test_nll_mean"]).all())


def test_meta_longterm_smoke_on_tag_has_one_setting_per_agent(
    tmp_path: Path, contract_problems: Callable
) -> None:
    out = tmp_path / "run"
    args = ["meta-longterm", "--set", "data=tag", "--set", "n_transitions=400"]
    summary = _run_and_rebuild(args, out, contract_problems)
    scores = read_csv(out / "scores.csv")
    agents = ["adversary_0", "adversary_1", "adversary_2", "agent_0"]
    assert set(scores["setting"]) == {f"H={h} agent={a}" for h in (1, 10) for a in agents}
    assert len(scores["trial"]) == 4 * 2 * 4 * 2  # agents x settings x methods x trials
    assert np.isnan(scores["alpha"][scores["method"] == "Mean"]).all()
    ids = [c["id"] for c in summary["claims"]]
    assert len(ids) == 4 * 4
    assert "H10_spmo_below_idmo[agent_0]" in ids and "H10_alpha_above_half[adversary_2]" in ids
    assert "H10_idmo_alpha_above_half[adversary_1]" in ids
    assert all(
        "(Fig. 3.19)" in c["statement"] for c in summary["claims"] if "below_idmo" in c["id"]
    )


def test_interrupted_run_resumes_to_the_same_csvs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    exp = get_experiment("meta-weighted")
    overrides = ["epochs=2", "n_transitions=1500", "w_wm=0,1"]
    cfg = resolve_config(exp, "quick", trials=1, overrides=overrides)
    whole, part = tmp_path / "whole", tmp_path / "part"
    whole.mkdir()
    part.mkdir()
    exp.run(cfg, whole, False, False)

    original, calls = meta.run_method, []

    def ctrl_c_in_second_method(*args: object, **kwargs: object) -> list[list[object]]:
        # As if Ctrl-C came during the second method's first epoch.
        calls.append(args)
        return original(*args[:-1], [len(calls) == 2], **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(meta, "run_method", ctrl_c_in_second_method)
    with pytest.raises(StopRequested, match=r"stopped in SPMO\+MO after epoch 1 of 2$"):
        exp.run(cfg, part, False, False)
    assert (part / "epochs.csv").read_bytes() != (whole / "epochs.csv").read_bytes()
    monkeypatch.setattr(meta, "run_method", original)
    exp.run(cfg, part, False, True)
    for name in ("epochs.csv", "scores.csv"):
        assert (part / name).read_bytes() == (whole / name).read_bytes(), name


class _Killed(Exception):
    """Stands in for SIGKILL: the run ends at once, with no checkpoint of its own."""


@pytest.mark.parametrize("how", ["ctrl-c", "kill"])
def test_run_stopped_in_the_middle_of_a_method_resumes_to_the_same_csvs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, how: str
) -> None:
    # ctrl-c: the stop flag is set during epoch 2 of 4 of the second method (checkpoints every
    # epoch). kill: the run dies in epoch 4 of 4, after a checkpoint at epoch 2 and epoch 3's
    # rows, which the resumed run must drop and write again.
    exp = get_experiment("meta-weighted")
    every = 1 if how == "ctrl-c" else 2
    overrides = ["epochs=4", f"checkpoint_every={every}", "n_transitions=1500", "w_wm=0,1"]
    cfg = resolve_config(exp, "quick", trials=1, overrides=overrides)
    whole, part = tmp_path / "whole", tmp_path / "part"
    whole.mkdir()
    part.mkdir()
    exp.run(cfg, whole, False, False)

    flag = [False]
    built: list[ModelTrainer] = []

    class Interrupted(ModelTrainer):
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)  # type: ignore[arg-type]
            built.append(self)

        def run_epoch(self) -> EpochLog:
            if how == "kill" and len(built) == 2 and self.epochs_done == 3:
                raise _Killed
            log = super().run_epoch()
            if how == "ctrl-c" and len(built) == 2 and self.epochs_done == 2:
                flag[0] = True
            return log

    @contextmanager
    def fake_interrupt() -> Iterator[list[bool]]:
        yield flag

    with monkeypatch.context() as m:
        m.setattr(meta, "ModelTrainer", Interrupted)
        m.setattr(checkpoint, "stop_on_interrupt", fake_interrupt)
        with pytest.raises(_Killed if how == "kill" else StopRequested):
            exp.run(cfg, part, False, False)
    saved = checkpoint.read(part / checkpoint.CHECKPOINT)["state"]
    assert saved["units"] == 1 and saved["partial"]["epoch"] == 2
    assert (part / "epochs.csv").read_bytes() != (whole / "epochs.csv").read_bytes()
    if how == "kill":
        with open(part / "epochs.csv", "a") as f:
            f.write("IDMO+MO,w_wm=0,0,3,0.5")  # a row cut short by the kill
    exp.run(cfg, part, False, True)
    for name in ("epochs.csv", "scores.csv"):
        assert (part / name).read_bytes() == (whole / name).read_bytes(), name


def test_a_checkpoint_of_an_earlier_version_is_refused_and_nothing_changes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Its models trained their log-variance bounds; continued, the run would mix dynamics."""
    out = tmp_path / "run"

    @contextmanager
    def stop_at_once() -> Iterator[list[bool]]:
        yield [True]

    args = ["--set", "n_transitions=1500", "--set", "w_wm=0,1", "--trials", "1"]
    with monkeypatch.context() as m:
        m.setattr(checkpoint, "stop_on_interrupt", stop_at_once)
        assert main(["run", "meta-weighted", *args, "--no-progress", "--out", str(out)]) == 130
    path = out / checkpoint.CHECKPOINT
    saved = checkpoint.read(path)
    assert saved["state"]["log_var_bounds"] == "fixed"
    del saved["state"]["log_var_bounds"]
    torch.save(saved, path)  # as earlier versions wrote it: without a digest
    before = _files(out)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    assert "written by another version of bumarl" in capsys.readouterr().err
    assert _files(out) == before


def test_cli_errors_name_the_field(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["run", "meta-weighted", "--episodes", "3", "--out", str(tmp_path / "a")]) == 2
    assert "--episodes does not apply to meta-weighted" in capsys.readouterr().err
    assert main(["run", "meta-longterm", "--set", "data=moon"]) == 2
    assert "data='moon' is not allowed" in capsys.readouterr().err
    assert main(["run", "meta-longterm", "--set", "tag.loss=worst"]) == 2
    assert "tag.loss is set by each method" in capsys.readouterr().err
    if not torch.cuda.is_available():
        out = tmp_path / "b"
        assert main(["run", "meta-weighted", "--set", "device=cuda", "--out", str(out)]) == 2
        assert "device='cuda'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("name", "setting", "message"),
    [
        ("meta-weighted", "methods=", "methods is empty; allowed: one or more of 'IDMO+MO'"),
        ("meta-weighted", "w_wm=", "w_wm is empty; allowed: one or more values, each >= 0.0"),
        ("meta-longterm", "methods=", "methods is empty; allowed: one or more of 'SPMO+MO'"),
        ("meta-longterm", "horizons=", "horizons is empty; allowed: one or more values, each >= 1"),
        (
            "meta-longterm",
            "threads=1025",
            "threads=1025 is out of range; allowed: >= 1 and <= 1024",
        ),
    ],
)
def test_a_config_that_would_run_nothing_or_too_much_is_refused(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, name: str, setting: str, message: str
) -> None:
    out = tmp_path / "run"
    argv = ["run", name, "--set", "n_transitions=1500", setting, "--out", str(out)]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_huge_trials_is_refused_with_its_range_not_blamed_on_the_data(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    argv = ["run", "meta-weighted", "--trials", "99999999999999999999999", "--out", str(out)]
    assert main([*argv, "--set", "n_transitions=1500"]) == 2
    err = capsys.readouterr().err
    assert "trials=99999999999999999999999 is out of range; allowed: >= 1 and <= 100000" in err
    assert "split" not in err and not out.exists()


def test_the_check_blames_a_split_only_for_its_own_problems(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A split too short for a horizon is the data's problem; any other error of the
    meta-objective is not, and is not reported as one."""
    exp = get_experiment("meta-longterm")
    cfg = resolve_config(exp, "quick", overrides=["n_transitions=1500", "horizons=1000"])
    with pytest.raises(RunError, match=r"validation split .*no window of H=1000 fits"):
        exp.check(cfg)

    def broken(self: Any, cfg: Any, part: Any, device: Any) -> None:
        raise ValueError("not the data's fault")

    monkeypatch.setattr(type(exp), "objective", broken)
    cfg = resolve_config(exp, "quick", overrides=["n_transitions=1500"])
    with pytest.raises(ValueError, match="not the data's fault") as error:
        exp.check(cfg)
    assert not isinstance(error.value, RunError)


def test_alpha_curves_of_methods_without_alpha_draw_without_a_warning(tmp_path: Path) -> None:
    """Mean and Worst have no alpha: their panels are empty, with no legend to warn about."""
    from bumarl.analysis import figures_meta

    rows = [[m, "H=1", 0, e, math.nan, math.nan, 1, 2, 3, 0] for m in ("Mean",) for e in (0, 1)]
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, rows)
    with warnings.catch_warnings():  # here, not in a mark: also under pytest -p no:warnings
        warnings.simplefilter("error")
        figures_meta.alpha_curves(epochs, tmp_path / "alpha.png", panel="setting")
    assert (tmp_path / "alpha.png").is_file()


@pytest.mark.parametrize("n_settings", [5, 21])
def test_alpha_curves_name_many_settings_by_a_colour_bar(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, n_settings: int
) -> None:
    """The paper's 21 w_wm are named by a colour bar per panel (a legend of 21 covered the
    curves' ends); the quick preset's 5 by a legend."""
    from bumarl.analysis import figures_meta

    weights = np.linspace(0.0, 1.0, n_settings)
    rows = [_epoch_row(m, f"w_wm={w:g}", e) for m in MO_METHODS for w in weights for e in (0, 1)]
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, rows)
    drawn = []
    save = figures_meta._save
    monkeypatch.setattr(figures_meta, "_save", lambda fig, out: drawn.append(fig) or save(fig, out))
    figures_meta.alpha_curves(epochs, tmp_path / "alpha.png", panel="method")
    (fig,) = drawn
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    assert len(panels) == 2
    if n_settings > 8:
        assert len(bars) == 2 and all(ax.get_legend() is None for ax in panels)
        assert bars[0].get_ylabel() == "w_wm"
        assert [t.get_text() for t in bars[0].get_yticklabels()][::5] == ["0", "1"]
    else:
        assert bars == [] and all(len(ax.get_legend().texts) == 5 for ax in panels)


def test_the_final_epochs_label_names_each_methods_window_in_a_partial_run(tmp_path: Path) -> None:
    """A partial run's methods have reached different epochs: the label says so, instead of
    one count that only the first method's window has."""
    from bumarl.analysis import figures_meta

    def table(last_spmo: int) -> dict:
        rows = [
            _epoch_row(m, "w_wm=0", e)
            for m, last in (("IDMO+MO", 9), ("SPMO+MO", last_spmo))
            for e in range(last + 1)
        ]
        return _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, rows)

    assert figures_meta.final_label(table(9), 5) == "last 5 epochs"
    assert figures_meta.final_label(table(2), 5) == "last 3-5 epochs per method"
    assert figures_meta.final_label(table(0), 1) == "last 1 epoch"


def test_presets_resolve_and_paper_holds_tables_3_3_and_3_4() -> None:
    paper = resolve_config(get_experiment("meta-weighted"), "paper")
    assert (paper.trials, paper.epochs, len(paper.w_wm)) == (10, 200, 21)
    assert paper.compile and not resolve_config(get_experiment("meta-weighted"), "quick").compile
    assert paper.w_wm[1] == 0.05 and paper.w_wm[-1] == 1.0
    assert (paper.lunar.lr, paper.lunar.batch_size, paper.lunar.beta) == (1e-4, 64, 1e-4)
    assert (paper.tag.lr, paper.tag.batch_size, paper.tag.meta.lr) == (1e-5, 32, 1e-4)
    longterm = resolve_config(get_experiment("meta-longterm"), "paper")
    assert longterm.horizons == (1, 10) and longterm.methods == (
        "SPMO+MO",
        "IDMO+MO",
        "Mean",
        "Worst",
    )
    assert not longterm.compile
    for name in ("meta-weighted", "meta-longterm"):
        quick = resolve_config(get_experiment(name), "quick")
        assert quick.n_transitions is not None and quick.epochs < 200


@pytest.mark.parametrize("name", ["meta-weighted", "meta-longterm"])
def test_quick_preset_depends_on_the_data_and_explicit_values_win(name: str) -> None:
    exp = get_experiment(name)
    lunar = resolve_config(exp, "quick")
    tag = resolve_config(exp, "quick", more={"data": "tag"})
    assert (lunar.data, tag.data) == ("lunar", "tag")
    assert tag.n_transitions == 2_500 and lunar.n_transitions == 10_000
    assert tag.epochs == lunar.epochs
    same = resolve_config(exp, "quick", overrides=["data=tag"])
    assert same == tag
    mine = resolve_config(exp, "quick", more={"data": "tag"}, overrides=["n_transitions=4000"])
    assert mine.n_transitions == 4_000
    assert resolve_config(exp, "paper", more={"data": "tag"}).n_transitions is None


def test_cli_shortcuts_data_epochs_device_reach_the_config(capsys) -> None:
    argv = ["run", "meta-longterm", "--data", "nosuch", "--epochs", "2", "--no-progress"]
    assert main(argv) == 2
    assert "data='nosuch' is not allowed" in capsys.readouterr().err
    assert main(["run", "meta-longterm", "--epochs", "0"]) == 2
    assert "epochs=0 is out of range" in capsys.readouterr().err
    assert main(["run", "ball", "--data", "tag"]) == 2  # ball has no data set
    assert "--data does not apply to ball, whose config has no 'data' field" in (
        capsys.readouterr().err
    )


def _model(n_rows: int) -> GaussianDynamicsModel:
    torch.manual_seed(0)
    return GaussianDynamicsModel(3, 2, n_rows, hidden=(8,))


def _episodes(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(n, 3, generator=g),
        torch.rand(n, 2, generator=g),
        torch.randn(n, 3, generator=g),
    )


def test_per_setting_scores_each_row_with_its_own_objective() -> None:
    obs, act, _ = _episodes(60)
    win_obs, win_act = obs[:50].reshape(5, 10, 3), act[:45].reshape(5, 9, 2)
    objectives = [longterm_objective((win_obs, win_act), h) for h in (1, 4)]
    model, rows = _model(6), torch.arange(6) % 3  # 2 slots x 3 trials: settings [0, 0, 1]
    combined = per_setting(objectives, n_trials=2)(model, rows)
    each = [f(model, rows) for f in objectives]
    setting = rows // 2
    expected = torch.where(setting == 0, each[0], each[1])
    torch.testing.assert_close(combined, expected)


def test_nll_statistics_match_the_meta_objective() -> None:
    data = _episodes(50)
    model, rows = _model(2), torch.arange(2)
    stats = nll_statistics(data)(model, rows)
    nll = model.nll(*(t.expand(2, -1, -1) for t in data)).detach()
    torch.testing.assert_close(stats[:, 0], nll.mean(1))
    torch.testing.assert_close(stats[:, 1], nll.amax(1))
    for w, col in ((0.0, 2), (1.0, 3)):
        torch.testing.assert_close(stats[:, col], weighted_objective(data, w)(model, rows))


def _epoch_row(method: str, setting: str, epoch: int = 0) -> list:
    """An ``epochs.csv`` row of trial 0 with fixed values (alpha 0.5)."""
    return [method, setting, 0, epoch, 0.5, 0.5, 1, 2, 3, 0]


def _score_row(method: str, setting: str) -> list:
    """A ``scores.csv`` row of trial 0 with fixed values (alpha 0.5, test meta 3.0)."""
    return [method, setting, 0, 0.5, 1, 2, 3.0, 1, 2, 0, 1]


def _write(path: Path, columns: list[str], rows: list[list[object]]) -> dict:
    write_csv(path, columns, rows)
    return read_csv(path)


def test_weighted_claims_from_hand_made_csvs(tmp_path: Path) -> None:
    cfg = MetaWeightedConfig(trials=2, epochs=3, w_wm=(0.0, 0.25, 0.5, 0.75, 1.0), last_epochs=2)
    epoch_rows, score_rows = [], []
    for method, sign in (("IDMO+MO", 1.0), ("SPMO+MO", -1.0)):
        for w in cfg.w_wm:
            for trial in range(2):
                # SPMO+MO's trends run the wrong way; epoch 0 is outside the final two epochs.
                alpha = 0.5 + sign * 0.3 * (w - 0.5)
                for epoch in range(3):
                    a = 0.5 if epoch == 0 else alpha + 0.01 * trial
                    mean, worst = 1.0 + sign * w, 10.0 - sign * w
                    epoch_rows.append(
                        [method, f"w_wm={w:g}", trial, epoch, a, a, mean, worst, 0.0, 0.0]
                    )
                # The raw NLL's mean falls on the test split while the shifted L_mean rises.
                score_rows.append(
                    [method, f"w_wm={w:g}", trial, alpha, 2 - w, 20 + w, 0, 0, 0, 5 + w, 9 - w]
                )
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, epoch_rows)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, score_rows)
    claims = {c.id: c for c in weighted_claims(cfg, epochs, scores)}
    assert len(claims) == 6
    idmo = [
        claims[f"{k}[IDMO+MO]"]
        for k in (
            "alpha_rises_with_w_wm",
            "mean_loss_rises_with_w_wm",
            "worst_loss_falls_with_w_wm",
        )
    ]
    spmo = [
        claims[f"{k}[SPMO+MO]"]
        for k in (
            "alpha_rises_with_w_wm",
            "mean_loss_rises_with_w_wm",
            "worst_loss_falls_with_w_wm",
        )
    ]
    # alpha: rho (threshold 0.8); the losses: the one-sided exact p, 1/120 for 5 monotone
    # settings, and 1 for a trend the wrong way.
    assert [c.value for c in idmo] == pytest.approx([1.0, 1 / 120, 1 / 120])
    assert all(c.holds for c in idmo)
    assert [c.value for c in spmo] == pytest.approx([-1.0, 1.0, 1.0])
    assert not any(c.holds for c in spmo)
    assert "from 0.355 at w_wm=0 to 0.655 at w_wm=1" in idmo[0].statement
    assert "one-sided Spearman p = 0.00833" in idmo[0].statement
    assert "its last 2 epochs, 1-2" in idmo[0].statement
    # The test split's trends are stated beside the training split's: shifted and raw.
    assert "rho = -1.000 for the shifted L_mean and +1.000 for the raw NLL's mean" in (
        idmo[1].statement
    )
    assert "rho = +1.000 for the shifted L_worst and -1.000 for the raw NLL's max" in (
        idmo[2].statement
    )


def test_weighted_trends_over_three_settings_cannot_hold(tmp_path: Path) -> None:
    """A perfect rank order of 3 settings happens by chance in 1 of 6 pairings (p = 1/6), so
    neither the alpha trend (rho = 1 > 0.8) nor the loss trends hold."""
    cfg = MetaWeightedConfig(trials=1, epochs=1, w_wm=(0.0, 0.5, 1.0), last_epochs=1)
    epoch_rows = [
        [m, f"w_wm={w:g}", 0, 0, 0.4 + 0.2 * w, 0.4, 1 + w, 10 - w, 0, 0]
        for m in MO_METHODS
        for w in cfg.w_wm
    ]
    score_rows = [
        [m, f"w_wm={w:g}", 0, 0.4, 2 - w, 20 + w, 0, 0, 0, 0, 0]
        for m in MO_METHODS
        for w in cfg.w_wm
    ]
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, epoch_rows)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, score_rows)
    claims = weighted_claims(cfg, epochs, scores)
    assert len(claims) == 6 and not any(c.holds for c in claims)
    alpha = [c for c in claims if c.id.startswith("alpha")]
    assert all(c.value == pytest.approx(1.0) and "p = 0.167" in c.statement for c in alpha)
    assert all(c.value == pytest.approx(1 / 6) for c in claims if "loss" in c.id)


@pytest.mark.filterwarnings("error")
def test_weighted_trends_over_one_setting_are_not_evaluated(tmp_path: Path) -> None:
    cfg = MetaWeightedConfig(trials=1, epochs=1, w_wm=(0.5,), last_epochs=1)
    rows_e = [_epoch_row(m, "w_wm=0.5") for m in MO_METHODS]
    rows_s = [_score_row(m, "w_wm=0.5") for m in MO_METHODS]
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, rows_e)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, rows_s)
    claims = weighted_claims(cfg, epochs, scores)
    assert len(claims) == 6
    for c in claims:
        assert c.value is None and not c.holds, c.id
        assert "a trend needs at least 2 w_wm settings with values, and there is 1" in c.statement


@pytest.mark.filterwarnings("error")
def test_weighted_claims_of_a_partial_run(tmp_path: Path) -> None:
    """A partial run's report: a setting without rows yet is left out of the trends and their
    counts, and each method is taken at the last epochs it has reached, which the claims
    name."""
    cfg = MetaWeightedConfig(trials=1, epochs=3, w_wm=(0.0, 0.5, 1.0), last_epochs=2)
    epoch_rows, score_rows = [], []
    for method, settings, epochs in (
        ("IDMO+MO", (0.0, 0.5), range(3)),  # w_wm = 1 not reached
        ("SPMO+MO", (0.0, 0.5, 1.0), range(1)),  # stopped after its first epoch
    ):
        for w in settings:
            for epoch in epochs:
                a = 0.4 + 0.2 * w
                epoch_rows.append([method, f"w_wm={w:g}", 0, epoch, a, a, 1 + w, 10 - w, 0, 0])
            if method == "IDMO+MO":
                score_rows.append([method, f"w_wm={w:g}", 0, a, 2 - w, 20 + w, 0, 0, 0, 0, 0])
    epochs_table = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, epoch_rows)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, score_rows)
    claims = {c.id: c for c in weighted_claims(cfg, epochs_table, scores)}
    alpha = claims["alpha_rises_with_w_wm[IDMO+MO]"]
    assert "from 0.400 at w_wm=0 to 0.500 at w_wm=0.5" in alpha.statement
    rule = "(holds if rho > 0.8 and its one-sided p < 0.05)"
    assert alpha.statistic.endswith(f"over 2 settings {rule}")
    assert claims["mean_loss_rises_with_w_wm[IDMO+MO]"].statistic.endswith("over 2 settings")
    assert "its last 2 epochs, 1-2" in alpha.statement
    spmo = claims["alpha_rises_with_w_wm[SPMO+MO]"]
    assert spmo.value == pytest.approx(1.0) and "its last 1 epoch, 0-0" in spmo.statement
    assert spmo.statistic.endswith(f"over 3 settings {rule}")


def test_a_partial_tag_run_takes_each_agent_at_its_own_epochs(tmp_path: Path) -> None:
    """The units run agent by agent: in a partial report adversary_1 may lag adversary_0 (and
    lack a method); each is taken at the last epochs it has reached, and the agents not begun
    have their claims stated as not evaluated."""
    cfg = MetaWeightedConfig(
        data="tag", trials=1, epochs=5, w_wm=(0.0, 0.25, 0.5, 0.75, 1.0), last_epochs=2
    )
    a0, a1 = "adversary_0", "adversary_1"
    epoch_rows = []
    for agent, method, epochs in (
        (a0, "IDMO+MO", range(5)),
        (a0, "SPMO+MO", range(5)),
        (a1, "IDMO+MO", range(3)),  # stopped after its third epoch; no SPMO+MO yet
    ):
        for w in cfg.w_wm:
            for epoch in epochs:
                a = 0.4 + 0.2 * w
                row = [method, f"w_wm={w:g} agent={agent}", 0, epoch, a, a, 1 + w, 10 - w, 0, 0]
                epoch_rows.append(row)
    epochs_table = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, epoch_rows)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, [])
    claims = {c.id: c for c in weighted_claims(cfg, epochs_table, scores)}
    assert "its last 2 epochs, 3-4" in claims[f"alpha_rises_with_w_wm[IDMO+MO, {a0}]"].statement
    lagging = claims[f"alpha_rises_with_w_wm[IDMO+MO, {a1}]"]
    assert "its last 2 epochs, 1-2" in lagging.statement and lagging.holds
    assert claims[f"mean_loss_rises_with_w_wm[IDMO+MO, {a1}]"].holds  # p = 1/120
    missing = claims[f"alpha_rises_with_w_wm[SPMO+MO, {a1}]"]
    assert f"not evaluated: the run has not reached SPMO+MO for agent {a1} yet" in (
        missing.statement
    )
    assert len(claims) == 4 * 2 * 3  # every agent's, method's and trend's
    for agent in ("adversary_2", "agent_0"):
        for method in ("IDMO+MO", "SPMO+MO"):
            claim = claims[f"worst_loss_falls_with_w_wm[{method}, {agent}]"]
            assert f"not reached {method} for agent {agent} yet" in claim.statement


def test_longterm_claims_from_hand_made_csvs(tmp_path: Path) -> None:
    cfg = MetaLongtermConfig(data="tag", trials=4, epochs=2, last_epochs=1)
    agents = ("adversary_0", "agent_0")
    meta = {"SPMO+MO": 1.0, "IDMO+MO": 2.0, "Mean": 1.05, "Worst": 1.5}
    epoch_rows, score_rows = [], []
    for agent in agents:
        for method, level in meta.items():
            for h in cfg.horizons:
                setting = f"H={h} agent={agent}"
                for trial in range(4):
                    # adversary_0's final E[alpha] clearly above 0.5, agent_0's barely;
                    # IDMO+MO's by another margin than SPMO+MO's, so each claim reads its own
                    above = 0.3 if agent == "adversary_0" else 0.001
                    above *= 2 / 3 if method == "IDMO+MO" else 1
                    alpha = (
                        0.5 + above + 0.01 * (trial - 1.5) if method.endswith("+MO") else math.nan
                    )
                    for epoch in range(2):
                        a = 0.5 if epoch == 0 else alpha
                        epoch_rows.append([method, setting, trial, epoch, a, a, 1, 2, 3, 0])
                    score = level + 0.1 * trial * (h == 10)
                    score_rows.append([method, setting, trial, alpha, 1, 2, score, 1, 2, 0, 1])
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, epoch_rows)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, score_rows)
    claims = {c.id: c for c in longterm_claims(cfg, epochs, scores)}
    # Every agent of tag's (adversary_1 and _2 have no rows: their claims are not evaluated)
    assert sorted(claims) == sorted(
        f"H10_{k}[{a}]"
        for k in ("spmo_below_idmo", "spmo_below_mean", "alpha_above_half", "idmo_alpha_above_half")
        for a in ("adversary_0", "adversary_1", "adversary_2", "agent_0")
    )
    assert claims["H10_spmo_below_mean[adversary_2]"].statistic == "not evaluated"
    below_idmo = claims["H10_spmo_below_idmo[agent_0]"]
    assert below_idmo.holds and below_idmo.value < 1e-4  # 1.15 vs 2.15, equal spread
    below_mean = claims["H10_spmo_below_mean[agent_0]"]
    assert not below_mean.holds and below_mean.value > 0.05  # 1.15 vs 1.20 over 4 trials
    # One-sided one-sample t-test against 0.5 over the 4 trials (sd 0.0129): t = 46.5 and
    # t = 0.155.
    sd = math.sqrt(sum((0.01 * (k - 1.5)) ** 2 for k in range(4)) / 3)
    alpha = claims["H10_alpha_above_half[adversary_0]"]
    assert alpha.value == pytest.approx(st.t.sf(0.3 / (sd / 2), 3)) and alpha.holds
    assert "trial mean 0.800" in alpha.statement and "its starting value" in alpha.statement
    barely = claims["H10_alpha_above_half[agent_0]"]
    assert barely.value == pytest.approx(st.t.sf(0.001 / (sd / 2), 3)) and not barely.holds
    idmo = claims["H10_idmo_alpha_above_half[adversary_0]"]
    assert idmo.value == pytest.approx(st.t.sf(0.2 / (sd / 2), 3)) and idmo.holds
    assert "trial mean 0.700" in idmo.statement
    assert idmo.statement.startswith("H = 10, agent adversary_0: IDMO+MO's final E[alpha]")


def test_longterm_statements_show_the_sample_that_was_tested(tmp_path: Path) -> None:
    """An empty cell (NaN) is dropped by the tests; the statement's means and count must
    describe the same trials (they printed nan next to a p that held)."""
    cfg = MetaLongtermConfig(trials=4, epochs=1, horizons=(10,), methods=("SPMO+MO", "IDMO+MO"))
    epoch_rows, score_rows = [], []
    for method, level in (("SPMO+MO", 1.0), ("IDMO+MO", 2.0)):
        for trial in range(4):
            alpha = math.nan if (method, trial) == ("SPMO+MO", 0) else 0.8 + 0.01 * trial
            epoch_rows.append([method, "H=10", trial, 0, alpha, alpha, 1, 2, 3, 0])
            meta = math.nan if (method, trial) == ("SPMO+MO", 1) else level + 0.1 * trial
            score_rows.append([method, "H=10", trial, alpha, 1, 2, meta, 1, 2, 0, 1])
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, epoch_rows)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, score_rows)
    claims = {c.id: c for c in longterm_claims(cfg, epochs, scores)}
    below = claims["H10_spmo_below_idmo"]
    assert f"3.18, {(1.0 + 1.2 + 1.3) / 3:.4g}) is below IDMO+MO's (2.15)" in below.statement
    alpha = claims["H10_alpha_above_half"]
    assert "trial mean 0.820" in alpha.statement and "over 3 trials" in alpha.statistic


def test_a_loss_trend_counts_an_infinite_setting_as_spearman_ranks_it(tmp_path: Path) -> None:
    cfg = MetaWeightedConfig(trials=1, epochs=1, w_wm=(0.0, 0.5, 1.0), methods=("IDMO+MO",))
    rows = [
        ["IDMO+MO", f"w_wm={w:g}", 0, 0, 0.5, 0.5, loss, 1.0, 0, 0]
        for w, loss in zip(cfg.w_wm, (1.0, 2.0, math.inf), strict=True)
    ]
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, rows)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, [])
    claims = {c.id: c for c in weighted_claims(cfg, epochs, scores)}
    assert "over 3 settings" in claims["mean_loss_rises_with_w_wm[IDMO+MO]"].statistic


def test_claims_of_methods_a_run_lacks_are_stated_as_not_evaluated(tmp_path: Path) -> None:
    """Every run states its claims: one without the methods a claim compares lists it with no
    value and ``holds`` False (the results contract needs at least one claim)."""
    rows_e = [_epoch_row(m, "H=10", e) for m in ("Mean", "Worst") for e in (0, 1)]
    rows_s = [_score_row(m, "H=10") for m in ("Mean", "Worst")]
    epochs = _write(tmp_path / "epochs.csv", EPOCH_COLUMNS, rows_e)
    scores = _write(tmp_path / "scores.csv", SCORE_COLUMNS, rows_s)
    cfg = MetaLongtermConfig(trials=1, epochs=2, horizons=(10,), methods=("Mean", "Worst"))
    claims = longterm_claims(cfg, epochs, scores)
    assert [c.id for c in claims] == [
        "H10_spmo_below_idmo",
        "H10_spmo_below_mean",
        "H10_alpha_above_half",
        "H10_idmo_alpha_above_half",
    ]
    assert all(c.value is None and not c.holds for c in claims)
    assert all("not evaluated: the run has no SPMO+MO" in c.statement for c in claims[:3])
    assert "not evaluated: the run has no IDMO+MO" in claims[3].statement
    # A partial run in SPMO+MO: its epochs so far, no scores yet; IDMO+MO not begun.
    partial = MetaLongtermConfig(trials=1, epochs=2, horizons=(10,))
    rows_p = [*rows_e, _epoch_row("SPMO+MO", "H=10")]
    epochs_p = _write(tmp_path / "epochs_p.csv", EPOCH_COLUMNS, rows_p)
    claims = {c.id: c.statement for c in longterm_claims(partial, epochs_p, scores)}
    assert "the run has not finished SPMO+MO yet" in claims["H10_alpha_above_half"]
    assert "the run has not finished SPMO+MO yet" in claims["H10_spmo_below_mean"]
    assert "the run has not reached IDMO+MO yet" in claims["H10_idmo_alpha_above_half"]
    weighted = MetaWeightedConfig(trials=1, epochs=2, w_wm=(0.0,), methods=("Mean", "Worst"))
    rows_w = [_epoch_row(m, "w_wm=0", e) for m in ("Mean", "Worst") for e in (0, 1)]
    epochs_w = _write(tmp_path / "epochs_w.csv", EPOCH_COLUMNS, rows_w)
    claims = weighted_claims(weighted, epochs_w, scores)
    assert len(claims) == 6 and not any(c.holds for c in claims)
    assert {c.id.split("[")[1] for c in claims} == {"IDMO+MO]", "SPMO+MO]"}


def test_same_seed_same_bytes_different_seed_different(tmp_path: Path) -> None:
    exp = get_experiment("meta-longterm")
    overrides = ["epochs=2", "n_transitions=1500", "horizons=1", "methods=SPMO+MO,Mean"]
    runs = {}
    for name, seed in [("a", 0), ("b", 0), ("c", 1)]:
        cfg = resolve_config(exp, "quick", trials=1, seed=seed, overrides=overrides)
        (tmp_path / name).mkdir()
        exp.run(cfg, tmp_path / name, False, False)
        runs[name] = [(tmp_path / name / f).read_bytes() for f in ("epochs.csv", "scores.csv")]
    assert runs["a"] == runs["b"]
    assert runs["a"][0] != runs["c"][0]


def test_cuda_without_a_gpu_is_refused_before_anything_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    out = tmp_path / "never"
    assert main(["run", "meta-weighted", "--set", "device=cuda", "--out", str(out)]) == 2
    assert "device='cuda' but torch finds no GPU" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--set", "data=tag", "--set", "n_transitions=400", "--set", "horizons=1,30"],
            "adversary_0's validation split (100 transitions): no window of H=30 fits in its 4 "
            "episode(s) (the longest has 25 transitions): lower the horizons or raise "
            "n_transitions",
        ),
        (
            ["--set", "data=tag", "--set", "n_transitions=75"],
            "adversary_0's training split holds 25 transitions, fewer than one minibatch "
            "(tag.batch_size=32)",
        ),
        (
            ["--set", "n_transitions=1000", "--set", "lunar.batch_size=100000"],
            "lander's training split holds 527 transitions, fewer than one minibatch "
            "(lunar.batch_size=100000)",
        ),
        # The cut last episode is the whole test split: found before training, not after it.
        (["--set", "n_transitions=641"], "lander's test split (5 transitions): no window of H=10"),
    ],
)
def test_data_too_small_for_the_run_exits_2_before_writing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "never"
    assert main(["run", "meta-longterm", *args, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_run_method_trains_on_train_selects_on_val_and_scores_on_test(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each stage of a method sees its own split: the models (and their normaliser) are fitted
    on the training split, the meta-objective that learns alpha is the validation split's, and
    ``test_*`` / ``train_*`` are scored on the test / training split."""
    overrides = ["epochs=1", "trials=1", "n_transitions=1500"]
    cfg = resolve_config(get_experiment("meta-longterm"), "quick", overrides=overrides)
    split = meta.load_agents(cfg)["lander"]
    seen: dict[str, list[int]] = {"objective": [], "trained": [], "scored": []}

    def make_objective(part, device):
        seen["objective"].append(id(part))
        return longterm_objective(meta._windows(part, 1, device), 1)

    real_trainer, real_stats = meta.ModelTrainer, meta.nll_statistics

    def trainer(train_data, *args, **kwargs):
        seen["trained"].append(len(train_data[0]))
        return real_trainer(train_data, *args, **kwargs)

    def statistics(data):
        seen["scored"].append(len(data[0]))
        return real_stats(data)

    monkeypatch.setattr(meta, "ModelTrainer", trainer)
    monkeypatch.setattr(meta, "nll_statistics", statistics)
    rows: list[list] = []  # a list has the epochs.csv appender's one method run_method uses
    meta.run_method(cfg, "SPMO+MO", split, ["H=1"], make_objective, 0, rows)  # type: ignore[arg-type]
    assert len(rows) == 1  # one model, one epoch
    assert seen["objective"] == [id(split.val), id(split.test)]
    assert seen["trained"] == [len(split.train)]
    assert seen["scored"] == [len(split.test), len(split.train)]
    assert len({len(split.train), len(split.val), len(split.test)}) == 3  # the checks can tell


@pytest.mark.parametrize(
    ("diverged", "what"), [("val", "validation meta-objective"), ("test", "test score")]
)
def test_a_model_whose_score_overflowed_fails_the_method_before_its_row_is_written(
    diverged: str, what: str
) -> None:
    """The results contract holds no infinities: a +inf score (a diverged rollout) stops the
    method with a message naming the model, and its row is not written."""
    overrides = ["epochs=1", "trials=2", "n_transitions=1500"]
    cfg = resolve_config(get_experiment("meta-longterm"), "quick", overrides=overrides)
    split = meta.load_agents(cfg)["lander"]

    def make_objective(part, device):
        objective = longterm_objective(meta._windows(part, 1, device), 1)
        if part is not getattr(split, diverged):
            return objective
        return lambda model, rows: objective(model, rows).index_fill(0, torch.tensor([1]), math.inf)

    rows: list[list] = []
    with pytest.raises(ValueError, match=rf"^Mean, H=1, trial 1: the {what} is not finite"):
        meta.run_method(cfg, "Mean", split, ["H=1"], make_objective, 0, rows)  # type: ignore[arg-type]
    assert len(rows) == (0 if diverged == "val" else 2)
