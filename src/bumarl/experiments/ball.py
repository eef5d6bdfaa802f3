"""The 2 v 2 ball game of dissertation §2.5.1 (Fig. 2.6-2.8): ``bumarl run ball``.

Four agents, two teams with zero-sum rewards (``+ball_x/2`` left, ``-ball_x/2`` right), who see
only their own position and the ball and share only scalar rewards. Each agent shapes its
reward (:mod:`bumarl.shaping`) and learns with a Gaussian actor-critic on the utility. With
interests they should find their allies (+1) and opponents (-1) and the left team, with the
bigger paddles, should win; without (the ``no-interests`` ablation, zeta = 1) the utility of a
zero-sum game is about 0 and nobody learns (Fig. 2.6a, 2.7a).

All trials of a condition advance as one batch; the four agents, which share one config but
not their parameters, are folded into the batch too (``[B, 4, ...]``). Conditions use the same
per-trial seeds (paired: the same ball starts and exploration streams).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from bumarl.agents.actor_critic import ActorCritic, ActorCriticConfig
from bumarl.agents.reservoir import draw_weights
from bumarl.analysis import figures as figs
from bumarl.analysis.stats import Claim, paired_present, paired_ttest
from bumarl.analysis.tables import CsvAppender, RowCheck, Table, per_trial_mean, read_csv_lines
from bumarl.checks import all_finite
from bumarl.comm.exchange import CommConfig, RewardExchange
from bumarl.config import (
    FLOAT32_MAX,
    FLOAT32_TINY,
    MAX_THREADS,
    MAX_TRIALS,
    ConfigError,
    check_not_empty,
    param,
    validate,
)
from bumarl.envs.ball import BallConfig, BallGame
from bumarl.errors import StopRequested
from bumarl.experiments import checkpoint
from bumarl.rng import (
    COMM_STREAM,
    ENV_STREAM,
    EXPLORATION_STREAM,
    LEARNER_SEED_STREAM,
    SHAPER_SEED_STREAM,
    TrialRNG,
    derive_seed,
)
from bumarl.shaping.shaper import RewardShaper, ShaperConfig

CONDITIONS = ("interests", "no-interests")
EPISODE_COLUMNS = [
    "condition",
    "trial",
    "episode",
    "agent",
    "return",
    "steps",
    "utility_return",
    "policy_scale",
    "dropped_steps",
]
INTEREST_COLUMNS = ["condition", "trial", "episode", "observer", "target", "zeta"]
CSVS = ("episodes.csv", "interests.csv")
"""The run's CSVs: checkpointed as they grow, read back for the report."""
TEXT_COLUMNS: dict[str, tuple[str, ...] | None] = {"condition": None}
"""The label column of both CSVs; every other column holds numbers (what ``bumarl report``
checks of a CSV, naming the line and column of a bad cell). Its values are checked against the
run's config, with the rest of each row (:meth:`BallExperiment.read_tables`)."""
LEFT, RIGHT = (0, 1), (2, 3)
OBS_SCALE = (0.5, 1.0, 0.5, 1.0, 1 / 1.5, 1 / 1.5)
"""Factors that scale an observation ``[own_x, own_y, ball_x, ball_y, ball_vx, ball_vy]`` to
about ``[-1, 1]`` for the reservoirs; a shaper's input is ``[obs * OBS_SCALE, a / max_speed]``
(the executed, clipped action; without it where ``shaper.use_action`` is off)."""


@dataclass(frozen=True)
class BallExperimentConfig:
    """``bumarl run ball``: conditions x trials x episodes of the 2 v 2 ball game."""

    trials: int = param(
        50, "independent trials per condition (advanced as one batch)", low=1, high=MAX_TRIALS
    )
    episodes: int = param(500, "episodes per trial", low=1)
    seed: int = param(0, "seed of everything random in the run", low=0)
    conditions: tuple[str, ...] = param(CONDITIONS, "conditions to run", choices=CONDITIONS)
    last_fraction: float = param(
        0.1,
        "fraction of final episodes that the return claims (C1, C4) average: the last "
        "max(1, round(fraction x episodes reached)) episodes",
        low=0.0,
        high=1.0,
    )
    env: BallConfig = param(BallConfig(), "the ball game (SPEC §4)")
    shaper: ShaperConfig = param(ShaperConfig(), "reward shaping (SPEC §1)")
    learner: ActorCriticConfig = param(ActorCriticConfig(), "actor-critic (SPEC §3)")
    comm: CommConfig = param(CommConfig(), "reward communication")
    threads: int = param(
        2,
        "torch CPU threads (results are reproducible for a fixed value)",
        low=1,
        high=MAX_THREADS,
    )
    compile: bool = param(
        False,
        "fuse each step's elementwise work with torch.compile (needs a C++ compiler; about "
        "25 s of compilation, then ~1.5-1.6x faster steps; results equal eager to rounding)",
    )
    nonfinite: str = param(
        "stop",
        "NaN/inf from the environment: stop, naming trial, agent and step; or drop: end that "
        "trial's episode at the step, unlearned, and count it",
        choices=("stop", "drop"),
    )
    checkpoint_every: int = param(25, "episodes between checkpoints (and after the last)", low=1)

    def check_relations(self, prefix: str) -> None:
        """At least one condition, each once; the interests switch belongs to the condition;
        static interests (the ones logged)."""
        check_not_empty(self, prefix, "conditions")
        if len(set(self.conditions)) != len(self.conditions):
            raise ConfigError(
                f"{prefix}conditions must name each of {CONDITIONS} at most once, got "
                f"{self.conditions}"
            )
        if not self.shaper.interests.enabled:
            raise ConfigError(
                f"{prefix}shaper.interests.enabled is set by the condition; choose the "
                "conditions instead (--set conditions=no-interests)"
            )
        if self.shaper.interests.state_dependent:
            # interests.csv, Fig. 2.8 and C2 record the static matrix: the run would log
            # interests other than those its utility used.
            raise ConfigError(
                f"{prefix}shaper.interests.state_dependent is not supported by the ball "
                "experiment (§2.5.1 uses static interests, which it logs); allowed: false"
            )
        # The policy's scales are fractions of the env's speed limit, in float32.
        speed = self.env.max_speed
        lo, hi = self.learner.min_scale * speed, self.learner.max_scale * speed
        if not FLOAT32_TINY <= lo <= hi <= FLOAT32_MAX:
            raise ConfigError(
                f"{prefix}learner.min_scale and max_scale times {prefix}env.max_speed={speed} "
                f"give policy scales [{lo:.4g}, {hi:.4g}], beyond float32 (magnitudes "
                f"{FLOAT32_TINY:.4g} to {FLOAT32_MAX:.4g})"
            )


# The streams (bumarl.rng): SHAPER_SEED_STREAM and LEARNER_SEED_STREAM seed the weights;
# ENV_STREAM, EXPLORATION_STREAM and COMM_STREAM are per trial id alone, so that the
# conditions are paired.


def shaper_inputs(cfg: BallExperimentConfig) -> int:
    """The width of each shaper's input: the agent's observation, and its action if used."""
    return BallGame.obs_dim + (BallGame.act_dim if cfg.shaper.use_action else 0)


def initial_policy_scale(cfg: BallExperimentConfig) -> float:
    """The learners' initial policy scale: ``init_scale`` times their action scale, the game's
    ``max_speed`` (0.4 * 5 = 2 in the presets)."""
    return cfg.learner.init_scale * cfg.env.max_speed


def check_reservoir_draws(cfg: BallExperimentConfig) -> None:
    """Draw the run's reservoirs as :class:`BallTrials` will (cached, so the run reuses the
    draws) and raise ConfigError, naming the config, for a draw that is no reservoir."""
    draws = []
    if cfg.shaper.predictor.backbone == "reservoir":
        predictor = cfg.shaper.predictor.reservoir
        draws.append(
            ("shaper.predictor.reservoir", shaper_inputs(cfg), predictor, SHAPER_SEED_STREAM)
        )
    draws.append(
        ("learner.reservoir", BallGame.obs_dim, cfg.learner.reservoir, LEARNER_SEED_STREAM)
    )
    for key, n_inputs, reservoir, stream in draws:
        try:
            draw_weights(n_inputs, BallGame.n_agents, reservoir, derive_seed(cfg.seed, stream))
        except ValueError as e:
            raise ConfigError(f"{key}: {e}") from None


def check_env_output(
    obs: Tensor,
    reward: Tensor,
    policy: str,
    where: str,
    active: Tensor,
    row_names: Sequence[str],
) -> tuple[Tensor, Tensor, Tensor]:
    """Guard against NaN/inf from an environment: ``(obs, reward, bad [B])``.

    Only the ``active [B]`` trials are checked: a trial whose episode has ended (a dropped step
    among them: its game stays frozen, NaN and all) is not stepped again, as when it runs alone.
    ``policy="stop"`` raises a ValueError naming the row (``row_names[b]``, e.g. its condition
    and trial), agent and ``where`` (episode and step); ``"drop"`` zeroes the
    non-finite entries and returns the trials whose episode the caller must end at this step
    (neither that step nor a later one of the episode is learned).
    """
    live = active[:, None]
    finite_obs, finite_rew = torch.isfinite(obs), torch.isfinite(reward)
    bad_obs = ~finite_obs.all(-1) & live  # [B, G]
    bad_rew = ~finite_rew & live  # [B, G]
    bad = (bad_obs | bad_rew).any(-1)
    if policy == "stop" and bool(bad.any()):
        row, agent = (bad_obs | bad_rew).nonzero()[0].tolist()
        what = "observation" if bool(bad_obs[row, agent]) else "reward"
        raise ValueError(
            f"the environment returned a non-finite {what} for {row_names[row]}, agent {agent} at "
            f"{where} (set nonfinite=drop to skip such steps)"
        )
    if bool(finite_obs.all()) and bool(finite_rew.all()):
        return obs, reward, bad
    # Every row is cleaned, the ended ones too: their frozen output still feeds the batched
    # features and predictors (masked out of all learning), which must stay finite.
    clean = torch.zeros((), dtype=obs.dtype)
    return torch.where(finite_obs, obs, clean), torch.where(finite_rew, reward, clean), bad


def _episode_block(
    trials: BallTrials, episode: int, stats: dict[str, np.ndarray]
) -> list[list[Any]]:
    return [
        [
            trials.row_condition[row],
            trials.row_trial[row],
            episode,
            agent,
            stats["return"][row, agent],
            int(stats["steps"][row]),
            stats["utility_return"][row, agent],
            stats["policy_scale"][row, agent],
            int(stats["dropped_steps"][row]),
        ]
        for row in range(trials.batch_size)
        for agent in range(BallGame.n_agents)
    ]


def _interest_block(trials: BallTrials, episode: int, zeta: np.ndarray) -> list[list[Any]]:
    _, g, n = zeta.shape
    return [
        [trials.row_condition[row], trials.row_trial[row], episode, obs, tgt, zeta[row, obs, tgt]]
        for row in range(trials.batch_size)
        for obs in range(g)
        for tgt in range(n)
    ]


class BallTrials:
    """``cfg.trials`` trials of each condition as one batch: environment, shapers, learners.

    Row ``c * trials + k`` of the batch is trial ``first_trial + k`` of condition
    ``conditions[c]``. Conditions differ only in the per-row interest switch; a trial's random
    streams depend on its trial number alone (not on its condition or batch), so the conditions
    are paired (same ball starts and exploration noise) and trials may be split across batches
    or processes. :meth:`episode` plays one episode of every row in lock-step (Alg. 1) and
    returns the per-row statistics that ``episodes.csv`` and ``interests.csv`` record.
    """

    def __init__(
        self,
        cfg: BallExperimentConfig,
        conditions: Sequence[str] = CONDITIONS,
        first_trial: int = 0,
    ) -> None:
        validate(cfg)  # also a config built directly, as the components do
        bad = [c for c in conditions if c not in CONDITIONS]
        if bad or not conditions or len(set(conditions)) != len(conditions):
            raise ValueError(
                f"conditions must be some of {CONDITIONS}, each once, got {list(conditions)}"
            )
        self.cfg, self.conditions = cfg, tuple(conditions)
        t, n = cfg.trials, BallGame.n_agents
        b = t * len(self.conditions)
        self.batch_size = b
        self.row_condition = [c for c in self.conditions for _ in range(t)]
        self.row_trial = [first_trial + k for _ in self.conditions for k in range(t)]
        self.row_names = [
            f"condition {c!r}, trial {k}"
            for c, k in zip(self.row_condition, self.row_trial, strict=True)
        ]
        enabled = torch.tensor([c == "interests" for c in self.row_condition])

        def streams(stream: int) -> TrialRNG:
            return TrialRNG(cfg.seed, b, stream=stream, trial_ids=self.row_trial)

        agents = list(range(n))
        self.env = BallGame(b, cfg.env, compile=cfg.compile)
        self.env_rng = streams(ENV_STREAM)
        self.obs_scale = torch.tensor(OBS_SCALE)
        obs_dim, act_dim = BallGame.obs_dim, BallGame.act_dim
        self.use_action = cfg.shaper.use_action
        self.shaper = RewardShaper(
            shaper_inputs(cfg),
            agents,
            n,
            b,
            cfg.shaper,
            derive_seed(cfg.seed, SHAPER_SEED_STREAM),
            interests_enabled=enabled,
            compile=cfg.compile,
        )
        self.learner = ActorCritic(
            obs_dim,
            act_dim,
            n,
            b,
            cfg.learner,
            derive_seed(cfg.seed, LEARNER_SEED_STREAM),
            rng=streams(EXPLORATION_STREAM),
            obs_scale=self.obs_scale,
            action_scale=cfg.env.max_speed,
            max_steps=cfg.env.max_steps,
            compile=cfg.compile,
        )
        self.exchange = RewardExchange(
            b, agents, n, cfg.env.max_steps, cfg.comm, streams(COMM_STREAM)
        )
        self.episodes_done = 0

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly, at an episode boundary."""
        return {
            "shaper": self.shaper.state_dict(),
            "learner": self.learner.state_dict(),
            "env_rng": self.env_rng.get_state(),
            "comm_rng": self.exchange.rng.get_state(),
            "episodes_done": self.episodes_done,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.shaper.load_state_dict(state["shaper"])
        self.learner.load_state_dict(state["learner"])
        self.env_rng.set_state(state["env_rng"])
        self.exchange.rng.set_state(state["comm_rng"])
        self.episodes_done = state["episodes_done"]

    def episode(self) -> dict[str, np.ndarray]:
        """One episode of every trial; returns ``return``, ``utility_return``,
        ``policy_scale`` ``[B, 4]``, ``steps`` ``[B]`` and ``zeta`` ``[B, 4, 4]``."""
        env, shaper, learner, exchange = self.env, self.shaper, self.learner, self.exchange
        b, n = self.batch_size, BallGame.n_agents
        act_scale = self.cfg.env.max_speed
        obs = env.reset(generators=self.env_rng.generators)
        shaper.reset()
        exchange.reset()
        learner.reset(obs)
        ret = torch.zeros(b, n)
        u_ret = torch.zeros(b, n)
        scale_sum = torch.zeros(b, n)
        steps = torch.zeros(b)
        dropped = torch.zeros(b)
        for t in range(self.cfg.env.max_steps):
            active = ~env.done
            if not bool(active.any()):
                break
            actions = learner.act()
            x = obs * self.obs_scale
            if self.use_action:
                x = torch.cat([x, actions / act_scale], -1)
            scale = learner.policy_scale()  # the policy that chose this step's actions
            try:
                next_obs, reward, _ = env.step(actions)  # checks the actions first
            except ValueError as e:
                if all_finite(actions):
                    raise
                raise ValueError(
                    "the actor-critic has diverged (its actions are not finite); lower "
                    "learner.lr_critic or learner.lr_actor (or learner.max_scale)"
                ) from e
            next_obs, reward, bad = check_env_output(
                next_obs,
                reward,
                self.cfg.nonfinite,
                f"episode {self.episodes_done}, step {t}",
                active,
                self.row_names,
            )
            dropped += bad
            if bool(bad.any()):
                # End those trials' episodes here: nothing of the broken step is learned, and
                # the exchange's next delivery (this step's rewards) is masked by ``active``.
                env.stop(bad)
                active = active & ~bad
            # Counted over the same steps as ``steps``: a dropped step counts in neither.
            scale_sum += scale * active[:, None]
            r_prev, mask = exchange.receive()  # r~_{t-1} (Alg. 1 lines 9-13)
            exchange.publish(reward)  # r_t (line 8)
            # Lines 14-17 and 19 in one call (compiled: one fused pass); the learner's update
            # (line 18) reads only the utility, so it may come after the shaper's.
            out = shaper.shape(x, r_prev, mask, active=active)
            learner.update(out.utility, next_obs, env.terminated, active)  # line 18
            ret += reward * active[:, None]
            u_ret += out.utility * active[:, None]
            steps += active
            obs = next_obs
        diag = torch.arange(n)
        self.episodes_done += 1
        return {
            "return": ret.numpy(),
            "utility_return": u_ret.numpy(),
            # An empty cell, not 0, where no step was counted (no scale was seen).
            "policy_scale": (scale_sum / steps.where(steps > 0, torch.nan)[:, None]).numpy(),
            "steps": steps.numpy(),
            "dropped_steps": dropped.numpy(),
            "zeta": shaper.interests.matrix()[:, diag, diag].numpy(),  # each observer's row
        }


def run_trials(
    cfg: BallExperimentConfig,
    out: Path,
    bar: tqdm | None = None,
    *,
    start: tuple[int, dict[str, Any]] | None = None,
    on_checkpoint: Callable[[int, BallTrials], None] | None = None,
    stop: list[bool] | None = None,
) -> None:
    """Run every condition's trials as one batch, appending to the CSVs.

    Args:
        start: ``(episode, state)`` to continue from a checkpoint.
        on_checkpoint: called with ``(next_episode, trials)`` every ``cfg.checkpoint_every``
            episodes and after the last one, once the CSV rows are flushed.
        stop: a flag set on Ctrl-C; the run checkpoints and raises StopRequested at the next
            episode boundary.
    """
    trials = BallTrials(cfg, cfg.conditions)
    first = 0
    if start is not None:
        first, state = start
        trials.load_state_dict(state)
    with (
        CsvAppender(out / "episodes.csv", EPISODE_COLUMNS) as ep_csv,
        CsvAppender(out / "interests.csv", INTEREST_COLUMNS) as int_csv,
    ):
        for episode in range(first, cfg.episodes):
            stats = trials.episode()
            ep_csv.extend(_episode_block(trials, episode, stats))
            int_csv.extend(_interest_block(trials, episode, stats["zeta"]))
            if bar is not None:
                bar.update(1)
                ret = stats["return"][: cfg.trials]  # the first condition's rows
                bar.set_postfix(
                    {cfg.conditions[0]: f"left {ret[:, list(LEFT)].mean():+.2f}"}, refresh=False
                )
            done = episode + 1
            stopping = stop is not None and stop[0]
            if on_checkpoint is not None and (
                done % cfg.checkpoint_every == 0 or done == cfg.episodes or stopping
            ):
                on_checkpoint(done, trials)
            if stopping and done < cfg.episodes:
                raise StopRequested(f"stopped after episode {done}")


# -- claims --------------------------------------------------------------------------------------
def _per_trial(
    table: Table, cond: str, agents: tuple[int, ...], col: str, eps: np.ndarray, n_trials: int
) -> Any:
    """Mean of ``col`` over ``agents`` and the episodes ``eps``, per trial id: entry k is trial
    k's (NaN if the table lacks it), so that the paired tests pair trials by id, as the
    conditions' seeds are, and drop a trial that one side lacks."""
    sel = (
        (table["condition"] == cond)
        & np.isin(table["agent"], agents)
        & np.isin(table["episode"], eps)
    )
    return per_trial_mean(table, col, sel, n_trials)


def _paired_means(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """The means of ``a`` and ``b`` over the trials both have: the sample the paired test
    uses (NaN where there is none)."""
    x, y = paired_present(a, b)
    if x.size == 0:
        return np.nan, np.nan
    return float(x.mean()), float(y.mean())


_CLAIMS = {
    "C1": ("with interests, the left team beats the right", 0.05),
    "C2": ("with interests, zeta classifies teammates and opponents", 0.9),
    "C3": ("the left team's final policy scale is lower with interests", 0.05),
    "C4": ("the left team's advantage is larger with interests", 0.05),
}
"""Each claim's statement in brief (for a run that cannot evaluate it) and its threshold."""


def _not_evaluated(reason: str, *ids: str) -> list[Claim]:
    return [Claim.not_evaluated(i, _CLAIMS[i][0], reason, _CLAIMS[i][1]) for i in ids]


def _episodes_reached(table: Table, keys: tuple[str, ...]) -> int:
    """How many episodes (``0..n-1``) every combination of ``keys`` in ``table`` holds.

    Rows are written episode by episode, in blocks: a run stopped mid-block has written the
    last episode for some trials (or agents, pairs) and not for others, and ``interests.csv``
    follows ``episodes.csv``. A finished run holds every episode for every combination.
    """
    if len(table["episode"]) == 0:
        return 0
    codes = np.zeros(len(table["episode"]), dtype=np.int64)
    for key in keys:
        values, index = np.unique(table[key], return_inverse=True)
        codes = codes * len(values) + index
    _, group = np.unique(codes, return_inverse=True)
    last = np.full(group.max() + 1, -1.0)
    np.maximum.at(last, group, table["episode"])
    return int(last.min()) + 1


def ball_claims(cfg: BallExperimentConfig, episodes: Table, interests: Table) -> list[Claim]:
    """Claims C1-C4 of the ball experiment, from the CSVs alone.

    The episodes are those that both CSVs hold for every trial (all of them once the run has
    finished; a partial run's report leaves out an episode that it had only partly written).
    """
    n_ep = min(
        _episodes_reached(episodes, ("condition", "trial", "agent")),
        _episodes_reached(interests, ("condition", "trial", "observer", "target")),
    )
    if n_ep == 0:
        return _not_evaluated("the run has not written a whole episode yet", *_CLAIMS)
    n_trials = int(np.nanmax(episodes["trial"])) + 1
    last = np.arange(n_ep - max(1, round(cfg.last_fraction * n_ep)), n_ep)
    final = np.array([n_ep - 1])
    conds = set(episodes["condition"].tolist())
    claims = []
    nan = float("nan")

    if "interests" in conds:
        left = _per_trial(episodes, "interests", LEFT, "return", last, n_trials)
        right = _per_trial(episodes, "interests", RIGHT, "return", last, n_trials)
        # Paired, not Welch's two-sample test: both teams' returns come from the same trials
        # and are exact negatives (zero-sum rewards), so the samples are perfectly correlated;
        # Welch's test would take them as independent and inflate t by sqrt(2) at twice the
        # degrees of freedom.
        _, p = paired_ttest(left, right, alternative="greater")
        m_left, m_right = _paired_means(left, right)
        claims.append(
            Claim(
                "C1",
                f"with interests, the left team's mean return over the last {len(last)} "
                f"episodes ({m_left:+.3f}) exceeds the right team's ({m_right:+.3f})",
                "one-sided paired t-test p over trials",
                p,
                _CLAIMS["C1"][1],
                p < _CLAIMS["C1"][1],
            )
        )
        sel = (interests["condition"] == "interests") & (interests["episode"] == n_ep - 1)
        obs, tgt = interests["observer"][sel].astype(int), interests["target"][sel].astype(int)
        zeta = interests["zeta"][sel]
        off = obs != tgt
        team = np.isin(obs, LEFT) == np.isin(tgt, LEFT)
        ok = np.where(team, zeta > 0.5, zeta < -0.5)[off]
        frac = float(ok.mean()) if ok.size else nan
        claims.append(
            Claim(
                "C2",
                "with interests, at the final episode zeta > 0.5 for a teammate and < -0.5 for "
                "an opponent in at least 90 % of (trial, observer, target) pairs",
                "fraction of pairs classified correctly",
                frac,
                _CLAIMS["C2"][1],
                frac >= _CLAIMS["C2"][1],
            )
        )
    else:
        claims += _not_evaluated("the run has no 'interests' condition", "C1", "C2")
    if not {"interests", "no-interests"} <= conds:
        reason = "C3 and C4 compare the 'interests' and 'no-interests' conditions"
        claims += _not_evaluated(reason, "C3", "C4")
    else:
        s_int = _per_trial(episodes, "interests", LEFT, "policy_scale", final, n_trials)
        s_no = _per_trial(episodes, "no-interests", LEFT, "policy_scale", final, n_trials)
        # Paired: trial k of both conditions shares its seeds (ball starts, noise, reservoirs).
        _, p3 = paired_ttest(s_int, s_no, alternative="less")
        m_int, m_no = _paired_means(s_int, s_no)
        claims.append(
            Claim(
                "C3",
                "the left team's final policy scale is lower with interests "
                f"({m_int:.3f}) than without ({m_no:.3f})",
                "one-sided paired t-test p over trials",
                p3,
                _CLAIMS["C3"][1],
                p3 < _CLAIMS["C3"][1],
            )
        )
        adv = {
            c: _per_trial(episodes, c, LEFT, "return", last, n_trials)
            - _per_trial(episodes, c, RIGHT, "return", last, n_trials)
            for c in ("interests", "no-interests")
        }
        _, p4 = paired_ttest(adv["interests"], adv["no-interests"], alternative="greater")
        a_int, a_no = _paired_means(adv["interests"], adv["no-interests"])
        claims.append(
            Claim(
                "C4",
                f"the left team's advantage over the last {len(last)} episodes is larger with "
                f"interests ({a_int:+.3f}) than without ({a_no:+.3f})",
                "one-sided paired t-test p over trials",
                p4,
                _CLAIMS["C4"][1],
                p4 < _CLAIMS["C4"][1],
            )
        )
    return claims


# -- the report's checks of the CSVs -------------------------------------------------------------
_AGENT_IDS = f"the ball game's {BallGame.n_agents} agents"


def _common_ids(cfg: BallExperimentConfig, check: RowCheck) -> None:
    """What both CSVs share: the run's conditions, trial and episode ids."""
    check.labels("condition", cfg.conditions, "conditions in config.yaml")
    check.ids("trial", cfg.trials, "trials")
    check.ids("episode", cfg.episodes, "episodes")


def _check_episodes(cfg: BallExperimentConfig, check: RowCheck) -> None:
    """``episodes.csv``: ids within the config's ranges, step counts within an episode, a
    policy scale >= 0 (empty where no step was counted), one row per (condition, trial,
    episode, agent). Returns are not bounded."""
    _common_ids(cfg, check)
    check.integers("agent", 0, BallGame.n_agents - 1, _AGENT_IDS)
    steps = f"env.max_steps: {cfg.env.max_steps} in config.yaml"
    check.integers("steps", 0, cfg.env.max_steps, steps)
    check.numbers(
        "policy_scale",
        0.0,
        math.inf,
        "a policy's scale",
        empty=check.table["steps"] == 0,
        empty_why="where steps is 0",
    )
    if "dropped_steps" in check.table:
        check.integers("dropped_steps", 0, cfg.env.max_steps, steps)
    check.unique(("condition", "trial", "episode", "agent"))


def _check_interests(cfg: BallExperimentConfig, check: RowCheck) -> None:
    """``interests.csv``: ids within the config's ranges, each zeta a correlation, one row per
    (condition, trial, episode, observer, target)."""
    _common_ids(cfg, check)
    check.integers("observer", 0, BallGame.n_agents - 1, _AGENT_IDS)
    check.integers("target", 0, BallGame.n_agents - 1, _AGENT_IDS)
    check.numbers("zeta", -1.0, 1.0, "a correlation")
    check.unique(("condition", "trial", "episode", "observer", "target"))


class BallExperiment:
    """The experiment object the runner drives (see :mod:`bumarl.experiments.base`)."""

    name = "ball"
    description = "2 v 2 ball game, interests vs no-interests (dissertation §2.5.1, Fig. 2.6-2.8)"
    config_class = BallExperimentConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # Table 2.2 and §2.5.1.2: 50 trials x 500 episodes x <= 100 steps. Both presets fuse
        # each step with torch.compile (falls back to eager, with a warning, without a C++
        # compiler).
        "paper": {"compile": True},
        # A few minutes on 2 cores: fewer trials and episodes, a smaller reservoir with a
        # larger learning rate.
        "quick": {
            "compile": True,
            "trials": 32,
            "episodes": 400,
            "shaper": {"predictor": {"reservoir": {"n_res": 200}, "lr": 0.002}},
            "learner": {
                "reservoir": {"n_res": 200},
                "lr_actor": 0.002,
                "lr_critic": 0.002,
            },
        },
    }

    def check(self, cfg: BallExperimentConfig) -> None:
        """What the config's ranges cannot tell, before anything is written: each reservoir's
        random draw (:func:`check_reservoir_draws`), under the run's thread count (the
        eigen-decomposition's last bits depend on it)."""
        torch.set_num_threads(cfg.threads)
        check_reservoir_draws(cfg)

    def check_resume(self, state: dict[str, Any]) -> None:
        """Refuse (CheckpointError) a checkpoint state that this experiment did not write."""
        if not (isinstance(state.get("episode"), int) and isinstance(state.get("trials"), dict)):
            raise checkpoint.CheckpointError(
                "the checkpoint is not a checkpoint of the ball experiment (it lacks the "
                "episode reached or the trials' state); the run cannot be resumed"
            )

    def run(self, cfg: BallExperimentConfig, out: Path, progress: bool, resume: bool) -> None:
        """All conditions as one batch; checkpoints in ``out``; ``resume`` continues from one."""
        torch.set_num_threads(cfg.threads)
        saved = checkpoint.start(out, CSVS, resume)
        start = (saved["episode"], saved["trials"]) if saved is not None else None

        def save(next_episode: int, trials: BallTrials) -> None:
            checkpoint.save(out, {"episode": next_episode, "trials": trials.state_dict()}, CSVS)

        with (
            checkpoint.stop_on_interrupt() as stop,
            tqdm(
                total=cfg.episodes,
                initial=0 if start is None else start[0],
                desc=f"ball {cfg.trials} trials x {len(cfg.conditions)} conditions",
                unit="ep",
                disable=not progress,
            ) as bar,
        ):
            run_trials(cfg, out, bar, start=start, on_checkpoint=save, stop=stop)

    def read_tables(
        self, out: Path, cfg: BallExperimentConfig, unfinished: bool = False
    ) -> tuple[Table, Table]:
        """``episodes.csv`` and ``interests.csv`` of the run in ``out``, every row checked
        against the run's ``config.yaml`` (:func:`_check_episodes`, :func:`_check_interests`):
        a row this run cannot have written raises ValueError naming its file, line, column and
        what is allowed. A partial run's rows (fewer episodes) pass; ``unfinished``: see
        :meth:`bumarl.experiments.base.Experiment.read_tables`."""
        tables = []
        n = BallGame.n_agents
        for name, columns, required, check, per_episode, what in (
            # runs of earlier versions lack dropped_steps
            ("episodes.csv", EPISODE_COLUMNS, EPISODE_COLUMNS[:-1], _check_episodes, n, "agents"),
            (
                "interests.csv",
                INTEREST_COLUMNS,
                INTEREST_COLUMNS,
                _check_interests,
                n * n,
                "(observer, target) pairs",
            ),
        ):
            table, lines = read_csv_lines(out / name, TEXT_COLUMNS, required, columns, unfinished)
            rows = RowCheck(out / name, table, lines)
            check(cfg, rows)
            if not unfinished:
                rows.complete(
                    len(cfg.conditions) * cfg.trials * cfg.episodes * per_episode,
                    f"conditions x trials x episodes x {per_episode} {what}",
                )
            tables.append(table)
        episodes, interests = tables
        return episodes, interests

    def claims(self, cfg: BallExperimentConfig, tables: tuple[Table, ...]) -> list[Claim]:
        episodes, interests = tables
        return ball_claims(cfg, episodes, interests)

    def figures(
        self, cfg: BallExperimentConfig, tables: tuple[Table, ...], out: Path
    ) -> list[Path]:
        fig_dir = out / "figures"
        episodes, interests = tables
        return [
            figs.learning_curves(episodes, fig_dir / "learning_curves.png"),
            figs.policy_scales(episodes, fig_dir / "policy_scales.png", initial_policy_scale(cfg)),
            figs.interest_matrices(interests, fig_dir / "interests.png"),
        ]


__all__ = ["BallExperiment", "BallExperimentConfig", "BallTrials", "ball_claims", "run_trials"]
