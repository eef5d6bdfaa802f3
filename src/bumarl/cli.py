"""Command line: ``bumarl list | version | config | run | report | data | record``.

Every error in what the user asked for (an unknown experiment, preset or ``--set`` key, a value
of the wrong type or range, a non-empty output folder) exits with code 2 and one line naming
what is wrong and what is allowed, before anything is written.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

from bumarl import __version__
from bumarl.config import MAX_TRANSITIONS, MIN_TRANSITIONS, ConfigError, describe
from bumarl.errors import ConfigWarning, RunError, StopRequested


def _add_set_option(parser: argparse.ArgumentParser, help: str) -> None:
    """``--set KEY=VALUE ...``, collected into ``overrides`` (``run`` and ``config``)."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="extend",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help=help,
    )


def _path(text: str) -> Path:
    """A path argument; an empty one is refused (``Path("")`` would be the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must name a path, got {text!r}")
    return Path(text)


def _parser() -> argparse.ArgumentParser:
    # No abbreviated options (allow_abbrev=False, on every parser): `--f` must not be taken
    # for `--force`, which replaces a previous run.
    p = argparse.ArgumentParser(
        prog="bumarl",
        description="Bottom-up multi-agent RL: reproduce the dissertation's experiments.",
        allow_abbrev=False,
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, allow_abbrev=False)

    command("list", "list the experiments and their presets")
    command("version", "print the version")

    c = command("config", "print an experiment's resolved config with help texts")
    c.add_argument("experiment", help="experiment name (see `bumarl list`)")
    c.add_argument("--preset", default="quick", help="preset: quick or paper (default quick)")
    _add_set_option(c, "override config fields, as for `bumarl run`")

    r = command("run", "run an experiment and write the results contract")
    r.add_argument("experiment", nargs="?", help="experiment name (see `bumarl list`)")
    r.add_argument("--preset", help="preset: quick or paper (default quick)")
    r.add_argument("--trials", type=int, help="trials per condition (overrides the preset)")
    r.add_argument("--episodes", type=int, help="episodes per trial (overrides the preset)")
    r.add_argument("--seed", type=int, help="seed (overrides the preset)")
    r.add_argument("--epochs", type=int, help="chapter 3: training epochs (overrides the preset)")
    r.add_argument("--data", help="chapter 3: data set, lunar or tag (default lunar)")
    r.add_argument("--device", help="chapter 3: torch device, cpu or cuda (default cpu)")
    r.add_argument("--out", type=_path, help="output folder (default runs/EXPERIMENT-PRESET-TIME)")
    _add_set_option(
        r, "override config fields, e.g. --set shaper.interests.t_max=50 trials=4 (repeatable)"
    )
    r.add_argument("--force", action="store_true", help="overwrite a previous run in --out")
    r.add_argument(
        "--resume", type=_path, metavar="DIR", help="continue the run in DIR from its checkpoint"
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bar")

    rep = command("report", "rebuild summary, figures and report from a run's CSVs")
    rep.add_argument("dir", type=_path, help="the run's folder (its --out)")

    d = command("data", "generate (or load) a chapter-3 data set into the cache")
    d.add_argument("name", help="lunar or tag")
    d.add_argument("--seed", type=int, default=0, help="seed of the data set (a run's data_seed)")
    d.add_argument("--n", type=int, help="number of transitions (default: the dissertation's)")
    d.add_argument(
        "--cache", type=_path, help="cache folder (default $BUMARL_CACHE or ~/.cache/bumarl)"
    )
    d.add_argument("--regenerate", action="store_true", help="rebuild even if cached")

    rec = command("record", "fly the lunar lander with the keyboard and save the data")
    rec.add_argument("name", choices=["lunar"])
    rec.add_argument("--out", type=_path, required=True, help="output .npz file")
    rec.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    rec.add_argument("--episodes", type=int, default=5, help="episodes to fly (default 5)")
    rec.add_argument("--seed", type=int, default=0, help="seed of the first episode's start")
    return p


def _cmd_list() -> None:
    from bumarl.experiments.base import registry

    for name, exp in sorted(registry().items()):
        print(f"{name:16s} {exp.description}")
        print(f"{'':16s} presets: {', '.join(exp.presets)}")


def _cmd_config(args: argparse.Namespace) -> None:
    from bumarl.config import to_dict
    from bumarl.experiments.base import get_experiment, resolve_config

    exp = get_experiment(args.experiment)
    cfg = resolve_config(exp, args.preset, overrides=args.overrides)
    flat: dict[str, object] = {}

    def walk(d: dict[str, object], prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, prefix + k + ".")
            else:
                flat[prefix + k] = v

    walk(to_dict(cfg), "")
    for key, _, _, help_ in describe(exp.config_class):
        print(f"{key} = {flat[key]!r}\n    {help_}")


def _cmd_run(args: argparse.Namespace) -> None:
    from bumarl.allocator import retain_freed_memory
    from bumarl.experiments import base

    retain_freed_memory()

    if args.resume is not None:
        given = [
            f"--{a}"
            for a in ("preset", "trials", "episodes", "seed", "out", "epochs", "data", "device")
            if getattr(args, a) is not None
        ]
        if args.overrides:
            given.append("--set")
        if args.force:
            given.append("--force")
        if given:
            raise RunError(
                f"--resume takes the run's own config.yaml; drop the other options "
                f"({', '.join(given)})"
            )
        exp, _, _ = base.read_config(args.resume)
        if args.experiment is not None and args.experiment != exp.name:
            raise RunError(f"{args.resume} holds a {exp.name!r} run, not {args.experiment!r}")
        print(f"report: {base.resume(args.resume, progress=not args.no_progress)}")
        return
    if args.experiment is None:
        raise RunError("name an experiment (see `bumarl list`) or pass --resume DIR")
    exp = base.get_experiment(args.experiment)
    args.preset = args.preset or "quick"
    cfg = base.resolve_config(
        exp,
        args.preset,
        trials=args.trials,
        episodes=args.episodes,
        seed=args.seed,
        overrides=args.overrides,
        more={"epochs": args.epochs, "data": args.data, "device": args.device},
    )
    out = args.out or Path("runs") / f"{exp.name}-{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    args.out = out
    report = base.run(exp, args.preset, cfg, out, force=args.force, progress=not args.no_progress)
    print(f"report: {report}")


def _cmd_report(args: argparse.Namespace) -> None:
    from bumarl.experiments import base

    print(f"report: {base.report(args.dir)}")


def _cmd_data(args: argparse.Namespace) -> None:
    from bumarl.dynamics.data import LAYOUTS, DataFileError, dataset

    if args.name not in LAYOUTS:
        raise RunError(f"unknown data set {args.name!r}; allowed: {', '.join(LAYOUTS)}")
    if args.seed < 0:
        raise RunError(f"--seed must be >= 0, got {args.seed}")
    if args.n is not None and not MIN_TRANSITIONS <= args.n <= MAX_TRANSITIONS:
        raise RunError(f"--n must be >= {MIN_TRANSITIONS} and <= {MAX_TRANSITIONS}, got {args.n}")
    start = time.perf_counter()
    try:
        data = dataset(
            args.name,
            seed=args.seed,
            n_transitions=args.n,
            cache=args.cache,
            regenerate=args.regenerate,
        )
    except DataFileError as e:
        raise RunError(str(e)) from None
    for agent, t in data.items():
        episodes = len(set(t.episode.tolist()))
        print(
            f"{args.name}/{agent}: {len(t)} transitions in {episodes} episodes, "
            f"obs {t.obs.shape[1]}, act {t.act.shape[1]}"
        )
    print(f"({time.perf_counter() - start:.1f} s)")


def _cmd_record(args: argparse.Namespace) -> None:
    from bumarl.analysis.tables import write_problem
    from bumarl.dynamics.recorder import NoDisplayError, record_lunar

    if args.episodes < 1:
        raise RunError(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        raise RunError(f"--seed must be >= 0, got {args.seed}")
    # Every episode is flown by hand: --out is checked before the window opens, so that a
    # flight is neither lost to an unusable path nor saved over an earlier recording.
    if args.out.is_dir():
        raise RunError(f"--out {args.out} is a folder; name the .npz file to write")
    if args.out.exists() and not args.force:
        raise RunError(
            f"--out {args.out} exists; choose another file or pass --force to overwrite it"
        )
    # The cheap test first (pygame not imported); record_lunar checks the driver SDL chose.
    # Before the folder check, which creates the folder: a refusal leaves nothing behind.
    if sys.platform == "linux" and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise RunError("bumarl record needs a display to fly the lander (no DISPLAY is set)")
    problem = write_problem(args.out.parent, create=True)
    if problem is not None:
        raise RunError(f"--out {args.out} cannot be written: {problem}")
    try:
        data = record_lunar(args.out, args.episodes, args.seed)
    except NoDisplayError as e:
        raise RunError(str(e)) from None
    print(f"saved {len(data)} transitions to {args.out}")


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    with warnings.catch_warnings():
        # The library's own warnings reach a user of the command as one line each; others
        # go where they went (Python's format, or a test runner's record).
        shown = warnings.showwarning

        def show(
            message: Warning | str,
            category: type[Warning],
            filename: str,
            lineno: int,
            file: TextIO | None = None,
            line: str | None = None,
        ) -> None:
            if issubclass(category, ConfigWarning):
                print(f"bumarl: warning: {message}", file=sys.stderr)
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        with _sigterm_as_interrupt():
            return _dispatch(args)


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM ends the command as Ctrl-C does (its message, exit 130, nothing half-written),
    also outside a run's loop (start-up, data generation, a report), where its default action
    would kill the process silently. A run's loop takes both signals over while it runs
    (:func:`bumarl.experiments.checkpoint.stop_on_interrupt`)."""
    try:
        previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # KeyboardInterrupt
    except ValueError:  # not the main thread: signals are the main thread's
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


PATH_OPTIONS = {"out": "--out", "resume": "--resume", "dir": "DIR", "cache": "--cache"}
"""The arguments that name a path, as the user wrote them."""


def _check_paths(args: argparse.Namespace) -> None:
    """Raise RunError for a path with a part longer than its file system allows, before
    anything is written (also where the folders above it do not exist yet, which a look-up
    would report first); a path that does not exist yet passes."""
    for attr, option in PATH_OPTIONS.items():
        path = getattr(args, attr, None)
        if path is None:
            continue
        longest = max((len(os.fsencode(part)) for part in Path(path).parts), default=0)
        limit = _name_max(Path(path))
        if longest > limit:
            raise RunError(
                f"{option} {path}: File name too long (a part of {longest} bytes; the file "
                f"system allows {limit})"
            )


def _name_max(path: Path) -> int:
    """The longest name (bytes) the file system of ``path``'s nearest existing folder takes."""
    folder = Path(path.anchor or ".")
    for part in path.parts[len(Path(path.anchor).parts) :]:
        try:
            if not (folder / part).is_dir():
                break
        except OSError:  # the part itself is too long to look up
            break
        folder = folder / part
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255  # the common limit, where the system does not say


def _dispatch(args: argparse.Namespace) -> int:
    try:
        _check_paths(args)
        if args.command == "list":
            _cmd_list()
        elif args.command == "version":
            print(f"bumarl {__version__}")
        elif args.command == "config":
            _cmd_config(args)
        elif args.command == "run":
            _cmd_run(args)
        elif args.command == "report":
            _cmd_report(args)
        elif args.command == "data":
            _cmd_data(args)
        elif args.command == "record":
            _cmd_record(args)
    except (ConfigError, RunError) as e:
        print(f"bumarl: error: {e}", file=sys.stderr)
        return 2
    except StopRequested as e:
        from bumarl.experiments.base import resume_command

        where = _run_folder(args)
        assert where is not None  # only a run stops, and it runs in a folder
        print(
            f"bumarl: {e}; checkpoint saved. Continue with: {resume_command(where)}",
            file=sys.stderr,
        )
        return 130
    except KeyboardInterrupt:
        # A second Ctrl-C (or SIGTERM) stops at once, between checkpoints.
        print(f"bumarl: interrupted{_checkpoint_hint(args)}", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of stdout has gone (`bumarl config ball | head`): nothing to tell it. Python
        # would report the pipe again when it flushes stdout at exit, so stdout is pointed at
        # the null device first (the Python documentation's recipe for SIGPIPE).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:
        # A write error (disk full, permissions): the last complete checkpoint is intact.
        what = {"data": "the data cache", "record": "the recording"}.get(args.command, "results")
        print(f"bumarl: error writing {what}: {e}{_checkpoint_hint(args)}", file=sys.stderr)
        return 1
    except (MemoryError, RuntimeError) as e:
        cause = _out_of_memory(e)
        if cause is None:
            raise
        print(
            f"bumarl: out of memory: {str(cause).splitlines()[0] if str(cause) else 'MemoryError'}"
            f"; the config needs more memory than this machine can allocate (fewer trials, "
            f"smaller networks){_checkpoint_hint(args)}",
            file=sys.stderr,
        )
        return 1
    except ValueError as e:
        if args.command != "run":
            raise
        # A failure inside the run (e.g. NaN from an environment): say where the state is.
        print(f"bumarl: run failed: {e}{_checkpoint_hint(args)}", file=sys.stderr)
        return 1
    return 0


OUT_OF_MEMORY_TEXTS = ("can't allocate memory", "std::bad_alloc", "out of memory")
"""How torch words a failed allocation: its CPU allocator, a C++ allocation, CUDA."""


def _out_of_memory(e: BaseException) -> BaseException | None:
    """The failed allocation that ``e`` reports or was raised from (torch.compile wraps errors
    in its own), or None: Python's MemoryError, torch's OutOfMemoryError, or an error in
    torch's words for one."""
    seen: set[int] = set()
    err: BaseException | None = e
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, MemoryError) or type(err).__name__ == "OutOfMemoryError":
            return err
        if isinstance(err, RuntimeError) and any(
            t in str(err).lower() for t in OUT_OF_MEMORY_TEXTS
        ):
            return err
        err = err.__cause__ or err.__context__
    return None


def _run_folder(args: argparse.Namespace) -> Path | None:
    """The run folder a command works in (resumed, or written), if it has one."""
    return getattr(args, "resume", None) or getattr(args, "out", None)


def _checkpoint_hint(args: argparse.Namespace) -> str:
    out = _run_folder(args)
    if out is None:
        return ""
    from bumarl.experiments.base import resume_command
    from bumarl.experiments.checkpoint import CHECKPOINT

    path = Path(out) / CHECKPOINT
    try:
        if not path.is_file():
            return ""
    except OSError:  # the error being reported may be the path's own
        return ""
    return f"\nthe last checkpoint is intact: {path} (continue: {resume_command(out)})"


if __name__ == "__main__":
    sys.exit(main())
