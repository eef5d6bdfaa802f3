"""The ball experiment against an independent reference loop, one trial of one condition at a time.

The reference below composes bumarl's own components at batch size 1 -- ``BallGame(1)``, one
``RewardShaper`` and one ``ActorCritic`` for the four agents (B = 1, G = 4), one
``RewardExchange`` (B = 1) -- into a plain loop written from Alg. 1 (dissertation ch. 2;
SPEC §1) and the conventions documented in :mod:`bumarl.experiments.ball`, not from
``BallTrials.episode``::

    a_t ~ pi(s_t)                   (line 5)  the policy scale is logged for the policy that acts
    s_{t+1}, r_t = env.step(a_t)    (6-7)
    r~_{t-1}, mask = receive()      (9-13)    zeros, masked, at t = 0
    publish(r_t)                    (8)       (receive must precede publish in this API)
    x_t = [s_t * OBS_SCALE, a_t / max_speed]  (without the action where use_action is off)
    u_t = shaper(x_t); learn r~_{t-1} at x_{t-1}    (14-17, 19)
    learner.update(u_t, s_{t+1}, terminated)       (18)  bootstraps at truncation

Seeding: the shapers' and the learners' reservoirs from ``derive_seed(seed, SHAPER_SEED_STREAM)``
and ``derive_seed(seed, LEARNER_SEED_STREAM)``, shared by all trials; per trial the
``TrialRNG`` streams ``ENV_STREAM`` (ball start), ``EXPLORATION_STREAM`` (exploration noise) and
``COMM_STREAM`` (communication noise and drops), keyed by the trial id alone (paired
conditions).

``run_trials`` (or ``BallTrials`` with a ``first_trial`` offset) is run on the same tiny config
and its ``episodes.csv`` (return, utility return, mean policy scale, steps, dropped steps per
agent and episode) and ``interests.csv`` (each observer's zeta per episode) are compared with
the reference's; each zeta is also checked against a Pearson correlation computed here from the
interests' windowed covariance (SPEC §1 iii). Both come from bumarl's own interests: the
reference's zeta is ``interests.matrix()`` and that Pearson correlation is computed from
``interests.cov``, so this module checks only the covariance-to-correlation step here (and
which zeta the run logs for which episode); the windowed covariance recursion itself is checked
against an independent reference in ``tests/shaping/test_shaper_reference.py``.

A single trial of one condition (eager, B = 1) runs the same float32 operations at the same
batch size, so it must equal the reference exactly (the CSVs hold the shortest repr of each
float32, which round-trips). A batch of several trials and conditions agrees with its trials
run alone to rounding only -- its reservoirs' float32 products round differently from a batch
of one's, and learning carries that on -- so it is compared to a tolerance.

Each of these mistakes, made deliberately in the reference loop, fails the exact comparisons:
training the learner on the environment's reward instead of the utility; not bootstrapping at
truncation (``done`` for ``terminated``); publishing this step's rewards before receiving last
step's; logging the policy scale after the update rather than for the policy that acted.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from tests.conftest import read_csv_rows

from bumarl.agents.actor_critic import ActorCritic
from bumarl.analysis.tables import CsvAppender
from bumarl.comm.exchange import COMM_STREAM, RewardExchange
from bumarl.config import from_dict
from bumarl.envs.ball import BallGame
from bumarl.experiments.ball import (
    CONDITIONS,
    ENV_STREAM,
    EPISODE_COLUMNS,
    EXPLORATION_STREAM,
    INTEREST_COLUMNS,
    LEARNER_SEED_STREAM,
    OBS_SCALE,
    SHAPER_SEED_STREAM,
    BallExperimentConfig,
    BallTrials,
    _episode_block,
    _interest_block,
    run_trials,
)
from bumarl.rng import TrialRNG, derive_seed
from bumarl.shaping.shaper import RewardShaper

pytestmark = pytest.mark.usefixtures("one_thread")

N = BallGame.n_agents
CFG: dict[str, Any] = {
    "episodes": 3,
    "seed": 7,
    "threads": 1,
    "compile": False,
    "shaper": {"predictor": {"reservoir": {"n_res": 30}, "lr": 0.002}},
    "learner": {"reservoir": {"n_res": 40}, "lr_actor": 0.002, "lr_critic": 0.002},
    "comm": {"noise": 0.1, "drop_prob": 0.2},
}
SINGLE_CFGS = {
    "noisy-comm": CFG,
    "state-only": {**CFG, "comm": {}, "shaper": {**CFG["shaper"], "use_action": False}},
}


def make_cfg(data: dict[str, Any]) -> BallExperimentConfig:
    return from_dict(BallExperimentConfig, data)


def reference_trial(cfg: BallExperimentConfig, condition: str, trial: int) -> list[dict]:
    """The episodes of trial ``trial`` of ``condition``, played at batch size 1 (once per
    module: they do not depend on the run's trials and conditions, so tests share them)."""
    return _play_reference(replace(cfg, trials=1, conditions=CONDITIONS), condition, trial)


@functools.cache
def _play_reference(cfg: BallExperimentConfig, condition: str, trial: int) -> list[dict]:
    seed = cfg.seed
    env = BallGame(1, cfg.env)
    env_gen = TrialRNG(seed, 1, stream=ENV_STREAM, trial_ids=[trial]).generators
    shaper = RewardShaper(
        BallGame.obs_dim + (BallGame.act_dim if cfg.shaper.use_action else 0),
        list(range(N)),
        N,
        1,
        cfg.shaper,
        derive_seed(seed, SHAPER_SEED_STREAM),
        interests_enabled=torch.tensor([condition == "interests"]),
    )
    learner = ActorCritic(
        BallGame.obs_dim,
        BallGame.act_dim,
        N,
        1,
        cfg.learner,
        derive_seed(seed, LEARNER_SEED_STREAM),
        rng=TrialRNG(seed, 1, stream=EXPLORATION_STREAM, trial_ids=[trial]),
        obs_scale=torch.tensor(OBS_SCALE),
        action_scale=cfg.env.max_speed,
        max_steps=cfg.env.max_steps,
    )
    exchange = RewardExchange(
        1,
        list(range(N)),
        N,
        cfg.env.max_steps,
        cfg.comm,
        TrialRNG(seed, 1, stream=COMM_STREAM, trial_ids=[trial]),
    )
    scale_in = torch.tensor(OBS_SCALE)
    active = torch.ones(1, dtype=torch.bool)
    episodes = []
    for _ in range(cfg.episodes):
        obs = env.reset(generators=env_gen)
        shaper.reset()
        exchange.reset()
        learner.reset(obs)
        ret = np.zeros(N, np.float32)
        u_ret = np.zeros(N, np.float32)
        scale_sum = np.zeros(N, np.float32)
        steps = 0
        done = False
        while not done and steps < cfg.env.max_steps:
            a = learner.act()  # [1, 4, 2], clipped to +-max_speed
            scale_sum += learner.policy_scale()[0].numpy()  # the policy that picks a_t
            nxt, r, d = env.step(a)
            assert torch.isfinite(nxt).all() and torch.isfinite(r).all()
            r_prev, mask = exchange.receive()  # r~_{t-1}
            exchange.publish(r)  # r_t
            x = obs * scale_in
            if cfg.shaper.use_action:
                x = torch.cat([x, a / cfg.env.max_speed], -1)
            out = shaper.shape(x, r_prev, mask)
            learner.update(out.utility, nxt, env.terminated.clone(), active)
            ret += r[0].numpy()
            u_ret += out.utility[0].numpy()
            steps += 1
            obs = nxt
            done = bool(d[0])
        # Observer i's interests as a Pearson correlation of its windowed covariance.
        cov = shaper.interests.cov[0].double()  # [G, N, N]
        pearson = np.eye(N)
        for i in range(N):
            for j in range(N):
                cii, cjj = float(cov[i, i, i]), float(cov[i, j, j])
                if i != j and cii > 1e-12 and cjj > 1e-12:
                    rho = float(cov[i, i, j]) / math.sqrt(cii * cjj)
                    pearson[i, j] = max(-1.0, min(1.0, rho))
        diag = torch.arange(N)
        episodes.append(
            {
                "return": ret,
                "utility_return": u_ret,
                "steps": steps,
                "policy_scale": scale_sum / np.float32(steps),  # mean over the episode's steps
                "zeta_pearson": pearson,
                "zeta": shaper.interests.matrix()[0, diag, diag].numpy(),
            }
        )
    return episodes


def compare(
    cfg: BallExperimentConfig,
    out: Path,
    rtol: float = 0.0,
    atol: float = 0.0,
    trial_ids: list[int] | None = None,
) -> list[str]:
    """The differences between the run in ``out`` and the reference: exact on the float32
    values unless ``rtol`` or ``atol`` is given."""

    def differ(got: float, want: float) -> bool:
        if rtol == 0 and atol == 0:
            return np.float32(got) != np.float32(want)
        return abs(got - want) > atol + rtol * abs(want)

    eps = {
        (r["condition"], int(r["trial"]), int(r["episode"]), int(r["agent"])): r
        for r in read_csv_rows(out / "episodes.csv")
    }
    zetas = {
        (
            r["condition"],
            int(r["trial"]),
            int(r["episode"]),
            int(r["observer"]),
            int(r["target"]),
        ): float(r["zeta"])
        for r in read_csv_rows(out / "interests.csv")
    }
    trial_ids = list(range(cfg.trials)) if trial_ids is None else trial_ids
    n_rows = len(cfg.conditions) * cfg.trials * cfg.episodes
    problems: list[str] = []
    if len(eps) != n_rows * N or len(zetas) != n_rows * N * N:
        problems.append(f"row counts {len(eps)}, {len(zetas)}; want {n_rows * N}, {n_rows * N * N}")
    for cond in cfg.conditions:
        for k in trial_ids:
            for e, ref in enumerate(reference_trial(cfg, cond, k)):
                where = f"{cond} trial {k} episode {e}"
                for i in range(N):
                    row = eps[(cond, k, e, i)]
                    for col in ("return", "utility_return", "policy_scale"):
                        got, want = float(row[col]), float(ref[col][i])
                        if differ(got, want):
                            problems.append(f"{where} agent {i} {col}: run {got!r} ref {want!r}")
                    for col, want in (("steps", ref["steps"]), ("dropped_steps", 0)):
                        if int(row[col]) != want:
                            problems.append(f"{where} agent {i} {col}: run {row[col]} ref {want}")
                    for j in range(N):
                        got, want = zetas[(cond, k, e, i, j)], float(ref["zeta"][i, j])
                        pearson = float(ref["zeta_pearson"][i, j])
                        if differ(got, want) or abs(got - pearson) > max(1e-5, atol):
                            problems.append(
                                f"{where} zeta[{i},{j}]: run {got} ref {want} pearson {pearson}"
                            )
    return problems


@pytest.mark.parametrize(
    ("name", "condition"),
    [("noisy-comm", "interests"), ("noisy-comm", "no-interests"), ("state-only", "interests")],
)
def test_single_trial_equals_reference_exactly(tmp_path, name, condition):
    """One trial of one condition (B = 1): the same components and operations, so the run equals
    the reference exactly."""
    cfg = make_cfg({**SINGLE_CFGS[name], "trials": 1, "conditions": [condition]})
    run_trials(cfg, tmp_path)
    problems = compare(cfg, tmp_path)
    assert not problems, "\n".join(problems[:20])


def test_first_trial_offset_equals_reference_exactly(tmp_path):
    """``BallTrials(first_trial=1)``, B = 1: trial id 1's streams, exactly."""
    cfg = make_cfg({**CFG, "trials": 1, "conditions": ["no-interests"]})
    trials = BallTrials(cfg, cfg.conditions, first_trial=1)
    with (
        CsvAppender(tmp_path / "episodes.csv", EPISODE_COLUMNS) as ep_csv,
        CsvAppender(tmp_path / "interests.csv", INTEREST_COLUMNS) as int_csv,
    ):
        for e in range(cfg.episodes):
            stats = trials.episode()
            ep_csv.extend(_episode_block(trials, e, stats))
            int_csv.extend(_interest_block(trials, e, stats["zeta"]))
    problems = compare(cfg, tmp_path, trial_ids=[1])
    assert not problems, "\n".join(problems[:20])


def test_batched_run_matches_reference(tmp_path):
    """Two trials x two conditions in one batch, with episodes of different lengths side by
    side, against the reference run per (condition, trial): equal to rounding (the float32
    reservoir products [B, n] x [n, n] round differently at B = 1, a matrix-vector product, and
    learning carries that on)."""
    cfg = make_cfg({**CFG, "trials": 2, "conditions": list(CONDITIONS)})
    run_trials(cfg, tmp_path)
    steps = {int(r["steps"]) for r in read_csv_rows(tmp_path / "episodes.csv")}
    assert len(steps) > 1 and max(steps) == cfg.env.max_steps  # ended rows wait in the batch
    problems = compare(cfg, tmp_path, rtol=1e-4, atol=1e-5)
    assert not problems, "\n".join(problems[:20])
