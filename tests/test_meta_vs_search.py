"""benchmarks/meta_vs_search.py on a tiny budget: its table, costs and batched grid."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch

from bumarl.dynamics.data import dataset, dataset_path, split_by_episode
from bumarl.dynamics.meta import weighted_objective
from bumarl.dynamics.trainer import ModelTrainer, TrainerConfig

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "meta_vs_search.py"
N_TRANSITIONS = 800  # four lunar episodes: 461 / 175 / 164 transitions after the split
EPOCHS = 2


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("meta_vs_search", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    # As when it runs as a script: its folder on the path while it imports the benchmarks'
    # shared helpers (_common), and off it afterwards.
    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(SCRIPT.parent))
        spec.loader.exec_module(module)
    return module


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("BUMARL_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_main_tiny_budget(
    bench: ModuleType, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "result.json"
    argv = ["--setting", "H=3", "w_wm=0.5", "--trials", "1", "--epochs", str(EPOCHS)]
    argv += ["--n-transitions", str(N_TRANSITIONS), "--out", str(out)]
    result = bench.main(argv)

    assert (cache / "data" / f"lunar-seed0-n{N_TRANSITIONS}.npz").is_file()
    assert [r["setting"] for r in result["results"]] == ["H=3", "w_wm=0.5"]
    expected = {
        "SPMO+MO": 2 * EPOCHS,
        "IDMO+MO": 2 * EPOCHS,
        "Grid SPMO (val-selected)": 11 * EPOCHS,
        "Grid SPMO (oracle, test-selected)": 11 * EPOCHS,
        "TPE SPMO (val-selected)": 11 * EPOCHS,
    }
    printed = capsys.readouterr().out
    for r in result["results"]:
        rows = r["rows"]
        assert {row["method"]: row["cost"] for row in rows} == expected
        assert [row["method"] for row in rows] == list(expected)
        for row in rows:
            assert math.isfinite(row["test"][0]) and row["wall_s"] >= 0
        grid, tpe = r["grid"], r["tpe"]
        assert len(grid["test"]) == 11 and len(tpe["trials"][0]) == 11
        # Selection by validation, the oracle by test; the gap reference is the grid's pick.
        val = [v[0] for v in grid["val"]]
        test = [v[0] for v in grid["test"]]
        assert grid["selected"]["alpha"] == [bench.GRID[val.index(min(val))]]
        assert grid["oracle"]["test"] == [min(test)]
        assert rows[2]["gap"][0] == 0.0
        assert rows[3]["test"][0] <= rows[2]["test"][0]
        trials = tpe["trials"][0]
        assert tpe["selected"]["val"] == [min(t["val"] for t in trials)]
        assert all(0.0 <= t["alpha"] <= 1.0 for t in trials)
        assert all(0.0 < a < 1.0 for a in r["mo"]["SPMO+MO"]["alpha"])
    for where in ("lunar H=3", "lunar w_wm=0.5"):
        table = result["tables"][where]
        assert table in printed
        for method in expected:
            assert f"| {method} |" in table
    saved = json.loads(out.read_text())
    assert saved["tables"] == result["tables"]
    assert saved["args"]["setting"] == ["H=3", "w_wm=0.5"]


def test_setting_parsing(bench: ModuleType) -> None:
    args = bench.parse_args(["--setting", "H=10"])
    _, cfg = bench.experiment_config("H=10", args)
    assert cfg.horizons == (10,) and cfg.setting_labels == ["H=10"]
    _, cfg = bench.experiment_config("w_wm=0.5", args)
    assert cfg.w_wm == (0.5,) and cfg.setting_labels == ["w_wm=0.5"]
    assert bench.parse_args([]).setting == ["H=10"]
    for bad in ("H10", "alpha=0.5", "w_wm=2"):
        with pytest.raises(ValueError):
            bench.experiment_config(bad, args)


def test_main_trains_every_method_on_the_device(
    bench: ModuleType, cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What ``main`` hands the trainings: the meta-optimised runs' config and the grid's and
    TPE's device (each stub stops the run once it has seen its device)."""
    seen: dict[str, str] = {}

    class Seen(Exception):
        pass

    def stub(name: str, device_of: Any) -> Any:
        def call(*args: Any) -> Any:
            seen[name] = str(device_of(args))
            if len(seen) < 3:
                return {"wall_s": 0.0}
            raise Seen

        return call

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(bench, "run_mo", stub("mo", lambda a: a[0].device))
    monkeypatch.setattr(bench, "run_grid", stub("grid", lambda a: a[-1]))
    monkeypatch.setattr(bench, "run_tpe", stub("tpe", lambda a: a[-1]))
    with pytest.raises(Seen):
        bench.main(["--device", "cuda", "--n-transitions", str(N_TRANSITIONS)])
    assert seen == {"mo": "cuda", "grid": "cuda", "tpe": "cuda"}


def test_the_device_reaches_every_training(
    bench: ModuleType, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    args = bench.parse_args([])
    assert args.device == "cpu" and bench.experiment_config("H=10", args)[1].device == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    args = bench.parse_args(["--device", "cuda"])
    assert bench.experiment_config("w_wm=0.5", args)[1].device == "cuda"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as done:
        bench.parse_args(["--device", "cuda"])
    assert done.value.code == 2
    assert "--device cuda but torch finds no GPU; allowed here: cpu" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("w_wm=2", "--setting w_wm=2: w_wm=(2.0,) is out of range; allowed: >= 0.0 and <= 1.0"),
        ("H=0", "--setting H=0: horizons=(0,) is out of range; allowed: >= 1"),
        ("H=ten", "--setting H=ten: horizons: expected an integer, got 'ten'"),
        (
            "w_wm=nan",
            "--setting w_wm=nan: w_wm=(nan,): NaN is not allowed; allowed: >= 0.0 and <= 1.0",
        ),
        ("alpha=0.5", "is neither H=<int> nor w_wm=<float>"),
    ],
)
def test_bad_setting_exits_2_with_the_allowed_range(
    bench: ModuleType, capsys: pytest.CaptureFixture[str], setting: str, message: str
) -> None:
    with pytest.raises(SystemExit) as done:
        bench.parse_args(["--setting", setting])
    assert done.value.code == 2
    assert message in capsys.readouterr().err


def test_batched_grid_equals_separate_fixed_alpha_runs(bench: ModuleType, cache: Path) -> None:
    """Slot s of seed t in the batch is the unbatched fixed-alpha run of seed t at alphas[s]."""
    split = split_by_episode(dataset("lunar", n_transitions=N_TRANSITIONS)["lander"])
    train = [torch.as_tensor(x) for x in (split.train.obs, split.train.act, split.train.next_obs)]
    val = [torch.as_tensor(x) for x in (split.val.obs, split.val.act, split.val.next_obs)]
    objective = weighted_objective(val, 0.5)
    config = TrainerConfig(loss="spmo", hidden=(16, 16))
    grid = (0.0, 0.3, 1.0)
    alphas = torch.tensor(grid, dtype=torch.float64).unsqueeze(1).expand(-1, 2)
    cpu = torch.device("cpu")
    batched = bench.FixedAlphaTrainer(train, objective, config, alphas, seed=5, device=cpu)
    assert batched.model.n_models == 6
    batched.fit(EPOCHS)
    scores = batched.scores(objective)
    for s, alpha in enumerate(grid):
        single = ModelTrainer(train, objective, replace(config, alpha=alpha), n_trials=2, seed=5)
        single.train(EPOCHS)
        torch.testing.assert_close(scores[s], single.evaluate(objective), rtol=1e-4, atol=1e-5)


def test_broken_cached_data_file_exits_2(
    bench: ModuleType,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
) -> None:
    monkeypatch.setenv("BUMARL_CACHE", str(tmp_path))
    path = dataset_path("tag", n_transitions=500, cache=tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"half a file")
    with pytest.raises(SystemExit) as done:
        bench.parse_args(["--data", "tag", "--n-transitions", "500"])
    assert done.value.code == 2
    assert f"data file {path} is not a readable .npz archive" in capsys.readouterr().err


def test_gap_is_relative_to_the_grids_magnitude_and_positive_when_worse(bench: ModuleType) -> None:
    """Eq. 3.18's mean NLL may be negative: a gap > 0 must still mean a higher (worse) value."""

    def run(test: list[float], alpha: float = 0.5) -> dict:
        return {"test": test, "alpha": [alpha] * len(test), "cost": 1, "wall_s": 0.0}

    grid = {**run([-2.0, 4.0]), "selected": run([-2.0, 4.0]), "oracle": run([-2.0, 4.0])}
    result = {
        "grid": grid,
        "tpe": {**run([-1.0, 2.0]), "selected": run([-1.0, 2.0])},
        "mo": {name: run([-3.0, 5.0]) for name in bench.MO_ORDER},
    }
    rows = {r["method"]: r for r in bench.summary_rows(result, "spmo")}
    # TPE: (-1 - -2) / 2 = +0.5 (worse) and (2 - 4) / 4 = -0.5 (better): mean 0.
    assert rows["TPE SPMO (val-selected)"]["gap"][0] == pytest.approx(0.0)
    # SPMO+MO: (-3 - -2) / 2 = -0.5 and (5 - 4) / 4 = +0.25: mean -0.125.
    assert rows["SPMO+MO"]["gap"][0] == pytest.approx(-0.125)
