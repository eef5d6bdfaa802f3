"""Smoke tests of every CLI command on tiny budgets (the results contract is checked too)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bumarl import __version__
from bumarl.cli import main

# compile=false: a fused step compiles for tens of seconds, far longer than these runs.
TINY = [
    "--trials", "2", "--episodes", "3", "--no-progress",
    "--set", "env.max_steps=30", "--set", "compile=false",
]  # fmt: skip


def test_help_list_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert main(["list"]) == 0
    assert "ball" in capsys.readouterr().out
    assert main(["version"]) == 0
    assert capsys.readouterr().out.startswith("bumarl ")


def test_config_prints_every_field_with_help(capsys):
    import dataclasses
    import typing

    from bumarl.experiments.ball import BallExperimentConfig

    assert main(["config", "ball", "--preset", "quick"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "shaper.interests.t_max = 100" in lines

    def leaves(cls, prefix=""):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                yield from leaves(hints[f.name], prefix + f.name + ".")
            else:
                yield prefix + f.name, f.metadata["help"]

    keys = [line.split(" = ")[0] for line in lines[::2]]
    expected = list(leaves(BallExperimentConfig))
    for key, help_ in expected:
        line = lines[2 * keys.index(key) + 1]  # each value's line is followed by its help
        assert line.startswith(f"    {help_} ("), (key, line)
    assert len(keys) == len(expected)


def test_run_ball_writes_the_contract_and_report_rebuilds_it(tmp_path, capsys, contract_problems):
    out = tmp_path / "run"
    assert main(["run", "ball", "--preset", "quick", *TINY, "--out", str(out)]) == 0
    assert f"report: {out / 'report.md'}" in capsys.readouterr().out
    assert contract_problems(out) == []
    summary = json.loads((out / "summary.json").read_text())
    assert [c["id"] for c in summary["claims"]] == ["C1", "C2", "C3", "C4"]
    rows = (out / "episodes.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 * 3 * 4  # header + conditions x trials x episodes x agents

    for f in [out / "summary.json", out / "report.md", *(out / "figures").glob("*.png")]:
        f.unlink()
    assert main(["report", str(out)]) == 0
    assert contract_problems(out) == []
    assert json.loads((out / "summary.json").read_text())["claims"] == summary["claims"]
    for other in ("[1, 2]", '"x"', "null"):  # JSON, but not a summary: rebuilt without wall_s
        (out / "summary.json").write_text(other)
        assert main(["report", str(out)]) == 0
        assert json.loads((out / "summary.json").read_text())["claims"] == summary["claims"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "nosuch"], "unknown experiment 'nosuch'; allowed: ball"),
        (
            ["run", "ball", "--preset", "huge"],
            "unknown preset 'huge' for ball; allowed: paper, quick",
        ),
        (
            ["run", "ball", "--set", "shaper.interests.tmax=3"],
            "did you mean 'shaper.interests.t_max'",
        ),
        (["run", "ball", "--set", "trials=many"], "trials: expected an integer"),
        (
            ["run", "meta-weighted", "--set", "w_wm=0.1,0.1000001"],
            "w_wm values 0.1 and 0.1000001 are both labelled w_wm=0.1 in the results",
        ),
        (
            ["run", "ball", "--set", "trials=2", "trials=7"],
            "--set trials is given twice ('2' and '7'); give each key once",
        ),
        (
            ["run", "ball", "--trials", "5", "--set", "trials=3"],
            "trials is set twice, by --trials 5 and by --set trials=3; give it once",
        ),
        (
            ["run", "ball", "--set", "shaper.interests.t_max=3", "shaper=1"],
            "--set shaper: 'shaper' is a section",
        ),
        (["run", "ball", "--set", "trials=0"], "trials=0 is out of range; allowed: >= 1"),
        (["run", "ball", "--set", "conditions=both"], "conditions=('both',) is not allowed"),
        (
            ["run", "ball", "--set", "comm.noise=1e300"],
            "comm.noise=1e+300 is out of range; allowed: >= 0.0 and <= 1000000.0",
        ),
        (
            ["run", "ball", "--set", "shaper.predictor.lr=1e300"],
            "shaper.predictor.lr=1e+300 is beyond float32",
        ),
        (
            ["run", "ball", "--set", "learner.max_scale=1e38", "--set", "learner.init_scale=1"],
            "learner.min_scale and max_scale times env.max_speed=",
        ),
        # A draw whose connections form no cycle (spectral radius 0) is no reservoir.
        (
            ["run", "ball", "--set", "shaper.predictor.reservoir.n_res=5"],
            "shaper.predictor.reservoir: the sparse recurrent draw has spectral radius 0",
        ),
        (
            ["run", "meta-longterm", "--set", "lunar.min_log_var=-1000"],
            "lunar.min_log_var=-1000.0 is out of range; allowed: >= -87.0 and <= 88.0",
        ),
        (
            ["run", "ball", "--set", "shaper.interests.state_dependent=true"],
            "shaper.interests.state_dependent is not supported by the ball experiment",
        ),
        (
            ["run", "ball", "--set", "learner.min_scale=2", "learner.max_scale=1"],
            "learner.min_scale=2.0 must be <= learner.max_scale=1.0",
        ),
        # The section of the data set not chosen would be ignored.
        (
            ["run", "meta-longterm", "--data", "tag", "--set", "lunar.lr=0.5", "lunar.meta.lr=1"],
            "--set lunar.lr, lunar.meta.lr: the lunar section is not used with data=tag; "
            "set tag.<key>",
        ),
        (
            ["run", "meta-weighted", "--set", "tag.batch_size=3"],
            "--set tag.batch_size: the tag section is not used with data=lunar",
        ),
        (["report", "/nonexistent/run"], "/nonexistent/run does not exist"),
        (
            ["run", "ball", "--set", f"shaper.interests.t_max={2**63}"],
            f"shaper.interests.t_max={2**63} is beyond a 64-bit integer",
        ),
        (
            ["run", "ball", "--set", "trials=99999999999999999999999"],
            "trials=99999999999999999999999 is out of range; allowed: >= 1 and <= 100000",
        ),
        (
            ["run", "ball", "--set", "threads=2000"],
            "threads=2000 is out of range; allowed: >= 1 and <= 1024",
        ),
        (["run", "ball", "--set", "conditions=interests,interests"], "at most once"),
        (
            ["run", "ball", "--set", "conditions="],
            "conditions is empty; allowed: one or more of 'interests', 'no-interests'",
        ),
        (
            ["run", "meta-longterm", "--set", "n_transitions=20000000"],
            "n_transitions=20000000 is out of range; allowed: >= 2 and <= 10000000",
        ),
        (["data", "lunar", "--n", "20000000"], "--n must be >= 2 and <= 10000000"),
        (
            ["run", "meta-weighted", "--set", "n_transitions=1"],
            "n_transitions=1 is out of range; allowed: >= 2",
        ),
        (["data", "lunar", "--n", "1"], "--n must be >= 2"),
        (
            ["run", "ball", "--set", "env=3"],
            "env is a section, not a value ('3'); its keys: env.dt, env.max_steps",
        ),
        (["run", "ball", "--set", "shaper.interests.enabled=false"], "set by the condition"),
        (["data", "lunar", "--seed", "-1"], "--seed must be >= 0"),
        (
            ["run", "meta-weighted", "--set", "w_wm=0.5,1.5"],
            "w_wm=(0.5, 1.5) is out of range; allowed: >= 0.0 and <= 1.0",
        ),
        (
            ["run", "meta-weighted", "--set", "w_wm=nan"],
            "w_wm=(nan,): NaN is not allowed; allowed: >= 0.0 and <= 1.0",
        ),
        (
            ["run", "meta-longterm", "--set", "horizons=1,0"],
            "horizons=(1, 0) is out of range; allowed: >= 1",
        ),
        (
            ["run", "meta-longterm", "--set", "lunar.alpha=1.5"],
            "lunar.alpha=1.5 is out of range; allowed: >= 0.0 and <= 1.0",
        ),
        (
            ["run", "meta-weighted", "--set", "tag.alpha=-0.1"],
            "tag.alpha=-0.1 is out of range; allowed: >= 0.0 and <= 1.0",
        ),
        # Relations between fields, checked with the ranges (before anything is written).
        (
            ["run", "ball", "--set", "shaper.predictor.sigma_init=0.05"],
            "shaper.predictor.sigma_init=0.05 must be > shaper.predictor.sigma_min=0.1",
        ),
        (
            ["run", "ball", "--set", "shaper.predictor.nu_init=2.0005"],
            "shaper.predictor.nu_init=2.0005 must be > 2 + shaper.predictor.nu_eps",
        ),
        (
            ["run", "ball", "--set", "learner.min_scale=0.5"],
            "learner.init_scale=0.4 must lie in [learner.min_scale, learner.max_scale] = "
            "[0.5, 1.0]",
        ),
        (
            ["run", "meta-longterm", "--set", "lunar.min_log_var=1"],
            "lunar.min_log_var=1.0 must be < lunar.max_log_var=0.5",
        ),
        (
            ["run", "ball", "--set", "shaper.bonus.alpha1=inf"],
            "shaper.bonus.alpha1=inf must be finite",
        ),
        (["run", "meta-longterm", "--set", "horizons=10,1,10"], "horizons repeats 10; list each"),
        (["run", "meta-weighted", "--set", "w_wm=0,0.5,0"], "w_wm repeats 0.0; list each"),
        (
            ["run", "meta-weighted", "--set", "methods=SPMO+MO,SPMO+MO"],
            "methods repeats 'SPMO+MO'; list each",
        ),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "never"
    argv = [*args, "--out", str(out)] if args[0] == "run" else args
    if args[0] == "data":
        argv = [*args, "--cache", str(out)]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "ball", "--out", ""],
        ["run", "--resume", " "],
        ["report", ""],
        ["data", "lunar", "--cache", ""],
        ["record", "lunar", "--out", ""],
    ],
)
def test_an_empty_path_exits_2(tmp_path, monkeypatch, capsys, argv):
    """Path("") is the current folder: an empty --out was taken for it ("--out . is not
    empty")."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert "must name a path, got" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["run", "resume", "report", "data", "record"])
def test_a_path_the_system_refuses_to_look_up_exits_2(tmp_path, capsys, command):
    # A name longer than the file system allows, under a folder not there yet (a look-up
    # reports that first).
    long = tmp_path / "new" / ("x" * 300)
    argv = {
        "run": ["run", "ball", "--out", str(long)],
        "resume": ["run", "--resume", str(long)],
        "report": ["report", str(long)],
        "data": ["data", "lunar", "--n", "100", "--cache", str(long / "cache")],
        "record": ["record", "lunar", "--out", str(long / "f.npz")],
    }[command]
    assert main(argv) == 2
    assert "File name too long" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_non_empty_out_is_refused_without_force(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["run", "ball", *TINY, "--out", str(out)]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert main(["run", "ball", *TINY, "--out", str(out), "--force"]) == 2
    assert "does not hold a bumarl run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    # A config.yaml that is not a bumarl run's: --force refuses as well and keeps every file.
    (out / "config.yaml").write_text("model: resnet\n")
    (out / "report.md").write_text("notes")
    assert main(["run", "ball", *TINY, "--out", str(out), "--force"]) == 2
    assert "does not hold a bumarl run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "keep.txt", "report.md"]


def test_an_out_that_cannot_be_created_exits_2(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    assert main(["run", "ball", *TINY, "--out", str(tmp_path / "afile" / "sub")]) == 2
    assert "cannot be created" in capsys.readouterr().err
    assert main(["data", "lunar", "--n", "2", "--cache", str(tmp_path / "afile")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_a_run_of_one_condition_still_states_every_claim(tmp_path, contract_problems):
    out = tmp_path / "run"
    argv = ["run", "ball", *TINY, "--set", "conditions=no-interests", "--out", str(out)]
    assert main(argv) == 0
    assert contract_problems(out) == []
    claims = json.loads((out / "summary.json").read_text())["claims"]
    assert [c["id"] for c in claims] == ["C1", "C2", "C3", "C4"]
    assert not any(c["holds"] for c in claims)


def test_console_script_entry_point():
    done = subprocess.run(
        [sys.executable, "-m", "bumarl.cli", "version"], capture_output=True, text=True, check=True
    )
    assert done.stdout.startswith("bumarl ")


@pytest.mark.parametrize("name", ["lunar", "tag"])
def test_data_generates_then_loads_from_the_cache(tmp_path, capsys, name):
    argv = ["data", name, "--n", "300", "--cache", str(tmp_path)]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert "300 transitions" in first
    (cached,) = (tmp_path / "data").glob(f"{name}-*.npz")
    stamp = cached.stat().st_mtime_ns
    assert main(argv) == 0
    assert cached.stat().st_mtime_ns == stamp  # loaded, not regenerated
    assert capsys.readouterr().out.splitlines()[:-1] == first.splitlines()[:-1]


def test_data_bad_input(tmp_path, capsys):
    assert main(["data", "mars", "--cache", str(tmp_path)]) == 2
    assert "unknown data set 'mars'; allowed: lunar, tag" in capsys.readouterr().err
    assert main(["data", "lunar", "--n", "1", "--cache", str(tmp_path)]) == 2
    assert not (tmp_path / "data").exists()


def test_broken_data_file_exits_2_and_is_left_alone(tmp_path, capsys):
    cache = tmp_path / "cache"
    path = cache / "data" / "lunar-seed0-n300.npz"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not an npz")
    assert main(["data", "lunar", "--n", "300", "--cache", str(cache)]) == 2
    err = capsys.readouterr().err
    assert f"data file {path} is not a readable .npz archive" in err and "--regenerate" in err
    assert "Traceback" not in err
    assert path.read_bytes() == b"not an npz"


def test_run_on_a_broken_data_file_exits_2_before_writing(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BUMARL_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "cache" / "data" / "lunar-seed0-n300.npz"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"truncated")
    out = tmp_path / "run"
    argv = ["run", "meta-longterm", "--preset", "quick", "--set", "n_transitions=300"]
    assert main([*argv, "--out", str(out)]) == 2
    assert f"data file {path} is not a readable .npz archive" in capsys.readouterr().err
    assert not out.exists()


def test_too_few_episodes_to_split_exits_2_before_writing(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BUMARL_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    argv = ["run", "meta-weighted", "--preset", "quick", "--set", "n_transitions=300"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "n_transitions=300 gives 2 lunar episode(s) for lander" in err
    assert "needs at least 3: raise n_transitions" in err
    assert not out.exists()


def test_set_takes_several_pairs_and_repeats(capsys):
    argv = ["config", "ball", "--set", "trials=3", "episodes=7", "--set", "seed=5"]
    assert main(argv) == 0
    shown = capsys.readouterr().out
    assert all(line in shown for line in ("trials = 3", "episodes = 7", "seed = 5"))


def test_corrupt_or_incomplete_run_folders_are_reported_clearly(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "ball", "--preset", "quick", *TINY, "--out", str(out)]) == 0
    (out / "interests.csv").unlink()
    assert main(["report", str(out)]) == 2
    assert "interests.csv is missing" in capsys.readouterr().err
    (out / "config.yaml").write_text("experiment: ball\n  bad: [indent")
    assert main(["report", str(out)]) == 2
    assert "config.yaml is not valid YAML" in capsys.readouterr().err
    (out / "config.yaml").write_text("experiment: ball\ntrials: abc\n")  # edited by hand
    for argv in (["report", str(out)], ["run", "--resume", str(out)]):
        assert main(argv) == 2
        assert f"{out / 'config.yaml'}: trials: expected an integer" in capsys.readouterr().err


def test_a_run_folder_whose_config_an_earlier_version_allowed_is_reported(tmp_path, capsys):
    """Ranges tightened since a run started do not lock its folder: report reads it as it is,
    with a one-line warning naming the value."""
    out = tmp_path / "run"
    assert main(["run", "ball", "--preset", "quick", *TINY, "--out", str(out)]) == 0
    config = out / "config.yaml"
    text = config.read_text()
    assert text.count("nu_eps: 0.001") == 1
    config.write_text(text.replace("nu_eps: 0.001", "nu_eps: 1.0e-08"))
    capsys.readouterr()
    assert main(["report", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.startswith("bumarl: warning: ") and "nu_eps=1e-08 is out of range" in err
    # Its components would refuse the value: resume says so and changes nothing.
    before = {f.name: f.read_bytes() for f in out.iterdir() if f.is_file()}
    assert main(["run", "--resume", str(out)]) == 2
    assert "nu_eps=1e-08 is out of range" in capsys.readouterr().err
    assert {f.name: f.read_bytes() for f in out.iterdir() if f.is_file()} == before


@pytest.mark.parametrize(
    "error",
    [
        MemoryError(),
        RuntimeError("[enforce fail] DefaultCPUAllocator: can't allocate memory: 8 TB"),
        RuntimeError("std::bad_alloc"),
        RuntimeError("a compiler's wrapper"),  # raised from an allocation failure, below
    ],
    ids=["MemoryError", "cpu-allocator", "bad_alloc", "wrapped"],
)
def test_out_of_memory_is_one_line_with_exit_1(monkeypatch, capsys, error):
    import bumarl.cli as cli

    def run(args):
        if str(error) == "a compiler's wrapper":
            raise error from RuntimeError("CUDA out of memory. Tried to allocate 2 GiB")
        raise error

    monkeypatch.setattr(cli, "_cmd_run", run)
    assert main(["run", "ball"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("bumarl: out of memory: ") and err.count("\n") == 1


def test_other_runtime_errors_are_not_taken_for_out_of_memory(monkeypatch):
    import bumarl.cli as cli

    def run(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli, "_cmd_run", run)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["run", "ball"])


def test_abbreviated_options_are_refused(tmp_path, capsys):
    """`--f` is not `--force` (which replaces a previous run), nor `--pre` `--preset`."""
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    for argv in (["run", "ball", "--out", str(busy), "--f"], ["config", "ball", "--pre", "quick"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert "unrecognized arguments" in capsys.readouterr().err
    assert sorted(p.name for p in busy.iterdir()) == ["keep.txt"]


def _no_flight(monkeypatch):
    """Replace the recorder's flight by a stub; returns the --out paths it was called with."""
    from bumarl.dynamics import recorder

    flown = []

    def record_lunar(out, episodes, seed):
        flown.append(out)
        return []

    monkeypatch.setattr(recorder, "record_lunar", record_lunar)
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    return flown


def test_record_checks_out_before_anything_is_flown(tmp_path, capsys, monkeypatch):
    flown = _no_flight(monkeypatch)
    earlier = tmp_path / "rec.npz"
    earlier.write_text("an earlier recording")
    (tmp_path / "afile").write_text("x")
    (tmp_path / "recdir").mkdir()
    for out, message in (
        (earlier, "exists; choose another file or pass --force to overwrite it"),
        (tmp_path / "recdir", "is a folder"),
        (
            tmp_path / "afile" / "rec.npz",
            f"cannot be written: {tmp_path / 'afile'} is not a folder",
        ),
        *(  # a folder that passes the access check but takes no entry: refused before flying
            [(Path("/proc/nosuch/rec.npz"), "cannot be written: /proc/nosuch cannot be created")]
            if Path("/proc/self").is_dir()
            else []
        ),
    ):
        assert main(["record", "lunar", "--out", str(out), "--episodes", "1"]) == 2
        assert message in capsys.readouterr().err
    assert flown == [] and earlier.read_text() == "an earlier recording"
    assert main(["record", "lunar", "--out", str(earlier), "--episodes", "1", "--force"]) == 0
    assert flown == [earlier]


def test_record_without_a_display_leaves_no_folder_behind(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "new" / "sub" / "rec.npz"
    assert main(["record", "lunar", "--out", str(out)]) == 2
    assert "needs a display" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_record_refuses_a_display_that_shows_no_window(tmp_path, capsys, monkeypatch):
    """SDL falls back to a driver that draws nowhere where DISPLAY names no X server: no
    window, no keys, an uncontrolled flight. Refused before the first episode."""
    from bumarl.dynamics.recorder import NoDisplayError, check_display_driver

    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    for driver in ("offscreen", "dummy"):
        with pytest.raises(NoDisplayError, match=f"SDL found none and chose its {driver!r}"):
            check_display_driver(driver)
    for driver in ("x11", "wayland", "windows", "cocoa"):
        check_display_driver(driver)
    # What SDL chooses with DISPLAY set to a server that is not there.
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    out = tmp_path / "rec.npz"
    assert main(["record", "lunar", "--out", str(out), "--episodes", "1"]) == 2
    # The driver was the user's choice: the message says so, not that SDL found no display.
    assert "needs a display to fly the lander: SDL_VIDEODRIVER='offscreen' shows no window" in (
        capsys.readouterr().err
    )
    assert not out.exists()


def test_a_reader_that_closes_the_pipe_early_gets_no_error_message():
    """`bumarl config ball | head -1`: the pipe closes while bumarl still writes (here before
    it writes at all: `true` ends while bumarl starts). Unbuffered, so that the write fails in
    the command, not in the interpreter's flush at exit, which prints nothing."""
    run = subprocess.run(
        f"{sys.executable} -u -m bumarl.cli config ball | true",
        shell=True,
        capture_output=True,
        text=True,
        check=True,
    )
    assert run.stderr == ""


def test_a_cache_that_cannot_hold_the_data_is_refused_before_generating(
    tmp_path, capsys, monkeypatch
):
    from bumarl.dynamics import data

    def never(n, seed):
        raise AssertionError("generated")

    monkeypatch.setitem(data._GENERATORS, "lunar", (never, data.LUNAR_N))
    (tmp_path / "afile").write_text("x")
    under_a_file = tmp_path / "afile" / "sub"
    assert main(["data", "lunar", "--n", "300", "--cache", str(under_a_file)]) == 2
    err = capsys.readouterr().err
    assert f"cannot write data file {under_a_file / 'data' / 'lunar-seed0-n300.npz'}" in err
    assert f"{tmp_path / 'afile'} is not a folder" in err and f"--cache {under_a_file}" in err
    folder = tmp_path / "c5" / "data" / "lunar-seed0-n300.npz"
    folder.mkdir(parents=True)
    for more in ([], ["--regenerate"]):
        argv = ["data", "lunar", "--n", "300", "--cache", str(tmp_path / "c5"), *more]
        assert main(argv) == 2
        assert f"data file {folder} is a folder; remove it" in capsys.readouterr().err
    if Path("/proc/self").is_dir():  # a folder that passes the access check but takes no entry
        assert main(["data", "lunar", "--n", "300", "--cache", "/proc/nosuch"]) == 2
        assert "/proc/nosuch/data cannot be created" in capsys.readouterr().err
    monkeypatch.setenv("BUMARL_CACHE", str(tmp_path / "afile"))
    out = tmp_path / "run"
    argv = ["run", "meta-longterm", "--set", "n_transitions=300", "--out", str(out)]
    assert main(argv) == 2
    assert f"$BUMARL_CACHE={tmp_path / 'afile'}" in capsys.readouterr().err
    assert not out.exists()


def test_what_is_not_a_run_folder_is_named(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    assert main(["report", str(tmp_path / "afile")]) == 2
    assert f"{tmp_path / 'afile'} is not a folder" in capsys.readouterr().err
    assert main(["run", "--resume", str(tmp_path / "nosuch")]) == 2
    assert f"{tmp_path / 'nosuch'} does not exist" in capsys.readouterr().err
    (tmp_path / "config.yaml").write_text("preset: quick\ntrials: 2\n")
    assert main(["report", str(tmp_path)]) == 2
    assert f"{tmp_path / 'config.yaml'} names no experiment" in capsys.readouterr().err
    (tmp_path / "config.yaml").write_bytes(b"\xff\xfe\x00binary")
    assert main(["report", str(tmp_path)]) == 2
    assert "config.yaml is not UTF-8 text" in capsys.readouterr().err


def test_the_command_loads_torch_only_in_the_commands_that_need_it():
    """So ``bumarl version`` and ``--help`` start at once, and a Ctrl-C while torch loads falls
    inside the command's own handling (exit 130, one line) instead of a traceback."""
    probe = "import sys; from bumarl.cli import main; main(['version']); "
    probe += "print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["bumarl", __version__, "False"]
