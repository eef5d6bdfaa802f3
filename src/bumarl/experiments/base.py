"""The runner shared by every experiment: resolve a config, run it, write the results contract.

An experiment is a small object (see :class:`Experiment`) that names its config class and its
presets (data, merged over the config's defaults), runs every condition into CSVs, and derives
its claims and figures from those CSVs alone. The runner owns everything else (SPEC §6)::

    OUT/config.yaml     the fully resolved config (with the experiment and preset names)
    OUT/*.csv           written by the experiment while it runs
    OUT/summary.json    claims computed from the CSVs, wall time
    OUT/figures/*.png   figures computed from the CSVs
    OUT/report.md       claims and figures

Bad input (unknown experiment or preset, an unknown ``--set`` key, a value of the wrong type or
out of range, a non-empty output folder) raises :class:`RunError` or ``ConfigError`` before
anything is written.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

from bumarl.analysis.report import write_report, write_summary
from bumarl.analysis.stats import Claim
from bumarl.analysis.tables import Table, atomic_open, write_problem
from bumarl.config import (
    ConfigError,
    dump_yaml,
    from_dict,
    load_yaml,
    merge,
    parse_overrides,
    validate,
)
from bumarl.errors import ConfigWarning, RunError
from bumarl.experiments import checkpoint

INCOMPLETE = ".incomplete"
"""Marker file of a run folder whose run has not finished (removed once its report is
written): a run killed at any moment, even before its first checkpoint, stays resumable, and
``bumarl report`` on it says "(partial)"."""
REPORT_FILES = ("summary.json", "report.md", "figures")
"""What :func:`finish` writes; ``bumarl report`` replaces them all or none."""

CONTRACT_FILES = (
    "config.yaml",
    "episodes.csv",
    "interests.csv",
    "epochs.csv",
    "scores.csv",
    "summary.json",
    "report.md",
)


class Experiment(Protocol):
    """What an experiment module provides to the runner.

    Optionally also ``data_presets``: ``{preset: {data set: overrides}}``, merged over a preset
    when the run chooses that ``data`` (see :func:`resolve_config`); ``unused_sections(cfg)``,
    ``{section: why}`` for the config sections that ``cfg`` does not use (a ``--set`` into one
    is refused); and ``check(cfg)``, which raises a ConfigError for what this machine cannot
    run (called before a run or resume).
    """

    @property
    def name(self) -> str: ...
    @property
    def description(self) -> str: ...
    @property
    def config_class(self) -> type[Any]: ...
    @property
    def presets(self) -> Mapping[str, Mapping[str, Any]]: ...

    def run(self, cfg: Any, out: Path, progress: bool, resume: bool) -> None:
        """Run every condition, writing the experiment's CSVs and checkpoints into ``out``.

        With ``resume``, continue from the checkpoint in ``out`` (see :mod:`.checkpoint`);
        Ctrl-C raises :class:`~bumarl.errors.StopRequested` after saving one.
        """
        ...

    def read_tables(self, out: Path, cfg: Any, unfinished: bool = False) -> tuple[Table, ...]:
        """The CSVs of the run in ``out``, checked against its config ``cfg`` (a cell that is
        not a number, or a row that this config cannot have written, raises ValueError naming
        the file, line, column and what is allowed); read once for both the claims and the
        figures. ``unfinished``: the run may still be appending to them, or was stopped while
        it did, so that a last row not yet written whole is left out."""
        ...

    def claims(self, cfg: Any, tables: tuple[Table, ...]) -> list[Claim]:
        """The experiment's claims, computed from its CSVs (:meth:`read_tables`)."""
        ...

    def figures(self, cfg: Any, tables: tuple[Table, ...], out: Path) -> list[Path]:
        """Figures computed from its CSVs (:meth:`read_tables`), written to ``out/figures``."""
        ...


def registry() -> dict[str, Experiment]:
    """All experiments by name."""
    from bumarl.experiments.ball import BallExperiment
    from bumarl.experiments.meta import MetaLongtermExperiment, MetaWeightedExperiment

    experiments: list[Experiment] = [
        BallExperiment(),
        MetaWeightedExperiment(),
        MetaLongtermExperiment(),
    ]
    return {e.name: e for e in experiments}


def get_experiment(name: str) -> Experiment:
    exps = registry()
    if name not in exps:
        raise RunError(f"unknown experiment {name!r}; allowed: {', '.join(sorted(exps))}")
    return exps[name]


def resolve_config(
    exp: Experiment,
    preset: str,
    *,
    trials: int | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    overrides: Sequence[str] = (),
    more: Mapping[str, Any] | None = None,
) -> Any:
    """Preset, then the command-line shortcuts, then ``--set key=value`` pairs; validated.

    ``more`` holds further shortcuts (field -> value, None for unset), e.g. ``--data``.
    """
    if preset not in exp.presets:
        raise RunError(
            f"unknown preset {preset!r} for {exp.name}; allowed: {', '.join(exp.presets)}"
        )
    shortcuts = {"trials": trials, "episodes": episodes, "seed": seed, **(more or {})}
    fields = {f.name for f in dataclasses.fields(exp.config_class)}
    for key, value in shortcuts.items():
        if value is not None and key not in fields:
            raise RunError(
                f"--{key} does not apply to {exp.name}, whose config has no {key!r} field "
                f"(see `bumarl config {exp.name}`)"
            )
    given = {k: v for k, v in shortcuts.items() if v is not None}
    overridden = parse_overrides(overrides)
    for key in (k for k in given if k in overridden):  # the first, in the options' order
        raise RunError(
            f"{key} is set twice, by --{key} {given[key]} and by --set {key}="
            f"{overridden[key]}; give it once"
        )
    user = merge(given, overridden)
    data: dict[str, Any] = dict(exp.presets[preset])
    # A preset may differ by data set (``data_presets[preset][data]``, e.g. a smaller quick
    # budget for a costlier data set); what the user sets explicitly still wins.
    by_data = getattr(exp, "data_presets", {}).get(preset, {})
    if isinstance(user.get("data"), str) and user["data"] in by_data:
        data = merge(data, by_data[user["data"]])
    cfg = from_dict(exp.config_class, merge(data, user))
    unused = getattr(exp, "unused_sections", None)
    for section, why in ({} if unused is None else unused(cfg)).items():
        if section in overridden:
            # A value the run would silently ignore.
            keys = [pair.split("=", 1)[0].strip() for pair in overrides]
            named = ", ".join(k for k in keys if k.split(".")[0] == section)
            raise RunError(f"--set {named}: {why}")
    return cfg


def resume_command(out: str | os.PathLike[str]) -> str:
    """The command that continues the run in ``out``, quoted for a shell."""
    return f"bumarl run --resume {shlex.quote(str(out))}"


def _check_out(out: Path, force: bool, locked: bool = False) -> None:
    """Raise RunError if ``out`` cannot take a new run (changes nothing); ``locked``: this
    process holds the folder's lock (its file does not count)."""
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {out} exists and is not a folder")
    entries = []
    if out.is_dir():
        try:
            entries = [e for e in out.iterdir() if not (locked and e.name == checkpoint.LOCK)]
        except OSError as e:  # no permission to list it
            raise RunError(f"--out {out} cannot be read: {e.strerror or e}") from None
    if entries:
        if not force:
            raise RunError(
                f"--out {out} is not empty; choose another folder or pass --force to overwrite"
                + (
                    f" (it holds an unfinished run: `{resume_command(out)}` continues it, "
                    "--force throws it away)"
                    if _is_incomplete(out)
                    else ""
                )
            )
        if not _holds_a_run(out):
            raise RunError(
                f"--force refuses to clear {out}: it does not hold a bumarl run (no config.yaml "
                "naming a bumarl experiment)"
            )
    problem = write_problem(out)
    if problem is not None:
        raise RunError(
            f"--out {out} cannot be {'written' if out.is_dir() else 'created'}: {problem}"
        )


def _holds_a_run(out: Path) -> bool:
    """Whether ``out/config.yaml`` reads as a bumarl run's (it names a known experiment)."""
    path = out / "config.yaml"
    if not path.is_file():
        return False
    try:
        data = load_yaml(path.read_text())
    except (ValueError, UnicodeDecodeError):
        return False
    return isinstance(data, dict) and data.get("experiment") in registry()


def _prepare_out(out: Path) -> None:
    """Remove an old run's files from ``out`` (created and locked by :func:`run`, after
    :func:`_check_out`: with ``--force`` a run's, else there are none)."""
    # Not while a `bumarl report` writes (its backup and temporaries are live).
    with checkpoint.one_at_a_time(out):
        for name in (*CONTRACT_FILES, checkpoint.CHECKPOINT, checkpoint.ELAPSED, INCOMPLETE):
            (out / name).unlink(missing_ok=True)
        for folder in (out / "figures", *out.glob(_BACKUP_PREFIX + "*")):
            shutil.rmtree(folder, ignore_errors=True)
        checkpoint.remove_stale_temporaries(out)


def write_config(out: Path, exp: Experiment, preset: str, cfg: Any) -> None:
    header = f"# bumarl run {exp.name} --preset {preset}: the fully resolved config\n"
    body = dump_yaml(cfg)
    with atomic_open(out / "config.yaml") as f:
        f.write(header + f"experiment: {exp.name}\npreset: {preset}\n" + body)


def read_config(out: Path, *, strict: bool = True) -> tuple[Experiment, str, Any]:
    """The experiment, preset and config of a finished (or running) run folder.

    Without ``strict``, values that this version refuses for new runs (a range tightened since
    an earlier version started the run) are read as they are, with a :class:`ConfigWarning`:
    what ``report`` needs. With it they raise ConfigError: the run's components would refuse
    them (``resume``).
    """
    path = out / "config.yaml"
    if not out.exists():
        raise RunError(f"{out} does not exist")
    if not out.is_dir():
        raise RunError(f"{out} is not a folder (a run folder holds config.yaml and the CSVs)")
    if not path.is_file():
        raise RunError(f"{out} holds no config.yaml: it is not a bumarl run folder")
    try:
        data = load_yaml(path.read_text(), str(path))
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not UTF-8 text: it is not a bumarl run's config") from None
    if "experiment" not in data:
        raise RunError(
            f"{path} names no experiment (no 'experiment:' key): it is not a bumarl run's "
            f"config; allowed experiments: {', '.join(sorted(registry()))}"
        )
    exp = get_experiment(str(data.pop("experiment")))
    preset = str(data.pop("preset", ""))
    # Keys and types are checked as for a new run in either case.
    try:
        cfg = from_dict(exp.config_class, data, check_values=False)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    try:
        validate(cfg)
    except ConfigError as e:
        if strict:
            raise ConfigError(
                f"{path}: {e}; this version refuses that value, so it cannot resume this run "
                "(the version that started it can; `bumarl report` reads it)"
            ) from None
        warnings.warn(
            f"{path}: {e}. This version refuses that for new runs; the run in {out} was "
            "started by one that allowed it and is read as it is",
            ConfigWarning,
            stacklevel=2,
        )
    return exp, preset, cfg


def finish(
    out: Path, exp: Experiment, preset: str, cfg: Any, wall_s: float, unfinished: bool = False
) -> Path:
    """Claims, figures and report from the CSVs in ``out``, all or nothing
    (:func:`_all_or_nothing`: a failure or a Ctrl-C meanwhile leaves the old ones, or none, so
    that no summary.json reads as a finished run's beside the marks of an unfinished one);
    returns the report's path. ``unfinished``: see :meth:`Experiment.read_tables`."""
    with _all_or_nothing(out, REPORT_FILES):
        tables = exp.read_tables(out, cfg, unfinished)
        claims = exp.claims(cfg, tables)
        summary = write_summary(out, exp.name, preset, claims, wall_s)
        figures = [str(f) for f in exp.figures(cfg, tables, out)]
        return write_report(out, f"bumarl {exp.name} ({preset})", summary, figures)


def run(
    exp: Experiment, preset: str, cfg: Any, out: Path, *, force: bool = False, progress: bool = True
) -> Path:
    """Run ``exp`` with ``cfg`` into ``out`` and write the whole results contract."""
    _check_out(out, force)
    _check_machine(exp, cfg)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # what _check_out cannot see (e.g. /proc, /sys)
        raise RunError(f"--out {out} cannot be created: {e.strerror or e}") from None
    with _locked(out):  # before anything of an old run is removed
        # Again, now that no other run can write here: one may have, since the check above
        # (the machine check can take minutes generating data).
        _check_out(out, force, locked=True)
        _prepare_out(out)
        (out / INCOMPLETE).touch()
        write_config(out, exp, preset, cfg)
        return _execute(exp, preset, cfg, out, progress, resume=False)


@contextmanager
def _locked(out: Path) -> Iterator[None]:
    try:
        with checkpoint.exclusive(out):
            yield
    except checkpoint.LockedError as e:
        raise RunError(str(e)) from None


def _is_incomplete(out: Path) -> bool:
    """Whether the run in ``out`` has not finished (its marker or a checkpoint is there; runs of
    earlier versions have only the checkpoint)."""
    return (out / INCOMPLETE).is_file() or (out / checkpoint.CHECKPOINT).is_file()


def resume(out: Path, *, progress: bool = True) -> Path:
    """Continue the run in ``out`` from its last checkpoint (its own ``config.yaml``).

    A refused resume (a finished run, CSVs that do not match the checkpoint) changes nothing.
    """
    exp, preset, cfg = read_config(out)
    _check_unfinished(out)
    with _locked(out):
        _check_unfinished(out)  # again: another resume may have finished it meanwhile
        try:
            # The checkpoint first: a refused one must not have sent the user to rebuild data
            # (the machine check may generate or point at a data set) for nothing.
            checkpoint.verify(out, getattr(exp, "check_resume", None))
            before = checkpoint.read_elapsed(out) or 0.0
        except checkpoint.CheckpointError as e:
            raise RunError(str(e)) from None
        _check_machine(exp, cfg)
        with checkpoint.one_at_a_time(out):  # not while a `bumarl report` writes
            _restore_interrupted_report(out)
            checkpoint.remove_stale_temporaries(out)  # of a session killed mid-write
        return _execute(exp, preset, cfg, out, progress, resume=True, before=before)


def _check_unfinished(out: Path) -> None:
    if not _is_incomplete(out):
        raise RunError(
            f"{out} holds no unfinished run (neither a checkpoint nor the {INCOMPLETE} marker "
            "of a run that has not ended); nothing to resume"
        )


def _check_machine(exp: Experiment, cfg: Any) -> None:
    """The experiment's checks of what the config alone cannot tell (an optional
    ``check(cfg)``, e.g. that a GPU it names exists or that its data can be split), before
    anything is written or resumed."""
    check = getattr(exp, "check", None)
    if check is not None:
        check(cfg)


def _execute(
    exp: Experiment,
    preset: str,
    cfg: Any,
    out: Path,
    progress: bool,
    resume: bool,
    before: float = 0.0,
) -> Path:
    """Run (``resume``: continue) ``exp`` in ``out``, which has taken ``before`` seconds in
    earlier sessions, then write its report and remove what marks it unfinished."""
    elapsed_file = out / checkpoint.ELAPSED
    # Wall time accumulates over interrupted and resumed sessions: every checkpoint records it
    # (a session killed by SIGKILL counts up to its last checkpoint), and so does every stop.
    # A resume has verified that config.yaml is the one its checkpoint recorded.
    checkpoint.start_clock(before, (out / "config.yaml").read_bytes())
    try:
        exp.run(cfg, out, progress, resume)
    finally:
        wall_s = checkpoint.elapsed()
        checkpoint.stop_clock()
        checkpoint.write_elapsed(out, wall_s)
    # Held until the folder no longer reads as unfinished: a `bumarl report` meanwhile would
    # move this report's files aside, or write a partial one over it.
    with checkpoint.one_at_a_time(out):
        report_path = finish(out, exp, preset, cfg, wall_s)
        # The marker first. Killed between these removals, the checkpoint left behind still
        # marks the run unfinished, and a resume from it has nothing left to run but the
        # report; with the checkpoint gone and the marker left, a resume would find no
        # checkpoint and run the whole experiment again.
        (out / INCOMPLETE).unlink(missing_ok=True)
        (out / checkpoint.CHECKPOINT).unlink(missing_ok=True)
        elapsed_file.unlink()
    return report_path


def report(out: Path) -> Path:
    """Rebuild summary, figures and report of a run folder from its CSVs alone.

    A run that has not finished (killed, stopped, or still running) is reported as it stands,
    as preset ``"<preset> (partial)"``; it can still be resumed. Summary, figures and report
    are replaced all together or, if they cannot be rebuilt, not at all. A run writing its own
    report at its end is waited for (its folder is then reported as finished).
    """
    exp, preset, cfg = read_config(out, strict=False)
    with checkpoint.one_at_a_time(out):
        return _report(out, exp, preset, cfg)


def _report(out: Path, exp: Experiment, preset: str, cfg: Any) -> Path:
    """:func:`report`, while no other process writes the folder's report."""
    # Any backup left is a killed report's: a live one would hold the folder.
    _restore_interrupted_report(out)
    wall_s = float("nan")
    unfinished = _is_incomplete(out)
    if unfinished:
        preset = f"{preset} (partial)"
        try:
            so_far = checkpoint.read_elapsed(out)  # the run's time so far
        except checkpoint.CheckpointError as e:
            raise RunError(str(e)) from None
        if so_far is not None:
            wall_s = so_far
    elif (out / "summary.json").is_file():
        # The old summary's wall time, if it has one; any other summary is rebuilt without.
        try:
            old = json.loads((out / "summary.json").read_text())
            if isinstance(old, dict):
                wall_s = float(old["wall_s"])
        except (ValueError, TypeError, KeyError):
            pass
    for name in (n for n in CONTRACT_FILES if n.endswith(".csv")):
        path = out / name
        if path.exists() and not path.is_file():
            raise RunError(f"{path} is not a file: the run's CSV is damaged")
        if path.is_file() and not _has_rows(path, whole_only=unfinished):
            raise RunError(
                f"{out}: {name} holds no rows yet, so there is nothing to report"
                if unfinished
                else f"{out}: {name} of this finished run holds no rows: it has been emptied "
                "or damaged"
            )
    try:
        return finish(out, exp, preset, cfg, wall_s, unfinished)
    except FileNotFoundError as e:
        raise RunError(f"{out}: cannot rebuild the report: {e.filename} is missing") from None
    except (KeyError, ValueError) as e:
        # read_csv's errors name the file, line and column; a KeyError is a missing name.
        why = _first_line(str(e) if isinstance(e, ValueError) else repr(e))
        raise RunError(f"{out}: cannot rebuild the report from its CSVs: {why}") from None


def _first_line(text: str, limit: int = 300) -> str:
    """``text``'s first line, cut to ``limit`` characters: one line on the terminal."""
    line = text.splitlines()[0] if text else ""
    return line if len(line) <= limit else line[: limit - 4] + " ..."


def _has_rows(path: Path, whole_only: bool = False) -> bool:
    """Whether a CSV has a line after its header; ``whole_only``: one with its line end (an
    unfinished run's last row may not have it yet, and is left out of its report, as
    :func:`~bumarl.analysis.tables.read_csv_lines` leaves it out). Read as bytes, and only as
    far as the first row: a file that is not text is the CSV reader's to name."""
    ended = (b"\n", b"\r")
    try:
        with open(path, "rb") as f:
            rows = (r for r in f if r.strip() and (r.endswith(ended) or not whole_only))
            return next(rows, None) is not None and next(rows, None) is not None
    except OSError as e:
        raise RunError(f"{path} cannot be read: {e.strerror or e}") from None


_BACKUP_PREFIX = ".report-"


def _restore_interrupted_report(out: Path) -> None:
    """Put back the report files that a ``bumarl report`` killed mid-way had moved aside (the
    last complete set), removing what it had half-written."""
    for backup in sorted(out.glob(_BACKUP_PREFIX + "*")):
        if backup.is_dir():
            _put_back(backup, out, [n for n in REPORT_FILES if (backup / n).exists()])
            shutil.rmtree(backup, ignore_errors=True)


def _put_back(backup: Path, out: Path, names: Sequence[str]) -> None:
    """Replace ``names`` in ``out`` (files or folders, removed if there) by those in
    ``backup``, where it holds them."""
    for name in names:
        target = out / name
        if target.is_dir():
            shutil.rmtree(target)
        else:
            target.unlink(missing_ok=True)
        if (backup / name).exists():
            os.replace(backup / name, target)


@contextmanager
def _all_or_nothing(out: Path, names: Sequence[str]) -> Iterator[None]:
    """Move ``names`` (files or folders in ``out``) aside while the block writes them anew;
    if it fails, remove what it wrote and put the old ones back (if the process is killed
    meanwhile, the next report puts them back: :func:`_restore_interrupted_report`)."""
    backup = Path(tempfile.mkdtemp(prefix=_BACKUP_PREFIX, dir=out))
    try:
        for name in names:
            if (out / name).exists():
                os.replace(out / name, backup / name)
        try:
            yield
        except BaseException:
            _put_back(backup, out, names)  # what the block wrote goes, the old ones return
            raise
    finally:
        shutil.rmtree(backup, ignore_errors=True)


__all__ = [
    "ConfigError",
    "Experiment",
    "RunError",
    "get_experiment",
    "read_config",
    "registry",
    "report",
    "resolve_config",
    "resume",
    "run",
]
