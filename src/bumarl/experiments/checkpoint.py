"""Checkpoints of a running experiment, written atomically, and a clean stop on Ctrl-C.

A checkpoint holds the experiment's whole state at a boundary (end of an episode or epoch):
learners, shapers, optimisers, random-generator states, and the length in bytes of every CSV
the run appends to. Resuming truncates each CSV to that length and continues, so a run killed
at any moment (even by SIGKILL) and resumed writes the same bytes as one never interrupted.

The file is written to a temporary name beside the target, fsync'ed and renamed over the old
checkpoint, so there is always one complete checkpoint on disk. It holds the serialised
checkpoint together with its SHA-256 digest, so that a file damaged on disk (a flipped bit that
leaves the zip readable, and a resume that would restore garbage weights or fail deep inside
the restore) is refused before anything of the run is touched.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import re
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from bumarl.analysis.tables import TEMPORARY, atomic_open

CHECKPOINT = "checkpoint.pt"
ELAPSED = ".elapsed_s"
"""The run's wall time so far (seconds), beside the checkpoint: written with every checkpoint
and when a session ends, read when the run resumes."""


@dataclass(frozen=True)
class _Session:
    """The session of a run that the runner is timing."""

    before: float  # seconds of the run's earlier sessions
    start: float  # perf_counter() at this session's start
    config: bytes | None  # the run's config.yaml as it started


_session: _Session | None = None


def start_clock(before: float, config: bytes | None = None) -> None:
    """Start timing a session of a run that has taken ``before`` seconds already; ``config``
    is the run's ``config.yaml`` as it started, which every checkpoint of the session records
    (not the file as it may be edited meanwhile)."""
    global _session
    _session = _Session(before, time.perf_counter(), config)


def stop_clock() -> None:
    """End the session's timing (checkpoints saved outside a timed session record neither
    time nor config)."""
    global _session
    _session = None


def elapsed() -> float:
    """The run's wall time so far (NaN when no session is being timed)."""
    if _session is None:
        return math.nan
    return _session.before + time.perf_counter() - _session.start


def write_elapsed(out: Path, seconds: float) -> None:
    """Record the run's wall time so far (atomically)."""
    with atomic_open(out / ELAPSED) as f:
        f.write(repr(seconds))


class CheckpointError(ValueError):
    """A checkpoint is unreadable or does not match the files beside it."""


def read_elapsed(out: Path) -> float | None:
    """The run's wall time so far, as :func:`write_elapsed` recorded it (None: not recorded).

    Raises :class:`CheckpointError`, naming the file, when it does not hold a number of seconds
    (a damaged file would otherwise fail every resume and report alike)."""
    path = out / ELAPSED
    if not path.is_file():
        return None
    text = path.read_bytes().decode("utf-8", "replace").strip()
    try:
        seconds = float(text)
    except ValueError:
        seconds = math.nan
    if not (math.isfinite(seconds) and seconds >= 0):
        shown = repr(text[:40]) + (" ..." if len(text) > 40 else "")
        raise CheckpointError(
            f"{path} is damaged: it holds {shown}, not the run's time so far in seconds; "
            "delete it (the time of the run's earlier sessions is then not counted)"
        )
    return seconds


def save(out: Path, state: dict[str, Any], csvs: Sequence[str]) -> Path:
    """Write ``state`` plus the current sizes of ``csvs`` (names in ``out``) atomically.

    The CSVs are fsync'ed first, so that the sizes recorded are on disk even after a crash of
    the machine (a killed process loses nothing that was flushed).
    """
    sizes = {}
    for name in csvs:
        path = out / name
        sizes[name] = path.stat().st_size if path.exists() else 0
        if path.exists():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    target = out / CHECKPOINT
    # The run's config as it started, so that a resume under an edited config.yaml is refused.
    config = None if _session is None else _session.config
    payload = io.BytesIO()
    torch.save({"state": state, "csv_sizes": sizes, "config_yaml": config}, payload)
    data = payload.getvalue()
    with atomic_open(target, "wb") as f:
        torch.save({_PAYLOAD: data, _DIGEST: hashlib.sha256(data).hexdigest()}, f)
    if _session is not None:
        write_elapsed(out, elapsed())
    return target


def _check_matches(out: Path, saved: dict[str, Any]) -> None:
    """Raise CheckpointError unless the folder's config and CSVs are those of ``saved``."""
    config = saved.get("config_yaml")  # absent from checkpoints of earlier versions
    if config is not None and (out / "config.yaml").read_bytes() != config:
        raise CheckpointError(
            f"{out / 'config.yaml'} differs from the config this checkpoint was written under "
            "(was it edited?); restore it to resume the run"
        )
    for name, size in saved["csv_sizes"].items():
        csv_path = out / name
        have = csv_path.stat().st_size if csv_path.exists() else 0
        if have < size:
            raise CheckpointError(
                f"{csv_path} holds {have} bytes but the checkpoint recorded {size}: the CSVs "
                "do not belong to this checkpoint; the run cannot be resumed"
            )


_PAYLOAD, _DIGEST = "checkpoint", "sha256"
"""The file's two entries: the serialised checkpoint and its SHA-256 (hex). Checkpoints of
earlier versions hold the checkpoint's entries directly, without a digest, and are read as
before."""


def read(path: Path) -> dict[str, Any]:
    """The checkpoint file's contents; CheckpointError, naming the file and what can be done,
    if it cannot be read (truncated, emptied, overwritten) or its digest does not match.

    Tensors are read onto the CPU: a run on a GPU saves its tensors there, and torch would
    restore them to the GPU, which fails where none is present before the run's own device
    check could say so. Chapter 3's restore copies or moves them into the live tensors on the
    run's device; the ball experiment runs on the CPU only."""
    saved = _load(path, path)
    if isinstance(saved, dict) and saved.keys() == {_PAYLOAD, _DIGEST}:
        data = saved[_PAYLOAD]
        if not isinstance(data, bytes) or hashlib.sha256(data).hexdigest() != saved[_DIGEST]:
            raise _unreadable(path, "its contents do not match their SHA-256: the file is damaged")
        saved = _load(io.BytesIO(data), path)
    if not (isinstance(saved, dict) and {"state", "csv_sizes"} <= saved.keys()):
        raise _unreadable(path, "not a bumarl checkpoint")
    return saved


def _load(source: Path | io.BytesIO, path: Path) -> Any:
    """``torch.load`` of ``source`` (the file ``path`` or its payload) onto the CPU;
    CheckpointError naming ``path`` if it fails."""
    try:
        return torch.load(source, weights_only=False, map_location="cpu")
    except MemoryError:
        raise
    except Exception as e:  # a damaged pickle or zip fails in whatever way its bytes lead to
        # One line: the first sentence of torch's (or pickle's) own words.
        first = (str(e).splitlines() or [""])[0].split(". ")[0][:120]
        why = "an empty file" if path.stat().st_size == 0 else f"{type(e).__name__}: {first}"
        raise _unreadable(path, why) from None


def _unreadable(path: Path, why: str) -> CheckpointError:
    return CheckpointError(
        f"{path} is unreadable ({why}); restore it from a copy to resume the run, or run the "
        f"experiment afresh with the options of {path.parent / 'config.yaml'} and --out "
        f"{path.parent} --force"
    )


def verify(out: Path, check_state: Callable[[dict[str, Any]], None] | None = None) -> None:
    """Raise CheckpointError if the checkpoint in ``out`` cannot be read, or unless
    ``config.yaml`` is the one it was written under and every CSV holds at least what it
    recorded (changes nothing; no checkpoint passes). ``check_state``, given the saved state,
    raises CheckpointError for a state that the experiment cannot continue (one written by an
    earlier version of it)."""
    path = out / CHECKPOINT
    if path.is_file():
        saved = read(path)
        _check_matches(out, saved)
        if check_state is not None:
            check_state(saved["state"])


def load(out: Path) -> dict[str, Any] | None:
    """The saved state, with every CSV truncated back to its size at that checkpoint.

    Returns None if the run never reached a checkpoint (:func:`start` then empties the CSVs).
    """
    path = out / CHECKPOINT
    if not path.is_file():
        return None
    saved = read(path)
    _check_matches(out, saved)  # every CSV before any is cut
    for name, size in saved["csv_sizes"].items():
        if (out / name).exists():
            with open(out / name, "rb+") as f:
                f.truncate(size)
    state: dict[str, Any] = saved["state"]
    return state


def start(out: Path, csvs: Sequence[str], resume: bool) -> dict[str, Any] | None:
    """Where a run starts: the state of its last checkpoint when resuming (the CSVs cut to the
    sizes it recorded, by :func:`load`), else None with the CSVs removed, so that a fresh run,
    or a resumed one that had no checkpoint yet, starts them afresh."""
    saved = load(out) if resume else None
    if saved is None:
        for name in csvs:
            (out / name).unlink(missing_ok=True)
    return saved


@contextmanager
def stop_on_interrupt() -> Iterator[list[bool]]:
    """Turn SIGINT/SIGTERM into a request that the run loop honours at its next boundary.

    Yields a one-element list whose value becomes True when a stop was requested; a second
    Ctrl-C interrupts at once. The first says so on stderr: a paper preset's episode or epoch
    takes minutes, in which a silent first Ctrl-C reads as ignored.
    """
    requested = [False]
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, frame: Any) -> None:
        if requested[0]:
            raise KeyboardInterrupt
        requested[0] = True
        # os.write, not print: a handler that prints while the main thread writes to stderr
        # (the progress bar) raises "reentrant call" in the run loop.
        os.write(
            2,
            b"bumarl: stopping at the end of this episode (chapter 2) or epoch (chapter 3), "
            b"once its checkpoint is saved; a second Ctrl-C (or SIGTERM) stops at once, losing "
            b"the work since the last checkpoint\n",
        )

    for s in previous:
        signal.signal(s, handler)
    try:
        yield requested
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


LOCK = ".lock"


@contextmanager
def exclusive(out: Path) -> Iterator[None]:
    """Hold ``out/.lock`` (with this process's id) for the block: a second run or resume of the
    same folder is refused while the first is alive. A lock whose process has died (a run
    killed by SIGKILL) is taken over, also when a later process has been given its id: the lock
    records the holder's start time as well (where ``/proc`` has it, i.e. on Linux), and a
    process of that id that started at another time is not the holder."""
    path = out / LOCK
    if not _take(path):
        # Judging a lock stale and removing it is one step for one process at a time (else a
        # second process, having judged the same stale lock, removes the first one's new lock).
        with one_at_a_time(out):
            pid, started = _holder(path)
            if pid is not None and _alive(pid, started):
                raise LockedError(
                    f"{out} is in use by another bumarl process (pid {pid}); wait for it to "
                    f"end (if no bumarl process has that id, the lock is stale: delete {path})"
                )
            path.unlink(missing_ok=True)  # stale: its process is gone
            if not _take(path):
                raise LockedError(f"could not take {path}: another process took it meanwhile")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


@contextmanager
def one_at_a_time(folder: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``folder`` itself for the block (nothing is left behind; the
    kernel releases it if the process dies): judging a stale lock, and writing a run's report
    (the run's own at its end, and ``bumarl report``'s), one process at a time. Where
    ``fcntl`` is missing or the file system refuses the flock (some network file systems), the
    block runs as is, as it did before."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass
        yield
    finally:
        os.close(fd)  # releases the flock


_LOCK_TEMPORARY = re.compile(rf"^{re.escape(LOCK)}\.(?P<pid>\d+)\.tmp$")
"""The name of the file that :func:`_take` writes the lock's contents to first
(:func:`_lock_temporary`), with its writer's pid."""


def _lock_temporary(path: Path) -> Path:
    """``.lock.PID.tmp`` beside the lock ``path`` (:data:`_LOCK_TEMPORARY`)."""
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


def _take(path: Path) -> bool:
    """Create the lock file with this process's id; False if it exists.

    The id is written to a file of this process's own first and then linked to ``path``
    (atomic; it fails if ``path`` exists), so no process ever reads a lock before its id is in
    it: an empty lock, read as stale, let two runs started together both take the folder."""
    tmp = _lock_temporary(path)
    try:
        _write_new(tmp, exclusive=False)
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError:  # a file system without hard links: created in place, as before
            try:
                _write_new(path, exclusive=True)
            except FileExistsError:
                return False
    finally:
        tmp.unlink(missing_ok=True)
    return True


def remove_stale_temporaries(folder: Path) -> None:
    """Remove the temporary files in ``folder`` that a process killed while writing left
    behind (SIGKILL leaves no chance to clean up): :func:`~bumarl.analysis.tables.atomic_open`'s
    (a checkpoint's, say) and the lock's of :func:`_take`. A file whose writer's pid is alive
    (a writer now, or another process given that pid) is kept."""
    for path in folder.glob(".*.tmp"):
        match = TEMPORARY.match(path.name) or _LOCK_TEMPORARY.match(path.name)
        if match is None or not path.is_file() or int(match["pid"]) >= 2**31:  # no pid
            continue
        if not _alive(int(match["pid"]), None):
            path.unlink(missing_ok=True)


def _write_new(path: Path, exclusive: bool) -> None:
    """Write this process's id and start time to ``path`` (``exclusive``: which must not exist
    yet)."""
    flags = os.O_CREAT | os.O_WRONLY | (os.O_EXCL if exclusive else os.O_TRUNC)
    fd = os.open(path, flags, 0o644)  # not executable: os.open's default mode is 0o777
    pid = os.getpid()
    started = _start_time(pid)
    with os.fdopen(fd, "w") as f:
        f.write(str(pid) if started is None else f"{pid} {started}")


def _holder(path: Path) -> tuple[int | None, int | None]:
    """The process id in a lock file and its start time, if recorded (None: unreadable; locks
    of earlier versions hold the id alone)."""
    try:
        fields = [int(f) for f in path.read_text().split()]
    except (OSError, ValueError):
        return None, None
    if len(fields) not in (1, 2) or fields[0] <= 0:
        return None, None
    return fields[0], fields[1] if len(fields) == 2 else None


def _start_time(pid: int) -> int | None:
    """When process ``pid`` started, in clock ticks since boot (``/proc/PID/stat``, field 22);
    None where ``/proc`` does not tell (not Linux, or no such process)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        # The command name (field 2) is parenthesised and may hold spaces or parentheses.
        return int(stat[stat.rindex(")") + 2 :].split()[19])
    except (OSError, ValueError, IndexError):
        return None


class LockedError(ValueError):
    """Another process runs in the folder."""


def _alive(pid: int, started: int | None) -> bool:
    """Whether the lock's holder runs: process ``pid`` exists and, where both start times are
    known, is the process that started at ``started`` (not a later one given the same id)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if started is not None:
        now = _start_time(pid)
        if now is not None and now != started:
            return False
    return True
