"""``bumarl report`` refuses CSV rows that the run's config cannot have written.

Tiny real runs through the command line; copies of their CSVs are damaged one way at a time
(an id beyond the config's range, a label it does not define, a repeated row, a renamed
column, a value beyond its range). Each report must exit 2 with one line naming the file, the
line, the column, the value and what is allowed, and leave the folder as it was; the untouched
runs and partial runs (rows cut at a row boundary) still report.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from tests.conftest import files as _files

from bumarl.cli import main
from bumarl.experiments.base import INCOMPLETE

BALL = [
    "--trials", "2", "--episodes", "3", "--no-progress",
    "--set", "compile=false", "env.max_steps=20", "threads=1",
    "shaper.predictor.reservoir.n_res=30", "learner.reservoir.n_res=30",
]  # fmt: skip
META = [
    "--trials", "2", "--no-progress", "--set", "epochs=2", "last_epochs=1", "threads=1",
]  # fmt: skip


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Path]]:
    """Finished tiny runs: ball; meta-longterm on lunar; meta-weighted on tag (its settings
    carry ``agent=NAME``)."""
    root = tmp_path_factory.mktemp("runs")
    with pytest.MonkeyPatch.context() as m:
        m.setenv("BUMARL_CACHE", str(root / "cache"))  # the data sets, not in the user's cache
        folders = {}
        for name, argv in (
            ("ball", ["ball", *BALL]),
            ("longterm", ["meta-longterm", *META, "--set", "n_transitions=1500"]),
            ("weighted-tag", ["meta-weighted", *META, "--set", "data=tag", "n_transitions=400"]),
        ):
            folders[name] = root / name
            extra = ["--set", "w_wm=0,1"] if name == "weighted-tag" else []
            assert main(["run", *argv, *extra, "--out", str(folders[name])]) == 0
        yield folders


def _copy(runs: dict[str, Path], name: str, tmp_path: Path) -> Path:
    out = tmp_path / name
    shutil.copytree(runs[name], out)
    return out


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def _set_cell(path: Path, line: int, column: str, value: str) -> None:
    """Line ``line`` (1 = the header) of ``path`` with ``column``'s cell replaced."""
    lines = _lines(path)
    header = lines[0].rstrip("\n").split(",")
    cells = lines[line - 1].rstrip("\n").split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells) + "\n"
    path.write_text("".join(lines))


def _first_line(path: Path, label: str) -> int:
    """The line of the first row whose first cell is ``label``."""
    return 1 + next(i for i, row in enumerate(_lines(path)) if row.startswith(label + ","))


def _append(path: Path, row: str) -> int:
    """Append ``row``; returns its line."""
    with open(path, "a") as f:
        f.write(row + "\n")
    return len(_lines(path))


def _refused(out: Path, capsys: pytest.CaptureFixture[str], *expected: str) -> None:
    """``bumarl report out`` exits 2 with one line holding every ``expected`` text, and the
    folder (summary, report, figures, CSVs) is byte for byte as before."""
    before = _files(out)
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. numpy's "Mean of empty slice" on a bad setting
        assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bumarl: error: ") and err.count("\n") == 1, err
    assert not err.rstrip().endswith(" ..."), err  # not cut short
    for text in expected:
        assert text in err, (text, err)
    assert _files(out) == before


Damage = Callable[[Path], tuple[str, ...]]
"""Damages the run folder; returns the texts the error must hold."""


def _cell(name: str, line: int, column: str, value: str, allowed: str) -> Damage:
    def damage(out: Path) -> tuple[str, ...]:
        _set_cell(out / name, line, column, value)
        shown = f"'{value}'" if value else "an empty cell"
        return (f"{name} line {line}, column '{column}': {shown} is not allowed", allowed)

    return damage


def _appended(name: str, row: str, column: str, value: str, allowed: str) -> Damage:
    def damage(out: Path) -> tuple[str, ...]:
        line = _append(out / name, row)
        return (f"{name} line {line}, column '{column}': '{value}' is not allowed", allowed)

    return damage


def _repeated(name: str, line: int, key: str) -> Damage:
    def damage(out: Path) -> tuple[str, ...]:
        last = _append(out / name, _lines(out / name)[line - 1].rstrip("\n"))
        return (f"{name} line {last}, columns ({key}): (", f") repeats line {line}; allowed: one")

    return damage


def _renamed(name: str, column: str) -> Damage:
    def damage(out: Path) -> tuple[str, ...]:
        _set_cell(out / name, 1, column, column + "_x")
        return (
            f"{name} line 1 (the header), column '{column}': missing; required: ",
            f"; it has '{column}_x', which no run writes",
        )

    return damage


def _rows_missing(name: str, why: str) -> Damage:
    """A finished run's CSV cut by three rows at a row boundary: without the mark of an
    unfinished run, a report of the rest would read as the finished run's."""

    def damage(out: Path) -> tuple[str, ...]:
        lines = _lines(out / name)
        (out / name).write_text("".join(lines[:-3]))
        return (
            f"{name} holds {len(lines) - 4} rows, but the finished run of its config.yaml wrote "
            f"{len(lines) - 1} ({why}): rows are missing",
        )

    return damage


def _one_condition(out: Path) -> tuple[str, ...]:
    config = (out / "config.yaml").read_text()
    assert "conditions:\n- interests\n- no-interests\n" in config
    (out / "config.yaml").write_text(config.replace("- no-interests\n", "", 1))
    line = _first_line(out / "episodes.csv", "no-interests")
    return (
        f"episodes.csv line {line}, column 'condition': 'no-interests' is not allowed",
        "allowed: 'interests' (conditions in config.yaml)",
    )


TRIALS = "allowed: integers 0 to 1 (trials: 2 in config.yaml)"
AGENTS = "allowed: integers 0 to 3 (the ball game's 4 agents)"
ZETA = "allowed: numbers from -1 to 1 (a correlation)"
BALL_DAMAGE: dict[str, Damage] = {
    "episode-9999": _appended(
        "episodes.csv",
        "interests,0,9999,0,1,100,0,2,0",
        "episode",
        "9999",
        "allowed: integers 0 to 2 (episodes: 3 in config.yaml)",
    ),
    "agent-9": _cell("episodes.csv", 3, "agent", "9", AGENTS),
    "trial-7": _cell("episodes.csv", 4, "trial", "7", TRIALS),
    "trial-minus-1": _cell("episodes.csv", 2, "trial", "-1", TRIALS),
    "trial-half": _cell("interests.csv", 5, "trial", "0.5", TRIALS),
    "trial-empty": _cell("episodes.csv", 6, "trial", "", TRIALS),
    "observer-4": _cell("interests.csv", 7, "observer", "4", AGENTS),
    "target-minus-1": _cell("interests.csv", 8, "target", "-1", AGENTS),
    "zeta-1.5": _cell("interests.csv", 9, "zeta", "1.5", ZETA),
    "zeta-empty": _cell("interests.csv", 10, "zeta", "", ZETA),
    "steps-21": _cell("episodes.csv", 5, "steps", "21", "integers 0 to 20 (env.max_steps: 20 in"),
    "scale-negative": _cell(
        "episodes.csv", 7, "policy_scale", "-3", "numbers from 0 to inf (a policy's"
    ),
    "scale-empty": _cell("episodes.csv", 7, "policy_scale", "", ", or an empty cell where steps"),
    "episode-repeated": _repeated("episodes.csv", 2, "condition, trial, episode, agent"),
    "interest-repeated": _repeated(
        "interests.csv", 20, "condition, trial, episode, observer, target"
    ),
    "return-renamed": _renamed("episodes.csv", "return"),
    "zeta-renamed": _renamed("interests.csv", "zeta"),
    "condition-not-in-config": _one_condition,
    "episodes-missing": _rows_missing("episodes.csv", "conditions x trials x episodes x 4 agents"),
    "interests-missing": _rows_missing(
        "interests.csv", "conditions x trials x episodes x 16 (observer, target) pairs"
    ),
}


WEIGHT = "allowed: numbers from 0 to 1 (a weight), or an empty cell for Mean and Worst"
LONGTERM_DAMAGE: dict[str, Damage] = {
    "setting-H99": _appended(
        "scores.csv",
        "Mean,H=99,0,,1,1,1,1,1,1,1",
        "setting",
        "H=99",
        "allowed: 'H=1', 'H=10' (horizons in config.yaml)",
    ),
    "setting-bogus": _cell(
        "scores.csv", 3, "setting", "bogus", "allowed: 'H=1', 'H=10' (horizons in"
    ),
    "trial-2": _cell("epochs.csv", 3, "trial", "2", TRIALS),
    "trial-half": _cell("scores.csv", 2, "trial", "0.5", TRIALS),
    "epoch-2": _cell(
        "epochs.csv", 4, "epoch", "2", "allowed: integers 0 to 1 (epochs: 2 in config"
    ),
    "epoch-minus-1": _cell("epochs.csv", 4, "epoch", "-1", "integers 0 to 1"),
    "alpha-1.5": _cell("epochs.csv", 2, "alpha_mean", "1.5", WEIGHT),
    "alpha-sample-empty": _cell("epochs.csv", 2, "alpha_sample", "", WEIGHT),
    "alpha-minus": _cell("scores.csv", 2, "alpha", "-0.1", WEIGHT),
    "epoch-repeated": _repeated("epochs.csv", 3, "method, setting, trial, epoch"),
    "score-repeated": _repeated("scores.csv", 4, "method, setting, trial"),
    "test-meta-renamed": _renamed("scores.csv", "test_meta"),
    "epoch-renamed": _renamed("epochs.csv", "epoch"),
    "epochs-missing": _rows_missing("epochs.csv", "methods x settings x trials x epochs"),
}


AGENT_RULE = (
    "allowed: 'w_wm=X agent=A', X in 0, 1 (w_wm in config.yaml), A in adversary_0, "
    "adversary_1, adversary_2, agent_0 (tag's agents)"
)
WEIGHTED_DAMAGE: dict[str, Damage] = {
    "unknown-agent": _cell("epochs.csv", 3, "setting", "w_wm=0 agent=zz", AGENT_RULE),
    "no-agent": _cell("scores.csv", 2, "setting", "w_wm=0", AGENT_RULE),
    "w_wm-not-in-config": _cell("scores.csv", 3, "setting", "w_wm=0.5 agent=agent_0", AGENT_RULE),
    "method-not-in-config": _cell(
        "epochs.csv", 2, "method", "Mean", "allowed: 'IDMO+MO', 'SPMO+MO' (methods in config.yaml)"
    ),
    "nll-renamed": _renamed("scores.csv", "test_nll_max"),  # the weighted claims read it
    "scores-missing": _rows_missing("scores.csv", "methods x settings x trials"),
}


DAMAGE = [
    (run, key, damage)
    for run, table in (
        ("ball", BALL_DAMAGE),
        ("longterm", LONGTERM_DAMAGE),
        ("weighted-tag", WEIGHTED_DAMAGE),
    )
    for key, damage in table.items()
]


@pytest.mark.parametrize(
    ("run", "damage"), [d[::2] for d in DAMAGE], ids=[f"{run}-{key}" for run, key, _ in DAMAGE]
)
def test_rows_the_config_cannot_have_written_are_refused(
    runs: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run: str,
    damage: Damage,
) -> None:
    out = _copy(runs, run, tmp_path)
    expected = damage(out)
    _refused(out, capsys, str(out / expected[0].split()[0]), *expected)


def test_mean_and_worst_may_leave_alpha_empty_but_not_the_meta_methods(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _copy(runs, "longterm", tmp_path)
    mean = _first_line(out / "scores.csv", "Mean")
    assert _lines(out / "scores.csv")[mean - 1].split(",")[3] == ""  # as the run writes it
    assert main(["report", str(out)]) == 0
    spmo = _first_line(out / "scores.csv", "SPMO+MO")
    _set_cell(out / "scores.csv", spmo, "alpha", "")
    _refused(out, capsys, f"scores.csv line {spmo}, column 'alpha': an empty cell", WEIGHT)


@pytest.mark.parametrize("name", ["ball", "longterm", "weighted-tag"])
def test_an_untouched_run_still_reports_the_same_claims(
    runs: dict[str, Path], tmp_path: Path, name: str
) -> None:
    out = _copy(runs, name, tmp_path)
    claims = json.loads((out / "summary.json").read_text())["claims"]
    assert main(["report", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["claims"] == claims


PARTIAL = {
    # 2 conditions x 2 trials x 4 agents = 16 episode rows (x 4 targets in interests) per
    # episode: two episodes and part of the third, one episode and part of the second.
    "ball": {"episodes.csv": 1 + 2 * 16 + 5, "interests.csv": 1 + 64 + 10},
    # Per (method) unit, 2 horizons x 2 trials x 2 epochs rows of epochs.csv and 4 of
    # scores.csv: the first unit and the first epoch of the second.
    "longterm": {"epochs.csv": 1 + 8 + 4, "scores.csv": 1 + 4},
    # 4 agents x 2 methods units, 2 w_wm x 2 trials x 2 epochs rows each: three units in all.
    "weighted-tag": {"epochs.csv": 1 + 3 * 8 + 2, "scores.csv": 1 + 3 * 4},
}


@pytest.mark.parametrize("name", list(PARTIAL))
def test_an_unfinished_runs_last_row_not_yet_written_whole_is_left_out(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    """Reported while its run is still writing (or stopped mid-write): the rows so far count,
    the last one, without its line end yet, does not. A finished run's cut row is refused."""
    out = _copy(runs, name, tmp_path)
    for csv, keep in PARTIAL[name].items():
        lines = _lines(out / csv)
        (out / csv).write_text("".join(lines[:keep]) + lines[keep][: len(lines[keep]) // 2])
    (out / INCOMPLETE).touch()
    assert main(["report", str(out)]) == 0
    claims = json.loads((out / "summary.json").read_text())["claims"]
    whole = _copy(runs, name, tmp_path / "whole")
    for csv, keep in PARTIAL[name].items():
        (whole / csv).write_text("".join(_lines(whole / csv)[:keep]))
    (whole / INCOMPLETE).touch()  # what a killed run leaves: a partial run, cut at a row boundary
    assert main(["report", str(whole)]) == 0
    assert "(partial)" in (whole / "report.md").read_text()
    assert json.loads((whole / "summary.json").read_text())["claims"] == claims
    (out / INCOMPLETE).unlink()  # finished: every row must be whole
    capsys.readouterr()
    assert main(["report", str(out)]) == 2
    assert "cells, header has" in capsys.readouterr().err


def test_a_report_waits_for_the_one_being_written_and_the_runs_own_holds_the_folder(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``bumarl report`` during a run's own report stage moved that report's files aside (the
    run then failed) or wrote a partial report over it: both hold the folder in turn."""
    import fcntl
    import threading

    from bumarl.experiments import base, checkpoint

    out = _copy(runs, "ball", tmp_path)
    started, done = threading.Event(), threading.Event()
    restore = base._restore_interrupted_report
    monkeypatch.setattr(
        base, "_restore_interrupted_report", lambda out: (started.set(), restore(out))
    )
    with checkpoint.one_at_a_time(out):
        worker = threading.Thread(target=lambda: (base.report(out), done.set()))
        worker.start()
        assert not started.wait(0.5)  # blocked while another report is being written
    worker.join(30)
    assert done.is_set() and (out / "summary.json").is_file()

    held: list[bool] = []

    def finish(out: Path, *args: object, **kwargs: object) -> Path:
        fd = os.open(out, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held.append(False)
        except BlockingIOError:
            held.append(True)
        finally:
            os.close(fd)
        return out / "report.md"

    monkeypatch.setattr(base, "finish", finish)
    fresh = tmp_path / "fresh"
    assert main(["run", "ball", *BALL, "--out", str(fresh)]) == 0
    assert held == [True] and not (fresh / INCOMPLETE).exists()
