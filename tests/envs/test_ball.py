"""Tests of the ball game (bumarl.envs.ball): hand-checked physics, batching and the PettingZoo API.

The physics tests run in float64 and set the state by hand, with the agents parked away from
the ball unless a test needs them, so that every expected number can be checked on paper.
With the default ``advance_ball_per_agent=True`` the ball moves ``vb * dt`` once per agent, so
four times per step; ``dt = 0.02``.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from bumarl.config import ConfigError
from bumarl.envs.ball import BallConfig, BallGame, ball_v0, parallel_env

DT = 0.02
# Strip centres, with y chosen so that no agent touches a ball at y >= 0.5.
PARKED = [(-1.5, -0.7), (-0.5, -0.7), (0.5, -0.9), (1.5, -0.9)]


def make_game(
    ball: list[tuple[float, float, float, float]], config: BallConfig | None = None
) -> BallGame:
    """A float64 game per row of ``ball`` (x, y, vx, vy), agents parked."""
    game = BallGame(len(ball), config or BallConfig(), dtype=torch.float64)
    game.reset(seeds=list(range(len(ball))))
    game.agent_pos = torch.tensor([PARKED] * len(ball), dtype=torch.float64)
    state = torch.tensor(ball, dtype=torch.float64)
    game.ball_pos, game.ball_vel = state[:, :2].clone(), state[:, 2:].clone()
    return game


def still(game: BallGame) -> torch.Tensor:
    """Zero actions for every agent of every game."""
    return torch.zeros(game.batch_size, 4, 2, dtype=torch.float64)


def test_reset_starts_agents_at_strip_centres_with_agent_0_fixed() -> None:
    game = BallGame(3)
    obs = game.reset(seeds=[0, 1, 2])
    assert obs.shape == (3, 4, 6) and obs.dtype == torch.float32
    # The original put agent 0 at agent 1's x = -0.5; it belongs at its own strip's centre.
    expected_x = torch.tensor([-1.5, -0.5, 0.5, 1.5]).expand(3, 4)
    assert torch.equal(obs[:, :, 0], expected_x)
    assert torch.equal(obs[:, :, 1], torch.zeros(3, 4))
    # Ball at rest at x = 0, y ~ U(-1, 1), seen alike by all four agents.
    assert torch.equal(obs[:, :, 2], torch.zeros(3, 4))
    assert torch.equal(obs[:, :, 4:], torch.zeros(3, 4, 2))
    ball_y = obs[:, 0, 3]
    assert torch.equal(obs[:, :, 3], ball_y[:, None].expand(3, 4))
    assert bool((ball_y.abs() <= 1).all()) and len(set(ball_y.tolist())) == 3
    assert game.team.tolist() == [0, 0, 1, 1]


def test_x_wall_bounce_uses_wall_restitution() -> None:
    game = make_game([(1.99, 0.5, 1.0, 0.0)])
    obs, _, _ = game.step(still(game))
    # Sub-step 1 reaches x = 2.01, is mirrored to 1.99 and vx = -0.72; three more sub-steps.
    assert obs[0, 0, 2].item() == pytest.approx(1.99 - 3 * 0.72 * DT)
    assert obs[0, 0, 4].item() == pytest.approx(-0.72)
    assert obs[0, 0, 5].item() == 0.0


def test_y_wall_bounce_uses_restitution() -> None:
    game = make_game([(0.25, 0.99, 0.0, 1.0)])
    obs, _, _ = game.step(still(game))
    assert obs[0, 0, 3].item() == pytest.approx(0.99 - 3 * 0.8 * DT)
    assert obs[0, 0, 5].item() == pytest.approx(-0.8)


def test_ball_advances_once_per_agent_unless_flag_is_off() -> None:
    ball = [(0.25, 0.5, 1.0, -0.5)]
    quirk = make_game(ball)
    obs, _, _ = quirk.step(still(quirk))
    assert obs[0, 0, 2:4].tolist() == pytest.approx([0.25 + 4 * DT, 0.5 - 4 * 0.5 * DT])
    fixed = make_game(ball, BallConfig(advance_ball_per_agent=False))
    obs, _, _ = fixed.step(still(fixed))
    assert obs[0, 0, 2:4].tolist() == pytest.approx([0.25 + DT, 0.5 - 0.5 * DT])


def test_ball_bounces_off_a_still_paddle_with_restitution() -> None:
    # Ball moving at vx = -1 onto agent 1's paddle face at x = -0.5 + 0.05.
    game = make_game([(-0.395, 0.0, -1.0, 0.0)])
    game.agent_pos[0, 1] = torch.tensor([-0.5, 0.0], dtype=torch.float64)
    obs, _, _ = game.step(still(game))
    # Agent 0's sub-step moves the ball to -0.415; agent 1's pushes it out to the contact
    # distance r + half-width = 0.11 (x = -0.39) and exchanges momentum with masses 1 and 0.01:
    # vb' = (mb - e ma) vb / (ma + mb) = 0.79 / 1.01; then three sub-steps at vb'.
    vb = 0.79 / 1.01
    assert obs[0, 0, 2].item() == pytest.approx(-0.39 + 3 * vb * DT)
    assert obs[0, 0, 4].item() == pytest.approx(vb)


def test_moving_paddle_hits_ball_and_speed_is_clipped() -> None:
    game = make_game([(-0.38, 0.0, 0.0, 0.0)])
    game.agent_pos[0, 1] = torch.tensor([-0.5, 0.0], dtype=torch.float64)
    act = still(game)
    act[0, 1] = torch.tensor([1.0, 0.0])
    obs, _, _ = game.step(act)
    # The paddle moves to -0.48, overlapping the ball by 0.11 - 0.1;
    # vb' = (1 + e) ma va / (ma + mb).
    vb = 1.8 / 1.01
    assert obs[0, 1, 0].item() == pytest.approx(-0.48)
    assert obs[0, 0, 2].item() == pytest.approx(-0.38 + 0.01 + 3 * vb * DT)
    # Within the step the ball moved at 1.78; its velocity is clipped to 1.5 at the end.
    assert obs[0, 0, 4:].tolist() == [1.5, 0.0]


def test_ball_on_top_of_paddle_is_pushed_to_the_top_face() -> None:
    game = make_game([(-0.5, 0.3, 0.0, 0.0)])
    game.agent_pos[0, 1] = torch.tensor([-0.5, 0.0], dtype=torch.float64)
    obs, _, _ = game.step(still(game))
    # Through the top face the contact distance is r + half-height = 0.06 + 0.25.
    assert obs[0, 0, 2:].tolist() == pytest.approx([-0.5, 0.31, 0.0, 0.0])


def test_rewards_are_plus_and_minus_half_ball_x() -> None:
    game = make_game([(0.6, 0.8, 0.0, 0.0), (-0.4, 0.8, 0.0, 0.0)])
    _, rewards, done = game.step(still(game))
    expected = [[0.3, 0.3, -0.3, -0.3], [-0.2, -0.2, 0.2, 0.2]]
    torch.testing.assert_close(rewards, torch.tensor(expected, dtype=torch.float64))
    assert done.tolist() == [False, False]


def test_termination_past_end_x_then_frozen_until_reset() -> None:
    game = make_game([(1.7, 0.5, 1.5, 0.0), (0.25, 0.5, 0.0, 0.0)])
    _, rewards, done = game.step(still(game))
    # 1.7 + 4 * 1.5 * 0.02 = 1.82 > 1.8.
    assert done.tolist() == [True, False]
    assert game.terminated.tolist() == [True, False] and game.truncated.tolist() == [False, False]
    assert rewards[0].tolist() == pytest.approx([0.91, 0.91, -0.91, -0.91])
    before = (game.agent_pos.clone(), game.ball_pos.clone(), game.ball_vel.clone())
    act = still(game)
    act[:, :, 0] = 5.0
    _, rewards, done = game.step(act)
    assert torch.equal(game.agent_pos[0], before[0][0])
    assert torch.equal(game.ball_pos[0], before[1][0])
    assert torch.equal(game.ball_vel[0], before[2][0])
    assert rewards[0].tolist() == [0.0] * 4 and done.tolist() == [True, False]
    assert game.t.tolist() == [1, 2]
    assert not torch.equal(game.agent_pos[1], before[0][1])
    game.reset()
    assert game.done.tolist() == [False, False] and game.t.tolist() == [0, 0]


def test_truncation_after_max_steps() -> None:
    game = BallGame(2)
    game.reset(seeds=[3, 4])
    # Ball at rest at x = 0, nobody moves: nothing happens until the step limit.
    for step in range(1, 101):
        _, _, done = game.step(torch.zeros(2, 4, 2))
        assert done.tolist() == [step == 100] * 2
    assert game.truncated.tolist() == [True, True] and game.terminated.tolist() == [False, False]
    assert game.t.tolist() == [100, 100]


def test_agents_clipped_to_their_strips_and_actions_to_max_speed() -> None:
    game = make_game([(0.25, 0.5, 0.0, 0.0)])
    # One step at action 100 moves an agent by max_speed * dt = 0.1 only.
    act = still(game)
    act[0, :, 0], act[0, :, 1] = 100.0, 100.0
    obs, _, _ = game.step(act)
    torch.testing.assert_close(obs[0, :, :2], torch.tensor(PARKED, dtype=torch.float64) + 0.1)
    # Just inside an edge, a full-speed step stops at half the agent's size from the edge.
    hi = [(-1.05, 0.75), (-0.05, 0.75), (0.95, 0.95), (1.95, 0.95)]
    lo = [(-1.95, -0.75), (-0.95, -0.75), (0.05, -0.95), (1.05, -0.95)]
    for edge, sign in ((hi, 1.0), (lo, -1.0)):
        game = make_game([(0.25, 0.5, 0.0, 0.0)])
        game.agent_pos = torch.tensor([edge], dtype=torch.float64) - sign * 0.01
        obs, _, _ = game.step(torch.full((1, 4, 2), 5.0 * sign, dtype=torch.float64))
        torch.testing.assert_close(obs[0, :, :2], torch.tensor(edge, dtype=torch.float64))


def test_batch_of_seven_equals_seven_single_games() -> None:
    seeds = list(range(10, 17))
    batch = BallGame(7)
    singles = [BallGame(1) for _ in seeds]
    noise = torch.Generator().manual_seed(0)
    early_ends = 0
    for episode in range(2):
        # Episode 2 continues each game's generator instead of reseeding.
        obs = batch.reset(seeds=seeds) if episode == 0 else batch.reset()
        single_obs = [
            g.reset(seeds=[s]) if episode == 0 else g.reset()
            for g, s in zip(singles, seeds, strict=True)
        ]
        assert torch.equal(obs, torch.cat(single_obs))
        for _ in range(110):
            # Chase the ball (many collisions), with noise beyond the action clip.
            chase = 10.0 * (obs[:, :, 2:4] - obs[:, :, 0:2])
            act = chase + 3.0 * torch.randn(7, 4, 2, generator=noise)
            obs, rewards, done = batch.step(act)
            outs = [g.step(act[i : i + 1]) for i, g in enumerate(singles)]
            assert torch.equal(obs, torch.cat([o[0] for o in outs]))
            assert torch.equal(rewards, torch.cat([o[1] for o in outs]))
            assert torch.equal(done, torch.cat([o[2] for o in outs]))
        assert bool(batch.done.all())
        early_ends += int((batch.t < 100).sum())
    # Some games ended early, so freezing within a batch was exercised too.
    assert early_ends > 0


@pytest.mark.parametrize("shape", [(2, 4, 3), (4, 2), (3, 4, 2), (2, 3, 2)])
def test_actions_of_wrong_shape_are_rejected(shape: tuple[int, ...]) -> None:
    game = BallGame(2)
    game.reset(seeds=[0, 1])
    with pytest.raises(ValueError, match=r"actions.*\(2, 4, 2\)"):
        game.step(torch.zeros(shape))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_actions_are_rejected(bad: float) -> None:
    game = BallGame(2)
    game.reset(seeds=[0, 1])
    act = torch.zeros(2, 4, 2)
    act[1, 2, 0] = bad
    with pytest.raises(ValueError, match=r"actions.*\(2, 4, 2\).*finite"):
        game.step(act)


def test_other_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="batch_size"):
        BallGame(0)
    with pytest.raises(ConfigError, match="restitution"):
        BallGame(1, BallConfig(restitution=1.5))
    game = BallGame(2)
    with pytest.raises(RuntimeError, match="reset"):
        game.step(torch.zeros(2, 4, 2))
    with pytest.raises(ValueError, match="seeds"):
        game.reset(seeds=[0])
    with pytest.raises(ValueError, match="not both"):
        game.reset(seeds=[0, 1], generators=[torch.Generator(), torch.Generator()])
    with pytest.raises(ConfigError, match="did you mean 'max_steps'"):
        parallel_env(max_step=3)
    env = ball_v0()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="agent_3"):
        env.step({f"agent_{i}": [0.0, 0.0] for i in range(3)})
    with pytest.raises(ValueError, match=r"actions\['agent_0'\].*\(2,\)"):
        env.step({f"agent_{i}": [0.0, 0.0, 0.0] for i in range(4)})
    with pytest.raises(ValueError, match=r"actions\['agent_2'\] is not finite: \[nan, 0.0\]"):
        env.step({f"agent_{i}": [float("nan") if i == 2 else 0.0, 0.0] for i in range(4)})


@pytest.mark.parametrize("seed", [1.5, True, -1, 2**64, "1"])
def test_seeds_that_are_not_ints_in_the_generators_range_are_refused(seed: object) -> None:
    """``int()`` would have truncated 1.5 to the episode of seed 1, and read True as 1."""
    with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*64\)"):
        ball_v0().reset(seed=seed)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"seeds\[1\] must be an int in \[0, 2\*\*64\)"):
        BallGame(2).reset(seeds=[0, seed])  # type: ignore[list-item]


def test_stop_takes_a_bool_mask_of_the_batch() -> None:
    """A [1] mask had broadcast to stop every game; an int mask corrupted ``done``."""
    game = BallGame(4)
    game.reset(seeds=[0, 1, 2, 3])
    for bad in (torch.tensor([True]), torch.tensor([1, 0, 0, 0]), [True, False, False, False]):
        with pytest.raises(ValueError, match=r"games must be a"):
            game.stop(bad)  # type: ignore[arg-type]
    assert not bool(game.done.any())
    game.stop(torch.tensor([False, True, False, False]))
    assert game.done.tolist() == [False, True, False, False]
    # A stopped game stays frozen until reset, while the others play on.
    frozen = (game.agent_pos[1].clone(), game.ball_pos[1].clone())
    moving = game.agent_pos[0].clone()
    for _ in range(2):
        _, _, done = game.step(torch.ones(4, game.n_agents, 2))
        assert done.tolist() == [False, True, False, False]
    assert torch.equal(game.agent_pos[1], frozen[0]) and torch.equal(game.ball_pos[1], frozen[1])
    assert not torch.equal(game.agent_pos[0], moving)


def test_max_cycles_names_the_episode_length_and_render_warns() -> None:
    """PettingZoo's (MPE's) keyword, as its max_cycles_test builds environments."""
    assert parallel_env(max_cycles=4).config.max_steps == 4
    with pytest.raises(ValueError, match="max_steps or max_cycles"):
        parallel_env(max_cycles=4, max_steps=4)
    env = ball_v0()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="does not render"):
        assert env.render() is None


def test_facade_truncates_and_removes_agents() -> None:
    env = parallel_env(max_steps=3)
    obs, infos = env.reset(seed=1)
    assert env.agents == ["agent_0", "agent_1", "agent_2", "agent_3"] and set(infos) == set(obs)
    for step in range(1, 4):
        obs, rewards, terms, truncs, _ = env.step({a: [0.0, 0.0] for a in env.agents})
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
        assert set(truncs.values()) == {step == 3} and set(terms.values()) == {False}
        assert all(isinstance(r, float) for r in rewards.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    assert env.action_space("agent_0").shape == (2,) and env.action_space("agent_0").high[0] == 5
    assert ball_v0.metadata == {"name": "ball_v0", "render_modes": []}


def test_pettingzoo_parallel_api_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(ball_v0(), num_cycles=150)


def test_pettingzoo_parallel_seed_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_seed_test(parallel_env)


def test_max_cycles_is_the_episode_length_and_sets_it() -> None:
    env = ball_v0(max_steps=3)
    assert env.max_cycles == 3
    env.max_cycles = 2
    env.reset(seed=0)
    actions = dict.fromkeys(env.agents, np.zeros(2, np.float32))
    env.step(actions)
    _, _, terminations, truncations, _ = env.step(actions)
    assert all(truncations.values()) and not any(terminations.values())
    with pytest.raises(ValueError, match="max_steps"):
        env.max_cycles = 0
