"""summary.json and report.md follow the results contract (SPEC §6, check_results.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bumarl.analysis.report import SUMMARY_KEYS, write_report, write_summary
from bumarl.analysis.stats import Claim

CLAIM_KEYS = ["id", "statement", "statistic", "value", "threshold", "holds"]


def _claims() -> list[Claim]:
    p = np.float64(1e-6)
    return [
        Claim("scale-left", "agent 1's scale | falls with interests", "welch p", p, 0.05, p < 0.05),
        Claim("undefined", "no episodes to compare", "mean", float("nan"), None, False),
    ]


def test_summary_is_strict_json_with_the_contract_keys(tmp_path: Path) -> None:
    extra = {"mean_return": np.array([1.4, np.nan]), "n_trials": np.int64(3)}
    written = write_summary(tmp_path, "ball", "quick", _claims(), wall_s=12.5, extra=extra)
    text = (tmp_path / "summary.json").read_text()
    assert "NaN" not in text
    s = json.loads(text)
    assert s == written
    assert list(s)[:4] == list(SUMMARY_KEYS)
    assert s["experiment"] == "ball" and s["preset"] == "quick" and s["wall_s"] == 12.5
    assert s["mean_return"] == [1.4, None] and s["n_trials"] == 3
    for c in s["claims"]:
        assert list(c) == CLAIM_KEYS and isinstance(c["holds"], bool)
    assert s["claims"][0]["holds"] is True and s["claims"][1]["value"] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no temp file left


def test_summary_extra_may_not_override_contract_keys(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="claims"):
        write_summary(tmp_path, "ball", "quick", _claims(), 1.0, extra={"claims": []})


def test_report_lists_claims_and_links_figures_relatively(tmp_path: Path) -> None:
    out = tmp_path / "run"
    summary = write_summary(out, "ball", "paper", _claims(), wall_s=3725.0)
    figures = [out / "figures" / "learning_curves.png", "figures/policy_scales.png"]
    report = write_report(out, "Ball game", summary, figures, notes="Smoothed over 10 episodes.")
    text = report.read_text()
    assert text.startswith("# Ball game\n")
    assert "`ball`" in text and "`paper`" in text and "3725 s (1 h 02 min)" in text
    assert "1 of 2 claims hold." in text
    assert (
        "| scale-left | agent 1's scale \\| falls with interests | welch p | 1e-06 | 0.05 | yes |"
        in text
    )
    assert "| undefined | no episodes to compare | mean | – | – | **no** |" in text
    assert "![learning_curves](figures/learning_curves.png)" in text
    assert "![policy_scales](figures/policy_scales.png)" in text
    assert text.rstrip().endswith("Smoothed over 10 episodes.")


def test_a_value_that_rounds_to_its_threshold_shows_the_digits_that_tell_them_apart(
    tmp_path: Path,
) -> None:
    claims = [
        Claim("near", "a p just below 0.05", "p", 0.0499996, 0.05, True),
        Claim("at", "a p at 0.05", "p", 0.05, 0.05, False),
        Claim("far", "a p well above", "p", 0.123456, 0.05, False),
    ]
    summary = write_summary(tmp_path, "ball", "quick", claims, wall_s=1.0)
    text = write_report(tmp_path, "t", summary, []).read_text()
    assert "| p | 0.0499996 | 0.05 | yes |" in text
    assert "| p | 0.05 | 0.05 | **no** |" in text and "| p | 0.1235 | 0.05 | **no** |" in text


CHECKER = Path(__file__).resolve().parents[3] / "shared" / "check_results.py"


@pytest.mark.skipif(not CHECKER.is_file(), reason="shared/check_results.py not beside the repo")
def test_a_full_output_folder_passes_check_results(run_dir: Path) -> None:
    import importlib.util

    from bumarl.analysis.figures import interest_matrices, learning_curves, policy_scales

    spec = importlib.util.spec_from_file_location("check_results", CHECKER)
    assert spec is not None and spec.loader is not None
    checker = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(checker)

    (run_dir / "config.yaml").write_text("experiment: ball\n")
    figures = [
        learning_curves(run_dir / "episodes.csv", run_dir / "figures" / "learning_curves.png"),
        policy_scales(run_dir / "episodes.csv", run_dir / "figures" / "policy_scales.png", 2.0),
        interest_matrices(run_dir / "interests.csv", run_dir / "figures" / "interests.png"),
    ]
    summary = write_summary(run_dir, "ball", "quick", _claims(), wall_s=1.0)
    write_report(run_dir, "Ball game", summary, figures)
    assert checker.check(run_dir) == []
