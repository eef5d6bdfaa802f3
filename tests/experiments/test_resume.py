"""Checkpoints: a run killed at a random moment and resumed writes the same bytes."""

import io
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager, redirect_stderr
from pathlib import Path

import pytest
import torch
from tests.conftest import files as _files

from bumarl.cli import main
from bumarl.experiments import base, checkpoint
from bumarl.experiments.base import INCOMPLETE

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
    assert "holds no unfinished run" in capsys.readouterr().err
    assert main(["run", "--resume", str(tmp_path)]) == 2
    assert "holds no config.yaml" in capsys.readouterr().err
    assert main(["run", "--resume", str(reference), "--trials", "3"]) == 2
    assert "drop the other options (--trials)" in capsys.readouterr().err
    argv = ["run", "--resume", str(reference), "--preset", "paper", "--set", "seed=1", "--force"]
    assert main(argv) == 2
    assert "drop the other options (--preset, --set, --force)" in capsys.readouterr().err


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


def _copy_run(reference: Path, out: Path, rows: int | None = None) -> None:
    """``reference``'s config and the first ``rows`` lines of each CSV (all: None) in ``out``."""
    out.mkdir()
    (out / "config.yaml").write_bytes((reference / "config.yaml").read_bytes())
    for name in CSVS:
        lines = (reference / name).read_bytes().splitlines(keepends=True)
        (out / name).write_bytes(b"".join(lines if rows is None else lines[:rows]))


def test_a_run_killed_before_its_first_checkpoint_reports_partial_and_resumes(reference, tmp_path):
    """What SIGKILL leaves before the first checkpoint: the marker, some rows, no checkpoint."""
    out = tmp_path / "run"
    _copy_run(reference, out, rows=5)
    (out / INCOMPLETE).touch()
    assert main(["report", str(out)]) == 0
    assert "(partial)" in (out / "report.md").read_text()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    for name in CSVS:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert not (out / INCOMPLETE).exists()
    assert "(partial)" not in (out / "report.md").read_text()


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> Path:
    """A run stopped (as by Ctrl-C) at its first checkpoint, made once for the module (its stop
    message checked to be on stderr); tests take copies (:func:`stopped_run`)."""

    @contextmanager
    def stop_at_once():
        yield [True]

    out = tmp_path_factory.mktemp("stopped") / "run"
    err = io.StringIO()
    with pytest.MonkeyPatch.context() as m, redirect_stderr(err):
        m.setattr(checkpoint, "stop_on_interrupt", stop_at_once)
        assert main(["run", "ball", *TINY, "--out", str(out)]) == 130
    assert (out / "checkpoint.pt").is_file()
    assert "checkpoint saved. Continue with: bumarl run --resume" in err.getvalue()
    return out


@pytest.fixture
def stopped_run(stopped: Path, tmp_path: Path) -> Path:
    """A copy of the module's stopped run in ``tmp_path / "run"`` (its files name no path)."""
    out = tmp_path / "run"
    shutil.copytree(stopped, out)
    return out


def test_a_ctrl_c_while_the_report_is_written_leaves_no_finished_looking_summary(
    tmp_path, monkeypatch, capsys
):
    """The run's last episode is done and summary.json written when Ctrl-C comes (here: while
    the figures are drawn): nothing of the report stays, the folder still reads as unfinished,
    and a resume writes the whole report."""
    from bumarl.experiments.ball import BallExperiment

    out = tmp_path / "run"

    def interrupted(self, cfg, tables, out):
        assert (out / "summary.json").is_file()
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(BallExperiment, "figures", interrupted)
        assert main(["run", "ball", *TINY, "--out", str(out)]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert not (out / "summary.json").exists() and not (out / "report.md").exists()
    assert (out / INCOMPLETE).is_file() and (out / "checkpoint.pt").is_file()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    assert (out / "summary.json").is_file() and not (out / INCOMPLETE).exists()


@pytest.mark.parametrize("removed", [1, 2])
def test_a_run_killed_while_it_removes_its_markers_is_never_run_again(
    reference, tmp_path, monkeypatch, capsys, removed
):
    """Killed after its report, between the removals of what marks it unfinished (after the
    first or the second of the three): a resume finishes it without running an episode (the
    checkpoint still there) or finds it finished; either way the CSVs keep their bytes and the
    report stays."""
    out = tmp_path / "run"
    unlink = Path.unlink
    markers = (INCOMPLETE, checkpoint.CHECKPOINT, checkpoint.ELAPSED)
    done = []

    def killed_during_the_removals(self, missing_ok=False):
        unlink(self, missing_ok=missing_ok)
        if self.parent == out and self.name in markers and (out / "summary.json").is_file():
            done.append(self.name)
            if len(done) == removed:
                raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(Path, "unlink", killed_during_the_removals)
        assert main(["run", "ball", *TINY, "--out", str(out)]) == 130
    csvs = {name: (out / name).read_bytes() for name in CSVS}
    assert csvs == {name: (reference / name).read_bytes() for name in CSVS}
    capsys.readouterr()

    def no_episode(*args, **kwargs):
        raise AssertionError("the resume ran an episode")

    with monkeypatch.context() as m:
        m.setattr("bumarl.experiments.ball.BallTrials.episode", no_episode)
        code = main(["run", "--resume", str(out), "--no-progress"])
    if removed == 1:  # the marker gone, the checkpoint left: finished from it, nothing re-run
        assert code == 0
    else:  # the checkpoint gone too: the folder reads as the finished run it is
        assert code == 2 and "holds no unfinished run" in capsys.readouterr().err
    assert {name: (out / name).read_bytes() for name in CSVS} == csvs
    assert (out / "summary.json").is_file() and (out / "report.md").is_file()
    assert not (out / INCOMPLETE).exists() and not (out / checkpoint.CHECKPOINT).exists()


def test_a_refused_resume_changes_nothing(stopped_run, capsys):
    out = stopped_run
    (out / "interests.csv").write_bytes((out / "interests.csv").read_bytes()[:100])
    before = _files(out)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    assert "the CSVs do not belong to this checkpoint" in capsys.readouterr().err
    assert _files(out) == before


def test_a_resume_under_an_edited_config_is_refused(stopped_run, capsys):
    out = stopped_run
    config = (out / "config.yaml").read_text()
    (out / "config.yaml").write_text(config.replace("trials: 2", "trials: 3"))
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    assert "differs from the config this checkpoint was written under" in capsys.readouterr().err
    (out / "config.yaml").write_text(config)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0


def test_wall_time_counts_every_session_up_to_its_last_checkpoint(stopped_run, tmp_path):
    """The checkpoint records the run's time so far, so a session killed after it counts."""
    import json

    out = stopped_run
    first = float((out / ".elapsed_s").read_text())
    assert first > 0
    (out / ".elapsed_s").write_text("1000.0")  # as if the first session had taken that long
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    assert json.loads((out / "summary.json").read_text())["wall_s"] > 1000.0
    checkpoint.start_clock(5.0)
    checkpoint.save(tmp_path, {}, [])
    checkpoint.stop_clock()
    assert float((tmp_path / ".elapsed_s").read_text()) >= 5.0


def test_a_report_that_fails_writes_nothing(reference, tmp_path, capsys, monkeypatch):
    from bumarl.experiments.ball import BallExperiment

    out = tmp_path / "run"
    _copy_run(reference, out)
    assert main(["report", str(out)]) == 0
    before = _files(out)

    def broken(self, cfg, tables, out):
        (out / "figures").mkdir(exist_ok=True)
        (out / "figures" / "half.png").write_bytes(b"half")
        raise ValueError("a figure could not be drawn")

    monkeypatch.setattr(BallExperiment, "figures", broken)
    assert main(["report", str(out)]) == 2
    assert "a figure could not be drawn" in capsys.readouterr().err
    assert _files(out) == before
    # A finished run's CSV without rows: said so (emptied or damaged), before anything is
    # written.
    header = (reference / "interests.csv").read_bytes().split(b"\n")[0]
    (out / "interests.csv").write_bytes(header)
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert "interests.csv of this finished run holds no rows: it has been emptied or damaged" in err
    # A CSV that is not a file: damaged, exit 2 (it was an "error writing results", exit 1).
    (out / "interests.csv").unlink()
    (out / "interests.csv").mkdir()
    assert main(["report", str(out)]) == 2
    assert "interests.csv is not a file: the run's CSV is damaged" in capsys.readouterr().err
    (out / "interests.csv").rmdir()
    # An unfinished run's only row not written whole yet: no rows either.
    (out / "interests.csv").write_bytes(header + b"\ninterests,0,0,0")
    (out / INCOMPLETE).touch()
    assert main(["report", str(out)]) == 2
    assert "interests.csv holds no rows yet" in capsys.readouterr().err


def test_a_finished_run_is_never_rerun_by_resume(reference, tmp_path, capsys):
    out = tmp_path / "run"
    _copy_run(reference, out)  # a finished run (no marker, no checkpoint) without its summary
    before = {name: (out / name).read_bytes() for name in CSVS}
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    assert "holds no unfinished run" in capsys.readouterr().err
    assert {name: (out / name).read_bytes() for name in CSVS} == before


def test_a_report_killed_mid_way_is_put_right_by_the_next(reference, tmp_path):
    """What a killed ``report`` leaves: the old files moved aside, new ones half-written."""
    out = tmp_path / "run"
    _copy_run(reference, out)
    assert main(["report", str(out)]) == 0
    summary = (out / "summary.json").read_bytes()
    backup = out / ".report-killed"
    backup.mkdir()
    os.replace(out / "summary.json", backup / "summary.json")
    os.replace(out / "figures", backup / "figures")
    (out / "figures").mkdir()
    (out / "figures" / "half.png").write_bytes(b"half")
    assert main(["report", str(out)]) == 0
    assert not list(out.glob(".report-*"))
    assert (out / "summary.json").read_bytes() == summary
    assert not (out / "figures" / "half.png").exists()


def test_the_report_of_an_unfinished_run_gives_its_time_so_far(reference, tmp_path):
    import json

    out = tmp_path / "run"
    _copy_run(reference, out, rows=5)
    (out / INCOMPLETE).touch()
    (out / ".elapsed_s").write_text("12.5")
    assert main(["report", str(out)]) == 0
    (out / ".elapsed_s").write_text("99.0")  # the run went on, then stopped again
    assert main(["report", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["wall_s"] == 99.0


def test_a_checkpoint_records_the_config_the_run_started_with(tmp_path):
    (tmp_path / "config.yaml").write_text("seed: 0\n")
    checkpoint.start_clock(0.0, b"seed: 0\n")
    (tmp_path / "config.yaml").write_text("seed: 5\n")  # edited while the run goes on
    checkpoint.save(tmp_path, {}, [])
    checkpoint.stop_clock()
    saved = checkpoint.read(tmp_path / checkpoint.CHECKPOINT)
    assert saved["config_yaml"] == b"seed: 0\n"
    with pytest.raises(checkpoint.CheckpointError, match="differs from the config"):
        checkpoint.verify(tmp_path)


def test_a_checkpoint_saved_on_a_gpu_is_read_onto_the_cpu(tmp_path, monkeypatch):
    """A GPU run's checkpoint names cuda storages; read back it must not need a GPU (the run's
    device check, not an unreadable-checkpoint message, then says what is missing)."""
    import torch.serialization

    checkpoint.start_clock(0.0)
    with monkeypatch.context() as m:  # what torch.save writes for tensors on cuda:0
        m.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        checkpoint.save(tmp_path, {"weights": torch.arange(3.0)}, [])
    checkpoint.stop_clock()
    state = checkpoint.load(tmp_path)
    assert state is not None
    assert state["weights"].device.type == "cpu"
    assert state["weights"].tolist() == [0.0, 1.0, 2.0]


def test_a_folder_in_use_by_a_live_process_is_refused(stopped_run, capsys):
    out = stopped_run
    (out / ".lock").write_text(str(os.getpid()))  # a live process holds it
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    assert "in use by another bumarl process" in capsys.readouterr().err
    assert main(["run", "ball", *TINY, "--out", str(out), "--force"]) == 2
    assert (out / "checkpoint.pt").is_file()  # --force removed nothing
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    (out / ".lock").write_text(dead.stdout.strip())  # its process is gone: a stale lock
    with checkpoint.exclusive(out):
        assert (out / ".lock").read_text().split()[0] == str(os.getpid())
    assert not (out / ".lock").exists()


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs /proc start times")
def test_a_lock_whose_process_id_was_given_to_a_later_process_is_stale(tmp_path):
    """A run killed by SIGKILL leaves its lock; when the operating system gives its id to a
    later process, that process's other start time shows the lock is stale."""

    started = checkpoint._start_time(os.getpid())
    assert started is not None and started > 0
    (tmp_path / ".lock").write_text(f"{os.getpid()} {started - 1}")  # an earlier holder's
    with checkpoint.exclusive(tmp_path):
        assert (tmp_path / ".lock").read_text() == f"{os.getpid()} {started}"
    (tmp_path / ".lock").write_text(f"{os.getpid()} {started}")  # this process holds it
    with pytest.raises(checkpoint.LockedError, match="in use by another bumarl process"):
        with checkpoint.exclusive(tmp_path):
            pass
    assert (tmp_path / ".lock").read_text() == f"{os.getpid()} {started}"  # left as it was


def test_a_lock_of_an_earlier_version_or_garbled_is_judged_by_what_it_holds(tmp_path):
    (tmp_path / ".lock").write_text(str(os.getpid()))  # an id alone: alive
    with pytest.raises(checkpoint.LockedError):
        with checkpoint.exclusive(tmp_path):
            pass
    for garbled in ("", "x", "1 2 3", "-5", "0 7"):
        (tmp_path / ".lock").write_text(garbled)  # unreadable: stale
        with checkpoint.exclusive(tmp_path):
            pass
        assert not (tmp_path / ".lock").exists()


@pytest.mark.parametrize("damage", ["truncated", "empty", "not-a-checkpoint"])
def test_an_unreadable_checkpoint_is_named_and_nothing_changes(stopped_run, capsys, damage):
    out = stopped_run
    path = out / "checkpoint.pt"
    if damage == "not-a-checkpoint":
        torch.save([1, 2, 3], path)
    else:
        path.write_bytes(path.read_bytes()[:1000] if damage == "truncated" else b"")
    before = _files(out)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{path} is unreadable (" in err and "restore it from a copy" in err
    assert "--force" in err and err.count("\n") == 1  # one line, no traceback
    assert _files(out) == before


@pytest.mark.parametrize("where", ["payload", "file"])
def test_a_checkpoint_damaged_on_disk_is_refused_and_nothing_changes(stopped_run, capsys, where):
    """Bytes changed on disk (bit rot) that leave the file readable: refused by its digest (or,
    where the damage breaks the file itself, as unreadable) before the run is touched, instead
    of a traceback from deep inside the restore or a run continued from garbage weights."""

    out = stopped_run
    path = out / "checkpoint.pt"
    if where == "payload":
        outer = torch.load(path, weights_only=False)
        data = bytearray(outer["checkpoint"])
        for k in range(len(data) // 3, len(data) // 3 + 256):
            data[k] ^= 0xFF
        outer["checkpoint"] = bytes(data)
        torch.save(outer, path)
    else:
        raw = bytearray(path.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        path.write_bytes(bytes(raw))
    before = _files(out)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{path} is unreadable (" in err and err.count("\n") == 1
    if where == "payload":
        assert "do not match their SHA-256: the file is damaged" in err
    assert _files(out) == before
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.read(path)


def test_a_hand_made_checkpoint_without_the_ball_state_is_refused(stopped_run, capsys):
    out = stopped_run
    torch.save({"state": {}, "csv_sizes": {}}, out / "checkpoint.pt")
    before = _files(out)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "not a checkpoint of the ball experiment" in err and err.count("\n") == 1
    assert _files(out) == before


def test_a_damaged_elapsed_time_is_named_by_report_and_resume(stopped_run, capsys):
    out = stopped_run
    assert main(["report", str(out)]) == 0
    (out / ".elapsed_s").write_text("abc\n")
    before = _files(out)
    for argv in (["report", str(out)], ["run", "--resume", str(out), "--no-progress"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{out / '.elapsed_s'} is damaged: it holds 'abc'" in err and "delete it" in err
        assert _files(out) == before
    (out / ".elapsed_s").unlink()  # the way out the message gives
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("cell", "episodes.csv line 3, column 'episode': 'x' is not a number"),
        (
            "condition",
            "episodes.csv line 3, column 'condition': 'bogus' is not allowed; allowed: "
            "'interests', 'no-interests'",
        ),
        ("binary", "episodes.csv is not "),
    ],
)
def test_a_damaged_csv_is_named_and_the_old_report_kept(
    reference, tmp_path, capsys, damage, message
):
    out = tmp_path / "run"
    _copy_run(reference, out)
    assert main(["report", str(out)]) == 0
    path = out / "episodes.csv"
    lines = path.read_text().splitlines(keepends=True)
    cells = lines[2].split(",")
    if damage == "cell":
        cells[2] = "x"
    elif damage == "condition":
        cells[0] = "bogus"
    lines[2] = ",".join(cells)
    path.write_text("".join(lines))
    if damage == "binary":
        path.write_bytes(random.Random(0).randbytes(3000))
    before = _files(out)
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and len(err) < 400, err
    assert _files(out) == before


def test_the_lock_file_is_not_executable(tmp_path):
    umask = os.umask(0o022)
    try:
        with checkpoint.exclusive(tmp_path):
            assert (tmp_path / ".lock").stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(umask)


def _hold_lock(folder, barrier, inside, most):
    barrier.wait()
    try:
        with checkpoint.exclusive(folder):
            with inside.get_lock():
                inside.value += 1
                most.value = max(most.value, inside.value)
            time.sleep(0.05)
            with inside.get_lock():
                inside.value -= 1
    except checkpoint.LockedError:
        pass


def test_a_stale_lock_is_taken_over_where_the_folder_cannot_be_flocked(tmp_path, monkeypatch):
    import fcntl

    def refuse(fd, op):
        raise OSError(37, "No locks available")  # ENOLCK, as some network file systems

    monkeypatch.setattr(fcntl, "flock", refuse)
    (tmp_path / ".lock").write_text("999999999")  # no such process
    with checkpoint.exclusive(tmp_path):
        assert (tmp_path / ".lock").read_text().split()[0] == str(os.getpid())
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.skipif(sys.platform != "linux", reason="forks worker processes")
@pytest.mark.parametrize("stale", [False, True], ids=["free", "stale"])
def test_runs_started_together_never_hold_a_folder_at_once(tmp_path, stale):
    """Eight processes released at once, ten times: at most one holds the lock at any moment,
    whether the folder is free or holds a stale lock (a lock is never seen before its id is
    in it, and judging a lock stale is one process's step at a time)."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    inside, most = ctx.Value("i", 0), ctx.Value("i", 0)
    for _ in range(10):
        if stale:
            (tmp_path / ".lock").write_text("999999999")  # no such process
        barrier = ctx.Barrier(8)
        workers = [
            ctx.Process(target=_hold_lock, args=(tmp_path, barrier, inside, most)) for _ in range(8)
        ]
        for w in workers:
            w.start()
        for w in workers:
            w.join(timeout=30)
        assert all(w.exitcode == 0 for w in workers)
    assert most.value == 1


def test_stale_temporaries_of_dead_writers_are_removed_and_live_ones_kept(tmp_path):
    from bumarl.experiments.checkpoint import remove_stale_temporaries

    child = subprocess.Popen(["true"])
    child.wait()  # a pid that has ended
    dead, alive = child.pid, os.getpid()
    names = [
        f".checkpoint.pt.{dead}.a4177625.tmp",  # atomic_open's, killed
        f".lock.{dead}.tmp",  # a lock's, killed
        f".summary.json.{alive}.0123abcd.tmp",  # being written now
        f".summary.json.{alive}.12345678.tmp",  # a token of digits is not the pid
        "notes.tmp",  # not ours
        f"checkpoint.pt.{dead}.a4177625.tmp",  # not hidden: not ours
        f".x.{dead}.tmp",  # neither name
    ]
    for name in names:
        (tmp_path / name).write_text("x")
    remove_stale_temporaries(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:])


def test_a_run_that_finished_in_the_folder_meanwhile_is_not_wiped(
    reference, tmp_path, monkeypatch, capsys
):
    """The folder is checked before the lock is taken; the machine check between the two can
    take minutes (a data set generated). A run that finished there meanwhile was deleted
    without --force."""

    out = tmp_path / "run"
    check = base._check_machine

    def another_run_finishes_meanwhile(exp, cfg):
        check(exp, cfg)
        if not out.exists():  # the empty folder that passed the first check
            _copy_run(reference, out)

    monkeypatch.setattr(base, "_check_machine", another_run_finishes_meanwhile)
    assert main(["run", "ball", *TINY, "--out", str(out)]) == 2
    assert f"--out {out} is not empty" in capsys.readouterr().err
    for name in (*CSVS, "config.yaml"):  # the other run's files, as it left them
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert not (out / INCOMPLETE).exists()


def test_a_resume_of_a_run_that_another_resume_finished_meanwhile_is_refused(
    stopped_run, monkeypatch, capsys
):
    """Without the check under the lock, the second resume found no checkpoint, emptied the
    CSVs and ran the whole experiment again."""

    out = stopped_run
    locked = base._locked

    def finished_meanwhile(folder):
        for name in (INCOMPLETE, "checkpoint.pt"):
            (folder / name).unlink(missing_ok=True)
        return locked(folder)

    monkeypatch.setattr(base, "_locked", finished_meanwhile)
    before = {k: v for k, v in _files(out).items() if k.name not in (INCOMPLETE, "checkpoint.pt")}
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    assert "holds no unfinished run" in capsys.readouterr().err
    assert _files(out) == before  # not emptied, not rerun, nothing written


def test_sigterm_outside_the_run_loop_ends_the_command_as_ctrl_c_does(
    reference, tmp_path, monkeypatch, capsys
):
    """SIGTERM while a report is written (or at start-up, or while data are generated) killed
    the process silently (exit 143) instead of exit 130 with its message."""
    from bumarl.experiments.ball import BallExperiment

    out = tmp_path / "run"
    _copy_run(reference, out)
    assert main(["report", str(out)]) == 0
    before = _files(out)

    def terminated(self, cfg, tables, out):
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(BallExperiment, "figures", terminated)
    assert main(["report", str(out)]) == 130
    assert "bumarl: interrupted" in capsys.readouterr().err
    assert _files(out) == before  # the report's files put back
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the command's handler undone


def test_the_first_ctrl_c_says_the_run_stops_at_its_next_checkpoint(capfd):
    """Written to the file descriptor (a print in the handler can collide with the progress
    bar's writes to stderr)."""

    with checkpoint.stop_on_interrupt() as requested:
        signal.raise_signal(signal.SIGINT)
        assert requested[0]
    assert "stopping at the end of this episode (chapter 2) or epoch (chapter 3)" in (
        capfd.readouterr().err
    )
