"""benchmarks/ball_random_play.py: the untrained-play baseline of claim C1, on tiny budgets."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "ball_random_play.py"


def _run(*args: str) -> dict:
    done = subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout)


def test_without_moving_nobody_touches_the_ball_and_random_play_is_reported_per_flag() -> None:
    still = _run("--games", "20", "--scale", "0")  # agents that never move never touch the ball
    for flag in (True, False):
        stats = still[f"advance_ball_per_agent={flag}"]
        assert stats == {
            "left_return_per_agent": 0.0,
            "standard_error": 0.0,
            "untouched_fraction": 1.0,
            "goal_fraction": 0.0,
        }
    moving = _run("--games", "200")
    for flag in (True, False):
        stats = moving[f"advance_ball_per_agent={flag}"]
        assert 0.0 < stats["untouched_fraction"] < 1.0 and stats["standard_error"] > 0.0
        assert 0.0 <= stats["goal_fraction"] < 1.0
    # The flag reaches the game: the ball's advance per agent changes the returns.
    per_flag = [moving[f"advance_ball_per_agent={flag}"] for flag in (True, False)]
    assert per_flag[0]["left_return_per_agent"] != per_flag[1]["left_return_per_agent"]
