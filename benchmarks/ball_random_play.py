"""Measurement: the 2 v 2 ball game's return under untrained play, the baseline of claim C1.

Every learner starts with mean 0 and scale ``0.4 * action_scale`` (2 on the game's +-5,
SPEC §4). This plays ``--games`` independent games (one batch of :class:`BallGame`) with
actions drawn from exactly that policy, without learning, and reports the left team's mean
return per agent per episode with its standard error over games, the fraction of games in
which nobody touches the ball (it stays at rest at x = 0, and both teams' return is exactly 0:
the reward is ``ball_x / 2`` every step) and the fraction that end in a goal (``|ball_x| >
end_x``); once with the original's ball advance per agent (the default,
``advance_ball_per_agent``) and once without. A left-team return above 0 here is the game's own
bias, which C1 ("with interests, the left team beats the right") does not control for; C4 (with
against without interests) does.

    python benchmarks/ball_random_play.py [--games 4000] [--scale 2.0] [--seed 0] [--save [PATH]]
"""

from __future__ import annotations

import argparse

import torch

from _common import add_save_option, save_result
from bumarl.envs.ball import BallConfig, BallGame
from bumarl.experiments.ball import LEFT, BallExperimentConfig, initial_policy_scale


def random_play(games: int, scale: float, seed: int, advance_ball_per_agent: bool) -> dict:
    """The left team's per-agent return statistics over ``games`` games of random play."""
    game = BallGame(games, BallConfig(advance_ball_per_agent=advance_ball_per_agent))
    game.reset(seeds=list(range(seed, seed + games)))
    gen = torch.Generator().manual_seed(seed)
    left = torch.zeros(games, dtype=torch.float64)
    while not bool(game.done.all()):
        actions = torch.randn(games, BallGame.n_agents, 2, generator=gen) * scale
        _, reward, _ = game.step(actions)  # 0 for a game that has ended
        left += reward[:, LEFT[0]].double()
    return {
        "left_return_per_agent": round(float(left.mean()), 4),
        "standard_error": round(float(left.std() / games**0.5), 4),
        "untouched_fraction": round(float((left == 0).double().mean()), 4),
        "goal_fraction": round(float(game.terminated.double().mean()), 4),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--games", type=int, default=4000)
    initial = initial_policy_scale(BallExperimentConfig())  # 2, as the experiment sets it
    p.add_argument("--scale", type=float, default=initial, help="the policies' initial scale")
    p.add_argument("--seed", type=int, default=0)
    add_save_option(p, "ball_random_play")
    args = p.parse_args()
    result: dict[str, object] = {"games": args.games, "scale": args.scale, "seed": args.seed}
    for flag in (True, False):
        result[f"advance_ball_per_agent={flag}"] = random_play(
            args.games, args.scale, args.seed, flag
        )
    save_result(result, "ball_random_play", args.save)


if __name__ == "__main__":
    main()
