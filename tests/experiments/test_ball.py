"""The ball experiment: determinism, batching, claims computed from CSVs, and a slow C2 check."""

import numpy as np
import pytest
import scipy.stats

from bumarl.agents.reservoir import draw_weights
from bumarl.analysis.tables import read_csv
from bumarl.config import from_dict
from bumarl.experiments.ball import (
    CONDITIONS,
    EPISODE_COLUMNS,
    INTEREST_COLUMNS,
    BallExperiment,
    BallExperimentConfig,
    BallTrials,
    ball_claims,
    run_trials,
)

TINY = {
    "trials": 3,
    "episodes": 2,
    "env": {"max_steps": 25},
    "shaper": {"predictor": {"reservoir": {"n_res": 30}}},
    "learner": {"reservoir": {"n_res": 30}},
}


def _cfg(**over):
    data = {**TINY, **over}
    return from_dict(BallExperimentConfig, data)


def test_same_seed_same_bytes_different_seed_different(tmp_path):
    for name, seed in [("a", 0), ("b", 0), ("c", 1)]:
        (tmp_path / name).mkdir()
        run_trials(_cfg(seed=seed), tmp_path / name)
    a, b, c = ((tmp_path / n / "episodes.csv").read_bytes() for n in "abc")
    assert a == b
    assert a != c
    assert (tmp_path / "a" / "interests.csv").read_bytes() == (
        tmp_path / "b" / "interests.csv"
    ).read_bytes()


def test_batch_of_trials_equals_single_trials():
    """Trial b of a batch equals the same trial run alone (its own seeds, same reservoirs)."""
    batch = BallTrials(_cfg(trials=3), ("interests",))
    singles = [BallTrials(_cfg(trials=1), ("interests",), first_trial=b) for b in range(3)]
    for _ in range(2):
        together = batch.episode()
        for b, single in enumerate(singles):
            alone = single.episode()
            for key in ("return", "utility_return", "policy_scale", "steps", "zeta"):
                np.testing.assert_allclose(alone[key][0], together[key][b], rtol=1e-4, atol=1e-5)


def test_conditions_in_one_batch_equal_separate_batches():
    """Both conditions share a batch; each condition's rows equal a batch of that condition."""
    both = BallTrials(_cfg(), ("interests", "no-interests"))
    alone = {c: BallTrials(_cfg(), (c,)) for c in ("interests", "no-interests")}
    for _ in range(2):
        together = both.episode()
        for k, c in enumerate(("interests", "no-interests")):
            single = alone[c].episode()
            rows = slice(3 * k, 3 * k + 3)
            for key in ("return", "utility_return", "policy_scale", "zeta"):
                np.testing.assert_allclose(single[key], together[key][rows], rtol=1e-4, atol=1e-5)
    assert both.row_condition == ["interests"] * 3 + ["no-interests"] * 3
    assert both.row_trial == [0, 1, 2, 0, 1, 2]


def _fake_tables(left_wins: bool, n_trials=8, n_eps=10):
    """Tables in which the effects appear only where the claims look: the returns' edge in the
    last 10 % of episodes (the opposite before), the lower scale and the team interests at the
    final episode. Claims computed from other episodes come out the other way."""
    rng = np.random.default_rng(0)
    ep_rows, int_rows = [], []
    for cond in ("interests", "no-interests"):
        for t in range(n_trials):
            for e in range(n_eps):
                last = e == n_eps - 1  # _cfg's last_fraction 0.1 of 10 episodes: the final one
                edge = (1.0 if left_wins else -1.0) if cond == "interests" else 0.0
                edge = edge if last else -edge
                noise = rng.normal(0, 0.1)
                for a in range(4):
                    sign = 1 if a < 2 else -1
                    lower = cond == "interests" and a < 2 and last
                    scale = (0.5 if lower else 2.0) + rng.normal(0, 0.01)
                    ep_rows.append([cond, t, e, a, sign * (edge + noise), 50, 0.0, scale, 0])
                    for tgt in range(4):
                        team = (a < 2) == (tgt < 2)
                        z = 1.0 if a == tgt else (0.9 if team else -0.9)
                        known = cond == "interests" and last
                        int_rows.append([cond, t, e, a, tgt, z if known or a == tgt else 0.0])
    as_table = lambda cols, rows: {  # noqa: E731
        c: np.array([r[i] for r in rows], dtype=object if i == 0 else float)
        for i, c in enumerate(cols)
    }
    return as_table(EPISODE_COLUMNS, ep_rows), as_table(INTEREST_COLUMNS, int_rows)


def test_claims_follow_the_data():
    cfg = _cfg()
    episodes, interests = _fake_tables(left_wins=True)
    claims = {c.id: c for c in ball_claims(cfg, episodes, interests)}
    assert {k: c.holds for k, c in claims.items()} == {
        "C1": True,
        "C2": True,
        "C3": True,
        "C4": True,
    }
    # C1 pairs the teams' returns of each trial (they are exact negatives): a one-sample test
    # of the per-trial left - right difference over the last episode, not Welch's.
    final = (episodes["episode"] == 9) & (episodes["condition"] == "interests")
    per_trial = {
        team: np.array(
            [
                episodes["return"][
                    final & np.isin(episodes["agent"], agents) & (episodes["trial"] == k)
                ].mean()
                for k in range(8)
            ]
        )
        for team, agents in (("left", (0, 1)), ("right", (2, 3)))
    }
    diff = per_trial["left"] - per_trial["right"]
    expected = scipy.stats.ttest_1samp(diff, 0.0, alternative="greater").pvalue
    assert claims["C1"].value == pytest.approx(expected, rel=1e-9)
    claims = {c.id: c for c in ball_claims(cfg, *_fake_tables(left_wins=False))}
    assert not claims["C1"].holds and not claims["C4"].holds
    assert claims["C2"].value == 1.0 and claims["C3"].holds  # interests and scales unchanged


def _rows(table, keep):
    """The rows of ``table`` that the mask ``keep`` marks."""
    return {c: v[keep] for c, v in table.items()}


def _without(table, drop):
    """``table`` without the rows of the (condition, trial) pairs in ``drop``."""
    keep = np.ones(len(table["trial"]), dtype=bool)
    for cond, trial in drop:
        keep &= ~((table["condition"] == cond) & (table["trial"] == trial))
    return _rows(table, keep)


@pytest.mark.parametrize(
    "missing",
    [{("interests", 1), ("no-interests", 2)}, {("interests", 1)}, {("no-interests", 5)}],
)
def test_claims_pair_the_conditions_by_trial_id(missing):
    """A trial that one condition lacks is left out of the paired tests; the others stay paired
    by trial id (position would pair trial k of one condition with trial k + 1 of the other)."""
    cfg = _cfg()
    episodes, interests = _fake_tables(left_wins=True)
    # Per-trial differences, so that pairing the wrong trials changes the statistics.
    rng = np.random.default_rng(1)
    episodes["policy_scale"] = (
        episodes["policy_scale"] + rng.normal(0, 0.3, 8)[episodes["trial"].astype(int)]
    )
    gone = {t for _, t in missing}
    both = {(c, t) for c in ("interests", "no-interests") for t in gone}
    got = ball_claims(cfg, _without(episodes, missing), _without(interests, missing))
    want = ball_claims(cfg, _without(episodes, both), _without(interests, both))
    for g, w in zip(got, want, strict=True):
        if g.id in ("C3", "C4"):
            assert g.value == pytest.approx(w.value, rel=1e-12), g.id
        assert np.isfinite(g.value), g.id
    full = {c.id: c.value for c in ball_claims(cfg, episodes, interests)}
    assert {c.id: c.value for c in got}["C3"] != full["C3"]  # the trial was left out


def _stated(claims):
    return [(c.id, c.value, c.statement) for c in claims]


def test_a_partial_runs_claims_use_the_episodes_written_for_every_trial():
    """A run stopped mid-block wrote its last episode for some trials only, and interests.csv
    lags episodes.csv: the claims are those of the episodes both hold for every trial."""
    cfg = _cfg()
    episodes, interests = _fake_tables(left_wins=True)
    # Episode 9 written for 11 of the 16 (condition, trial) pairs; interests.csv has episode 8
    # for the first condition's trials only.
    ep9 = np.flatnonzero(episodes["episode"] == 9)
    cut_ep = _rows(episodes, episodes["episode"] < 9)
    partial_ep = {c: np.concatenate([cut_ep[c], episodes[c][ep9[: 11 * 4]]]) for c in episodes}
    partial_int = _rows(
        interests,
        (interests["episode"] < 8)
        | ((interests["episode"] == 8) & (interests["condition"] == "interests")),
    )
    got = ball_claims(cfg, partial_ep, partial_int)
    want = ball_claims(
        cfg, _rows(episodes, episodes["episode"] < 8), _rows(interests, interests["episode"] < 8)
    )
    assert _stated(got) == _stated(want)
    assert all(c.value is not None and np.isfinite(c.value) for c in got)
    # episodes.csv alone partial (interests.csv whole to episode 8).
    got = ball_claims(cfg, partial_ep, _rows(interests, interests["episode"] < 9))
    want = ball_claims(cfg, cut_ep, _rows(interests, interests["episode"] < 9))
    assert _stated(got) == _stated(want)
    none = ball_claims(cfg, partial_ep, _rows(interests, interests["episode"] < 0))
    assert all(c.value is None and "not written a whole episode" in c.statement for c in none)


def test_claims_with_one_condition_only():
    episodes, interests = _fake_tables(left_wins=True)
    keep = episodes["condition"] == "interests"
    episodes = _rows(episodes, keep)
    claims = ball_claims(_cfg(), episodes, interests)
    assert [c.id for c in claims] == ["C1", "C2", "C3", "C4"]
    # C3 and C4 compare the two conditions: listed as not evaluated, never as holding.
    for c in claims[2:]:
        assert c.value is None and not c.holds and "not evaluated" in c.statement
    full = _fake_tables(left_wins=True)[0]
    ablation = _rows(full, full["condition"] == "no-interests")
    ablation_claims = ball_claims(_cfg(), ablation, interests)
    assert [c.id for c in ablation_claims] == ["C1", "C2", "C3", "C4"]
    assert not any(c.holds for c in ablation_claims)


def test_presets_resolve():
    for preset in BallExperiment.presets.values():
        from_dict(BallExperimentConfig, preset)


@pytest.mark.slow
def test_interests_find_the_teams_on_a_reduced_budget(tmp_path):
    """C2 on a reduced budget: teammates > 0.5, opponents < -0.5 in >= 90 % of pairs."""
    cfg = from_dict(
        BallExperimentConfig,
        {
            **BallExperiment.presets["quick"],
            "trials": 8,
            "episodes": 30,
            "conditions": ["interests"],
        },
    )
    run_trials(cfg, tmp_path)
    claims = {
        c.id: c
        for c in ball_claims(
            cfg, read_csv(tmp_path / "episodes.csv"), read_csv(tmp_path / "interests.csv")
        )
    }
    assert claims["C2"].holds, claims["C2"].value


def _poison(
    trials: BallTrials, at_step: int, what: str, persist: bool = False, row: int = 1
) -> None:
    """Make the environment return NaN for batch row ``row``, agent 2 at one step
    (``persist``: at every step from then on, as a game whose state went NaN and that then
    stays frozen)."""
    real_step, count = trials.env.step, [0]

    def step(actions):
        obs, reward, done = real_step(actions)
        if count[0] == at_step or (persist and count[0] > at_step):
            if what == "reward":
                reward = reward.clone()
                reward[row, 2] = float("nan")
            else:
                obs = obs.clone()
                obs[row, 2, 0] = float("inf")
        count[0] += 1
        return obs, reward, done

    trials.env.step = step


@pytest.mark.parametrize(
    ("what", "conditions", "trials", "row", "named"),
    [
        ("reward", ("interests",), 2, 1, "condition 'interests', trial 1"),
        ("observation", ("interests",), 2, 1, "condition 'interests', trial 1"),
        # row 4 of two conditions of 3 trials is no-interests' trial 1 (it read "trial 4")
        ("reward", CONDITIONS, 3, 4, "condition 'no-interests', trial 1"),
    ],
)
def test_non_finite_environment_output_stops_naming_condition_trial_agent_and_step(
    what, conditions, trials, row, named
):
    batch = BallTrials(_cfg(trials=trials), conditions)
    _poison(batch, at_step=4, what=what, row=row)
    with pytest.raises(
        ValueError, match=f"non-finite {what} for {named}, agent 2 at episode 0, step 4"
    ):
        batch.episode()


def test_a_condition_named_twice_is_refused():
    with pytest.raises(ValueError, match=r"each once, got \['interests', 'interests'\]"):
        BallTrials(_cfg(), ("interests", "interests"))


def test_a_diverged_learner_stops_naming_its_learning_rates():
    trials = BallTrials(_cfg(nonfinite="drop"), ("interests",))
    act = trials.learner.act

    def diverged():
        a = act()
        a[1, 2, 0] = float("nan")
        return a

    trials.learner.act = diverged
    with pytest.raises(ValueError, match=r"actor-critic has diverged .* learner\.lr_critic"):
        trials.episode()


def test_a_dropped_trial_is_counted_once_while_the_others_play_on():
    """A game whose state went non-finite stays frozen at it (its output stays NaN); the trial
    ended at that step is not checked again, so it counts one dropped step, as alone."""
    trials = BallTrials(_cfg(nonfinite="drop"), ("interests",))
    _poison(trials, at_step=4, what="observation", persist=True)
    stats = trials.episode()
    assert stats["steps"].tolist()[1] == 4 and min(stats["steps"][[0, 2]]) > 5
    assert stats["dropped_steps"].tolist() == [0, 1, 0]
    assert all(np.isfinite(v).all() for v in stats.values())


def test_non_finite_steps_can_be_dropped_and_counted():
    clean = BallTrials(_cfg(nonfinite="drop"), ("interests",)).episode()
    trials = BallTrials(_cfg(nonfinite="drop"), ("interests",))
    _poison(trials, at_step=4, what="reward")
    stats = trials.episode()
    assert stats["dropped_steps"].tolist() == [0, 1, 0]
    assert all(np.isfinite(v).all() for v in stats.values())
    for key in ("return", "utility_return", "policy_scale", "zeta"):  # the others: untouched
        np.testing.assert_array_equal(stats[key][[0, 2]], clean[key][[0, 2]])
    # Trial 1's policy scale is averaged over the 4 steps it counts, as its steps are; the scale
    # hardly moves within an episode (summed over 5 steps and divided by 4 it read 25 % high).
    assert stats["steps"][1] == 4
    np.testing.assert_allclose(stats["policy_scale"][1], clean["policy_scale"][1], rtol=0.02)


@pytest.mark.parametrize("use_action", [True, False])
def test_the_check_draws_the_reservoirs_that_the_run_builds(use_action):
    """BallExperiment.check draws each reservoir before anything is written (a draw of spectral
    radius 0 is refused there); the run then builds exactly those draws, from the cache."""
    cfg = _cfg(seed=7, shaper={**TINY["shaper"], "use_action": use_action})
    draw_weights.cache_clear()
    BallExperiment().check(cfg)
    assert draw_weights.cache_info().currsize == 2  # the shapers' and the learners'
    BallTrials(cfg, ("interests",))
    info = draw_weights.cache_info()
    assert (info.currsize, info.hits) == (2, 2)
