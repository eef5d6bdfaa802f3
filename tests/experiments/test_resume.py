"""Checkpoints: a run killed at a random moment and resumed writes the same bytes."""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bumarl.cli import main

TINY = [
    "--trials",
    "2",
    "--episodes",
    "8",
    "--no-progress",
    "--set",
    "env.max_steps=20",
    "--set",
    "shaper.predictor.reservoir.n_res=30",
    "--set",
    "learner.reservoir.n_res=30",
    "--set",
    "checkpoint_every=2",
    "--set",
    "threads=1",
    "--set",
    "compile=false",  # compiling would take longer than these runs
]
CSVS = ("episodes.csv", "interests.csv")


def _bumarl(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bumarl.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _rows(path: Path) -> int:
    return path.read_text().count("\n") if path.is_file() else 0


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main(["run", "ball", *TINY, "--out", str(out)]) == 0
    return out


def _wait_for_rows(proc: subprocess.Popen, path: Path, rows: int, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while _rows(path) < rows and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)


def test_sigkill_at_a_random_moment_then_resume_gives_identical_csvs(reference, tmp_path):
    rng = random.Random(os.getpid())
    out = tmp_path / "run"
    proc = _bumarl("run", "ball", *TINY, "--out", str(out))
    # Kill somewhere between the second and the penultimate episode, mid-episode or mid-write.
    _wait_for_rows(proc, out / "episodes.csv", 1 + 2 * 4 * rng.randint(1, 5))
    time.sleep(rng.uniform(0, 0.2))
    killed = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if not killed:
        pytest.skip("the run finished before it could be killed")
    assert not (out / "summary.json").exists()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    for name in CSVS:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert not (out / "checkpoint.pt").exists()


def test_ctrl_c_saves_a_checkpoint_and_resume_finishes(reference, tmp_path):
    out = tmp_path / "run"
    proc = _bumarl("run", "ball", *TINY, "--out", str(out))
    _wait_for_rows(proc, out / "episodes.csv", 1 + 2 * 4 * 3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the run finished before the interrupt arrived")
    assert proc.returncode == 130, err
    assert (out / "checkpoint.pt").is_file()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    for name in CSVS:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name


def test_resume_errors(reference, tmp_path, capsys):
    assert main(["run", "--resume", str(reference)]) == 2
    assert "finished run" in capsys.readouterr().err
    assert main(["run", "--resume", str(tmp_path)]) == 2
    assert "holds no config.yaml" in capsys.readouterr().err
    assert main(["run", "--resume", str(reference), "--trials", "3"]) == 2
    assert "drop the other options" in capsys.readouterr().err


def test_a_stopped_run_can_be_reported_and_still_resumed(reference, tmp_path, capsys):
    out = tmp_path / "run"
    proc = _bumarl("run", "ball", *TINY, "--out", str(out))
    _wait_for_rows(proc, out / "episodes.csv", 1 + 2 * 4 * 3)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the run finished before the interrupt arrived")
    assert main(["report", str(out)]) == 0
    assert "(partial)" in (out / "report.md").read_text()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    for name in CSVS:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert "(partial)" not in (out / "report.md").read_text()


def test_a_write_error_says_so_and_keeps_the_last_checkpoint(
    reference, tmp_path, capsys, monkeypatch
):
    import errno

    from bumarl.analysis import tables

    out = tmp_path / "run"
    real_extend, calls = tables.CsvAppender.extend, [0]

    def full_disk(self, rows):
        calls[0] += 1
        if calls[0] > 10:  # past the first checkpoint (every 2 episodes, 2 CSVs per episode)
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
        real_extend(self, rows)

    monkeypatch.setattr(tables.CsvAppender, "extend", full_disk)
    assert main(["run", "ball", *TINY, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "error writing results: [Errno 28] No space left on device" in err
    assert f"the last checkpoint is intact: {out / 'checkpoint.pt'}" in err
    monkeypatch.setattr(tables.CsvAppender, "extend", real_extend)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    for name in CSVS:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
