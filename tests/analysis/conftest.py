"""A small synthetic chapter-2 run: 2 conditions x 3 trials x 5 episodes x 4 agents."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bumarl.analysis.tables import write_csv

EPISODE_COLUMNS = [
    "condition", "trial", "episode", "agent", "return", "steps", "utility_return", "policy_scale"
]  # fmt: skip
INTEREST_COLUMNS = ["condition", "trial", "episode", "observer", "target", "zeta"]
CONDITIONS = ["no-interests", "interests"]
TRIALS, EPISODES, AGENTS = 3, 5, 4
INITIAL_SCALE = 2.0


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """A folder with episodes.csv and interests.csv shaped like the ball game (Fig. 2.6-2.8)."""
    rng = np.random.default_rng(0)
    team = np.array([1.0, 1.0, -1.0, -1.0])  # the left team wins with interests
    structure = np.outer(team, team)  # +1 within teams, -1 across
    episodes, interests = [], []
    for c, cond in enumerate(CONDITIONS):
        for trial in range(TRIALS):
            for ep in range(EPISODES):
                progress = ep / (EPISODES - 1)
                for agent in range(AGENTS):
                    ret = c * team[agent] * progress + 0.3 * rng.normal()
                    scale = INITIAL_SCALE * (1 - 0.5 * c * progress) + 0.05 * rng.normal()
                    # An undefined utility in one cell exercises the contract's empty cells.
                    utility = None if (trial, ep, agent) == (0, 0, 0) else ret + 0.1
                    episodes.append([cond, trial, ep, agent, ret, 100, utility, scale])
                zeta = c * progress * structure + 0.1 * rng.normal(size=structure.shape)
                np.fill_diagonal(zeta, 1.0)
                for i in range(AGENTS):
                    for j in range(AGENTS):
                        interests.append([cond, trial, ep, i, j, float(np.clip(zeta[i, j], -1, 1))])
    write_csv(tmp_path / "episodes.csv", EPISODE_COLUMNS, episodes)
    write_csv(tmp_path / "interests.csv", INTEREST_COLUMNS, interests)
    return tmp_path
