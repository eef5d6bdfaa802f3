"""The 2 v 2 ball game: a batched torch core (:class:`BallGame`) and a PettingZoo facade.

The game of dissertation §2.5.1, specified in SPEC §4, reproduces ``CompetitiveMA-v0`` of the
public gym_MA package (github kbys-t/gym_MA, ``gym_multiagent/envs/competitive_env.py``). Two
teams push a ball along a field ``x in [-2, 2]``, ``y in [-1, 1]``. Each of the four agents
lives in its own x-strip, ``[-2, -1]``, ``[-1, 0]``, ``[0, 1]`` and ``[1, 2]``; the left team
(agents 0 and 1) are 0.1 x 0.5 paddles, the right team (agents 2 and 3) 0.1 x 0.1 squares. An
action is a 2-D velocity, clipped to ``+-max_speed``. Every agent observes
``[own_x, own_y, ball_x, ball_y, ball_vx, ball_vy]``. The left team is rewarded ``+ball_x / 2``
each step and the right team ``-ball_x / 2``, so the game is zero-sum between the teams. The
ball starts at rest at ``x = 0``, ``y ~ U(-1, 1)``; the agents start at the centres of their
strips at ``y = 0``. An episode ends when ``|ball_x| > end_x`` (termination) or after
``max_steps`` steps (truncation); an episode that does both on its last step is terminated,
not truncated.

One step follows the original's order of operations, because that order shapes the dynamics
the published results were obtained on:

1. Clip the actions to ``+-max_speed``, move every agent by ``action * dt``.
2. For agent 0, 1, 2, 3 in turn (the ball state carried from one to the next):

   - *Collision test.* The agent is a rectangle of half-sizes ``(hw, hh)``, the ball a disc
     of radius ``r``. Along the ray from the agent's centre to the ball's centre, the ball
     touches the agent when their distance ``l`` is at most ``l_ab = r + (distance from the
     centre to the rectangle's edge along that ray)``, i.e. ``r + hw / |cos|`` when the ray
     leaves through a vertical face and ``r + hh / |sin|`` otherwise. The original computes
     the ray's angle with ``arctan2``; here the same test is written with the ratios
     ``dx / l`` and ``dy / l`` (the face test ``atan2(|dy|, |dx|) < atan2(hh, hw)`` becomes
     ``|dy| hw <= |dx| hh``; at the corner both faces give the same ``l_ab``), because
     additions, products, quotients and square roots are correctly rounded in every torch
     kernel, while the vectorised and scalar code paths of ``atan2``/``sin``/``cos`` may
     differ in the last bit, which would break "a batch equals its games stacked, bit for
     bit".
   - *Collision response.* A momentum exchange with restitution ``e`` between an agent of
     mass ``m_a`` moving at its (clipped) action velocity ``v_a`` and the ball of mass
     ``m_b``: ``v_b' = ((1 + e) m_a v_a + (m_b - e m_a) v_b) / (m_a + m_b)``, the 1-D
     formula applied to each axis, as the original does. The agent is velocity-controlled
     (and 100 times heavier), so its own velocity is not changed. The ball is then pushed
     out along the ray by the overlap ``l_ab - l``. As in the original there is no test that
     the ball is approaching: a ball resting against a paddle is pushed out.
   - *Ball advance.* The original advances the ball by ``v_b * dt`` inside this loop, once
     per agent (in the colliding branch too, after the push-out), so the ball travels four
     times its nominal speed (docs/SPEC.md §4 corrects the shared SPEC's "once per
     non-colliding agent": the original's colliding branch advances the ball too). With
     ``advance_ball_per_agent=True`` (the default) this quirk is kept, since the published
     results were obtained with it; with ``False`` the ball is advanced once per step, after
     the loop, and the walls below are then applied once more, after that advance.
   - *Walls.* A ball beyond an x-wall is mirrored back and its ``v_x`` multiplied by
     ``-wall_restitution_x`` (0.72, the original's ``0.8 * 0.9``); beyond a y-wall, ``v_y``
     by ``-restitution``; each axis independently (a corner mirrors both), about the wall
     line, for the ball's centre. A ball exactly at an agent's centre (``l = 0``) is pushed out in
     ``+x``, as the original's ``atan2(0, 0) = 0`` does.

3. Clip every agent to its strip (its centre stays half its size inside the strip and the
   field), the ball's position to the field and each axis of its velocity to
   ``+-ball_speed_max``. Collisions are therefore tested on the agents' unclipped new
   positions, and within a step the ball can move faster than ``ball_speed_max`` after a hit;
   both are the original's behaviour and kept.

The one deliberate deviation: the original starts agent 0 at agent 1's position (``x = -0.5``,
outside agent 0's own strip, so its first step teleports it to the strip's edge). Here agent 0
starts at the centre of its own strip, ``x = -1.5``, as SPEC §4 asks.

:class:`BallGame` steps ``B`` independent games at once with torch tensors; the only Python
loop in :meth:`BallGame.step` is the one over the four agents that the sequential ball advance
needs. Randomness (the ball's start height) comes from one ``torch.Generator`` per game, so a
batch of ``B`` games equals ``B`` single games stacked, bit for bit. :class:`ball_v0` wraps one
game as a PettingZoo ``ParallelEnv``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.spaces import Box
from pettingzoo import ParallelEnv
from torch import Tensor

from bumarl.checks import (
    all_finite,
    check_float_dtype,
    check_input,
    check_positive_ints,
    check_seed,
)
from bumarl.config import from_dict, param, to_dict, validate
from bumarl.fusion import fused

FIELD_X = 2.0
"""Half-length of the field: it spans ``x in [-FIELD_X, FIELD_X]``."""
FIELD_Y = 1.0
"""Half-width of the field: it spans ``y in [-FIELD_Y, FIELD_Y]``."""
AGENT_X_RANGES = ((-2.0, -1.0), (-1.0, 0.0), (0.0, 1.0), (1.0, 2.0))
"""The x-strip each agent lives in (agents 0, 1 on the left team, 2, 3 on the right)."""
AGENT_SIZES = ((0.1, 0.5), (0.1, 0.5), (0.1, 0.1), (0.1, 0.1))
"""Full (width, height) of each agent: paddles on the left, squares on the right."""

ParallelStep = tuple[
    dict[str, np.ndarray],
    dict[str, float],
    dict[str, bool],
    dict[str, bool],
    dict[str, dict[str, Any]],
]
"""What :meth:`ball_v0.step` returns: observations, rewards, terminations, truncations, infos."""


@dataclass(frozen=True)
class BallConfig:
    """Parameters of the ball game; the defaults are those of ``CompetitiveMA-v0``."""

    dt: float = param(0.02, "integration time step in seconds", low=0.0, low_open=True, high=1.0)
    max_steps: int = param(100, "episode length in steps (truncation)", low=1, high=1_000_000)
    end_x: float = param(
        1.8,
        "the episode terminates when |ball_x| exceeds this",
        low=0.0,
        low_open=True,
        high=FIELD_X,
        high_open=True,
    )
    max_speed: float = param(
        5.0, "agents' velocity (action) clip per axis", low=0.0, low_open=True, high=100.0
    )
    ball_speed_max: float = param(
        1.5, "ball's velocity clip per axis, applied at the end of a step", low=0.0, low_open=True
    )
    restitution: float = param(
        0.8, "restitution of agent-ball collisions and of the y-walls", low=0.0, high=1.0
    )
    wall_restitution_x: float = param(0.72, "restitution of the x-walls", low=0.0, high=1.0)
    ball_radius: float = param(0.06, "ball radius", low=0.0, low_open=True, high=0.5)
    agent_mass: float = param(1.0, "mass of every agent", low=0.0, low_open=True)
    ball_mass: float = param(0.01, "mass of the ball", low=0.0, low_open=True)
    advance_ball_per_agent: bool = param(
        True,
        "advance the ball once per agent per step (the original's quirk, 4x ball speed)",
        choices=(True, False),
    )


class BallGame:
    """``B`` independent ball games stepped at once.

    The state is public so that tests and analyses can set up a situation by hand:
    ``agent_pos [B, 4, 2]``, ``ball_pos [B, 2]``, ``ball_vel [B, 2]``, ``t [B]`` (steps taken),
    ``done``, ``terminated`` and ``truncated`` (``[B]`` bool). A game that is done stays frozen
    (state unchanged, reward 0, still done) until the next :meth:`reset`, so that all games of
    a batch play their k-th episode in lock-step.
    """

    n_agents = 4
    obs_dim = 6
    act_dim = 2

    def __init__(
        self,
        batch_size: int,
        config: BallConfig = BallConfig(),
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        compile: bool = False,
    ) -> None:
        """Set up ``batch_size`` games; call :meth:`reset` before :meth:`step`.

        ``compile`` fuses the physics of a step with ``torch.compile`` (:mod:`bumarl.fusion`).
        """
        check_positive_ints(batch_size=batch_size)
        check_float_dtype(dtype)
        validate(config)
        self.batch_size = batch_size
        self.config = config
        self.device = torch.device(device)
        self.dtype = dtype
        self.team = torch.tensor([0, 0, 1, 1], device=self.device)
        # +1 for the left team, -1 for the right: rewards are sign * ball_x / FIELD_X.
        self._reward_sign = (1 - 2 * self.team).to(dtype)
        # An agent's centre stays half its size inside its strip and the field.
        strips = list(zip(AGENT_X_RANGES, AGENT_SIZES, strict=True))
        lo = [(x0 + w / 2, -FIELD_Y + h / 2) for (x0, _), (w, h) in strips]
        hi = [(x1 - w / 2, FIELD_Y - h / 2) for (_, x1), (w, h) in strips]
        self._pos_lo = torch.tensor(lo, dtype=dtype, device=self.device)
        self._pos_hi = torch.tensor(hi, dtype=dtype, device=self.device)
        self._start_pos = torch.tensor(
            [((x0 + x1) / 2, 0.0) for x0, x1 in AGENT_X_RANGES], dtype=dtype, device=self.device
        )
        self._field = torch.tensor([FIELD_X, FIELD_Y], dtype=dtype, device=self.device)
        self._wall_damp = torch.tensor(
            [-config.wall_restitution_x, -config.restitution], dtype=dtype, device=self.device
        )
        m_a, m_b, e = config.agent_mass, config.ball_mass, config.restitution
        self._hit_agent_coef = (1 + e) * m_a / (m_a + m_b)
        self._hit_ball_coef = (m_b - e * m_a) / (m_a + m_b)
        self._advance = fused(self._physics, compile)
        self._generators: list[torch.Generator] = []
        self._start_state([0.0] * batch_size)
        self._started = False

    def reset(
        self,
        seeds: Sequence[int] | None = None,
        generators: Sequence[torch.Generator] | None = None,
    ) -> Tensor:
        """Start a new episode in every game and return the observations ``[B, 4, 6]``.

        ``seeds`` (one per game) seeds a fresh generator per game; ``generators`` (one per
        game) are used as given and advanced. With neither, each game continues its generator
        from the previous reset (the first reset seeds them from OS entropy), so episode k of
        game j depends only on game j's seed.
        """
        if seeds is not None and generators is not None:
            raise ValueError("pass seeds or generators, not both")
        if seeds is not None:
            if len(seeds) != self.batch_size:
                raise ValueError(f"seeds must hold {self.batch_size} seeds, got {len(seeds)}")
            self._generators = [
                torch.Generator().manual_seed(check_seed(f"seeds[{j}]", s))
                for j, s in enumerate(seeds)
            ]
        elif generators is not None:
            if len(generators) != self.batch_size:
                raise ValueError(
                    f"generators must hold {self.batch_size} generators, got {len(generators)}"
                )
            self._generators = list(generators)
        elif not self._generators:
            self._generators = [torch.Generator() for _ in range(self.batch_size)]
            for g in self._generators:
                g.seed()
        ball_y = [
            2.0 * float(torch.rand((), generator=g, device=g.device, dtype=torch.float64)) - 1.0
            for g in self._generators
        ]
        self._start_state(ball_y)
        self._started = True
        return self._obs()

    def _start_state(self, ball_y: Sequence[float]) -> None:
        """Put every game in its start state, the ball at rest at ``(0, ball_y[b])``."""
        b = self.batch_size
        self.agent_pos = self._start_pos.expand(b, -1, -1).clone()
        self.ball_pos = torch.zeros(b, 2, dtype=self.dtype, device=self.device)
        self.ball_pos[:, 1] = torch.tensor(ball_y, dtype=self.dtype, device=self.device)
        self.ball_vel = torch.zeros_like(self.ball_pos)
        self.t = torch.zeros(b, dtype=torch.int64, device=self.device)
        self.terminated = torch.zeros(b, dtype=torch.bool, device=self.device)
        self.truncated = torch.zeros_like(self.terminated)
        self.done = torch.zeros_like(self.terminated)
        self.stopped = torch.zeros_like(self.terminated)

    def stop(self, games: Tensor) -> None:
        """End the episodes of ``games [B]`` (bool) now; they stay frozen until :meth:`reset`."""
        check_input(
            "games", games, (self.batch_size,), boolean=True, device=(self.device, "the game's")
        )
        self.stopped = self.stopped | games
        self.done = self.done | games

    def step(self, actions: Tensor | np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
        """Advance every game that is not done by one step.

        ``actions [B, 4, 2]`` are the agents' velocities (clipped to ``+-max_speed``). Returns
        ``(obs [B, 4, 6], rewards [B, 4], done [B] bool)``; rewards are 0 for games that were
        already done. Raises ``ValueError`` for actions of the wrong shape or not finite.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        (
            self.agent_pos,
            self.ball_pos,
            self.ball_vel,
            self.t,
            self.terminated,
            self.truncated,
            self.done,
            rewards,
            obs,
        ) = self._advance(
            a, self.agent_pos, self.ball_pos, self.ball_vel, self.t, self.done, self.stopped
        )
        return obs, rewards, self.done.clone()

    def _physics(
        self,
        a: Tensor,
        agent_pos: Tensor,
        ball_pos: Tensor,
        ball_vel: Tensor,
        t: Tensor,
        done: Tensor,
        stopped: Tensor,
    ) -> tuple[Tensor, ...]:
        """One step of every game from the given state, as a pure function (what ``compile``
        fuses): the new state, the rewards and the observations."""
        cfg = self.config
        pos = agent_pos + a * cfg.dt
        pb, vb = ball_pos, ball_vel
        # Sequential over agents: each agent sees the ball as the previous one left it.
        for i in range(self.n_agents):
            pb, vb = self._collide(pb, vb, pos[:, i], a[:, i], i)
            if cfg.advance_ball_per_agent:
                pb = pb + vb * cfg.dt
            pb, vb = self._bounce(pb, vb)
        if not cfg.advance_ball_per_agent:
            pb, vb = self._bounce(pb + vb * cfg.dt, vb)
        pos = torch.clamp(pos, self._pos_lo, self._pos_hi)
        pb = torch.clamp(pb, -self._field, self._field)
        vb = vb.clamp(-cfg.ball_speed_max, cfg.ball_speed_max)

        live = ~done
        agent_pos = torch.where(live[:, None, None], pos, agent_pos)
        ball_pos = torch.where(live[:, None], pb, ball_pos)
        ball_vel = torch.where(live[:, None], vb, ball_vel)
        t = t + live.to(torch.int64)
        terminated = ball_pos[:, 0].abs() > cfg.end_x
        truncated = (t >= cfg.max_steps) & ~terminated
        done = terminated | truncated | stopped
        rewards = self._reward_sign * (ball_pos[:, :1] / FIELD_X)
        rewards = torch.where(live[:, None], rewards, torch.zeros_like(rewards))
        obs = _observations(agent_pos, ball_pos, ball_vel)
        return agent_pos, ball_pos, ball_vel, t, terminated, truncated, done, rewards, obs

    def _check_actions(self, actions: Tensor | np.ndarray) -> Tensor:
        """Validate ``actions`` and return them clipped, as a tensor of the game's dtype."""
        a = torch.as_tensor(actions, device=self.device)
        expected = (self.batch_size, self.n_agents, self.act_dim)
        if tuple(a.shape) != expected:
            raise ValueError(
                f"actions must have shape (batch_size, n_agents, act_dim) = {expected}, "
                f"got {tuple(a.shape)}"
            )
        if not all_finite(a):
            raise ValueError(f"actions of shape {expected} must be finite (no NaN or inf)")
        # Clip before the cast so that huge finite values cannot overflow to inf.
        max_speed = self.config.max_speed
        return a.clamp(-max_speed, max_speed).to(self.dtype)

    def _collide(
        self, pb: Tensor, vb: Tensor, p: Tensor, va: Tensor, i: int
    ) -> tuple[Tensor, Tensor]:
        """Collide the ball (``pb``, ``vb``) with agent ``i`` at ``p`` moving at velocity ``va``."""
        hw, hh = AGENT_SIZES[i][0] / 2, AGENT_SIZES[i][1] / 2
        dx, dy = pb[:, 0] - p[:, 0], pb[:, 1] - p[:, 1]
        dist = torch.sqrt(dx * dx + dy * dy)
        # A ball exactly at the agent's centre is pushed along +x, as arctan2(0, 0) = 0 does.
        away = dist > 0
        safe_dist = torch.where(away, dist, torch.ones_like(dist))
        cos = torch.where(away, dx / safe_dist, torch.ones_like(dist))
        sin = torch.where(away, dy / safe_dist, torch.zeros_like(dist))
        through_side = dy.abs() * hw <= dx.abs() * hh
        # The unused branch may divide by zero (inf); torch.where discards it.
        to_edge = torch.where(through_side, hw / cos.abs(), hh / sin.abs())
        reach = self.config.ball_radius + to_edge
        hit = (dist <= reach)[:, None]
        push = (reach - dist)[:, None] * torch.stack([cos, sin], dim=-1)
        pb = torch.where(hit, pb + push, pb)
        vb = torch.where(hit, self._hit_agent_coef * va + self._hit_ball_coef * vb, vb)
        return pb, vb

    def _bounce(self, pb: Tensor, vb: Tensor) -> tuple[Tensor, Tensor]:
        """Mirror a ball that left the field back in and damp its velocity across that wall."""
        out = pb.abs() > self._field
        wall = torch.sign(pb) * self._field
        pb = torch.where(out, 2 * wall - pb, pb)
        vb = torch.where(out, vb * self._wall_damp, vb)
        return pb, vb

    def _obs(self) -> Tensor:
        """Observations ``[B, 4, 6]``: own position, then the ball's position and velocity."""
        return _observations(self.agent_pos, self.ball_pos, self.ball_vel)


def _observations(agent_pos: Tensor, ball_pos: Tensor, ball_vel: Tensor) -> Tensor:
    """Observations ``[B, 4, 6]``: own position, then the ball's position and velocity."""
    ball = torch.cat([ball_pos, ball_vel], dim=-1)
    return torch.cat([agent_pos, ball[:, None].expand(-1, agent_pos.shape[1], -1)], dim=-1)


class ball_v0(ParallelEnv[str, np.ndarray, np.ndarray]):
    """One ball game as a PettingZoo ``ParallelEnv`` (agents ``agent_0`` .. ``agent_3``).

    ``params`` override fields of ``config`` (e.g. ``ball_v0(max_steps=50)``) and are
    validated like any config. Terminations come from ``|ball_x| > end_x``, truncations from
    ``max_steps``; all four agents leave together when the episode ends.
    """

    metadata = {"name": "ball_v0", "render_modes": []}  # noqa: RUF012 (PettingZoo's convention)

    def __init__(
        self, config: BallConfig | None = None, render_mode: str | None = None, **params: Any
    ) -> None:
        """Build the game; ``render_mode`` must be ``None`` (the game does not render).
        ``max_cycles``, PettingZoo's (MPE's) name for the episode length, sets ``max_steps``."""
        if "max_cycles" in params:
            if "max_steps" in params:
                raise ValueError("pass max_steps or max_cycles (the same setting), not both")
            params["max_steps"] = params.pop("max_cycles")
        if render_mode is not None:
            raise ValueError(f"ball_v0 has no render modes, got render_mode={render_mode!r}")
        self.render_mode = render_mode
        base = to_dict(config if config is not None else BallConfig())
        self.config = from_dict(BallConfig, {**base, **params})
        self.game = BallGame(1, self.config)
        self.possible_agents = [f"agent_{i}" for i in range(BallGame.n_agents)]
        self.agents: list[str] = []
        vmax = self.config.ball_speed_max
        self.observation_spaces = {
            name: Box(
                low=np.array([x0, -FIELD_Y, -FIELD_X, -FIELD_Y, -vmax, -vmax], dtype=np.float32),
                high=np.array([x1, FIELD_Y, FIELD_X, FIELD_Y, vmax, vmax], dtype=np.float32),
                dtype=np.float32,
            )
            for name, (x0, x1) in zip(self.possible_agents, AGENT_X_RANGES, strict=True)
        }
        speed = self.config.max_speed
        self.action_spaces = {
            name: Box(-speed, speed, (BallGame.act_dim,), np.float32)
            for name in self.possible_agents
        }

    @property
    def max_cycles(self) -> int:
        """The episode length ``config.max_steps``, under PettingZoo's name for it (MPE's),
        which :class:`~bumarl.envs.wrappers.RewardShapingWrapper` reads."""
        return self.config.max_steps

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        # PettingZoo's parallel_api_test sets it; validated like any config value.
        self.config = from_dict(BallConfig, {**to_dict(self.config), "max_steps": value})
        self.game.config = self.config

    def observation_space(self, agent: str) -> Box:
        """The (cached) observation space of ``agent``."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Box:
        """The (cached) action space of ``agent``."""
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode; ``seed`` reseeds the game, ``options`` are accepted and unused."""
        obs = self.game.reset(seeds=None if seed is None else [check_seed("seed", seed)])
        self.agents = self.possible_agents[:]
        return self._obs_dict(obs), {name: {} for name in self.agents}

    def step(self, actions: dict[str, np.ndarray]) -> ParallelStep:
        """Step with one action of shape ``(2,)`` per live agent."""
        if not self.agents:
            raise RuntimeError("the episode has ended; call reset() before step()")
        if set(actions) != set(self.agents):
            raise ValueError(
                f"actions must hold one action for each of {self.agents}, got {sorted(actions)}"
            )
        rows = []
        for name in self.agents:
            # float64, so that BallGame clips huge values before they could overflow float32.
            act = np.asarray(actions[name], dtype=np.float64)
            if act.shape != (BallGame.act_dim,):
                raise ValueError(
                    f"actions[{name!r}] must have shape ({BallGame.act_dim},), got {act.shape}"
                )
            if not np.isfinite(act).all():
                raise ValueError(f"actions[{name!r}] is not finite: {act.tolist()}")
            rows.append(act)
        obs, rewards, _ = self.game.step(torch.from_numpy(np.stack(rows))[None])
        terminated = bool(self.game.terminated[0])
        truncated = bool(self.game.truncated[0])
        names = self.agents
        reward_row = rewards[0].tolist()
        out: ParallelStep = (
            self._obs_dict(obs),
            {name: reward_row[i] for i, name in enumerate(names)},
            dict.fromkeys(names, terminated),
            dict.fromkeys(names, truncated),
            {name: {} for name in names},
        )
        if terminated or truncated:
            self.agents = []
        return out

    def render(self) -> None:
        """The game does not render: warns, as PettingZoo's environments do without a render
        mode, and returns None."""
        gymnasium.logger.warn("ball_v0 does not render (it has no render modes)")

    def _obs_dict(self, obs: Tensor) -> dict[str, np.ndarray]:
        """Per-agent float32 copies of the observations of the single game."""
        rows = obs[0].cpu().numpy()
        return {name: rows[i].copy() for i, name in enumerate(self.possible_agents)}


def parallel_env(**kwargs: Any) -> ball_v0:
    """Build a :class:`ball_v0` (PettingZoo's ``parallel_env`` entry point)."""
    return ball_v0(**kwargs)
