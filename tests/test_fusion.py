"""``bumarl.fusion``: the opt-in torch.compile of a step's elementwise work.

The switch and the fallback, and compiled against eager runs of every fused function (the ball
experiment's env, shaper and learner): they agree to rounding. A fallback to eager
inside those runs is an error here (``RuntimeWarning`` raised), so a function that stops
compiling fails the test instead of silently running slower. Compiling takes about half a
minute (inductor caches it on disk for later runs).
"""

from __future__ import annotations

import functools
from typing import Any

import pytest
import torch

from bumarl.agents.actor_critic import ActorCritic, ActorCriticConfig
from bumarl.agents.reservoir import ReservoirConfig
from bumarl.envs.ball import BallGame
from bumarl.fusion import fused
from bumarl.rng import TrialRNG
from bumarl.shaping import predictor
from bumarl.shaping.predictor import PredictorConfig
from bumarl.shaping.shaper import RewardShaper, ShaperConfig


def _double(x: torch.Tensor) -> torch.Tensor:
    return 2 * x


def test_disabled_returns_the_function_itself() -> None:
    assert fused(_double, False) is _double


def test_options_reach_the_compiler_only_when_enabled() -> None:
    assert fused(_double, False, {"no_such_inductor_option": 1}) is _double
    for fn in (_double, functools.partial(_scaled, scale=2.0)):
        # An option this torch does not know is dropped with a warning; fn still compiles.
        with pytest.warns(RuntimeWarning, match="no_such_inductor_option"):
            f = fused(fn, True, {"no_such_inductor_option": 1})
        torch.testing.assert_close(f(torch.ones(2)), torch.full((2,), 2.0))


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no fallback to eager
def test_a_partial_compiles_with_known_options() -> None:
    f = fused(functools.partial(_scaled, scale=3.0), True, {"realize_reads_threshold": 1})
    torch.testing.assert_close(f(torch.ones(2)), torch.full((2,), 3.0))


def test_the_predictor_compiles_its_readout_step_with_its_options(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    seen: dict[str, object] = {}

    def record(fn: Any, enabled: bool, options: dict[str, Any] | None = None) -> Any:
        seen[getattr(fn, "func", fn).__name__] = options
        return fn

    monkeypatch.setattr(predictor, "fused", record)
    cfg = PredictorConfig(reservoir=ReservoirConfig(n_res=32))
    predictor.RewardPredictor(3, 2, 1, 2, cfg, seed=0, compile=True)
    assert seen["readout_step"] == predictor.READOUT_STEP_OPTIONS


def test_a_function_that_cannot_compile_warns_and_runs_eagerly() -> None:
    calls: list[int] = []

    def data_dependent(x: torch.Tensor) -> torch.Tensor:
        calls.append(1)  # a Python side effect: traced once, then not at all when compiled
        if bool(x.sum() > 0):  # data-dependent control flow: no full graph
            return x + 1
        return x - 1

    f = fused(data_dependent, True)
    with pytest.warns(RuntimeWarning, match="running eagerly"):
        out = f(torch.ones(3))
    torch.testing.assert_close(out, torch.full((3,), 2.0))
    torch.testing.assert_close(f(-torch.ones(3)), torch.full((3,), -2.0))  # eager from now on


def _scaled(x: torch.Tensor, *, scale: float) -> torch.Tensor:
    return x * scale


def _shifted(x: torch.Tensor, *, shift: float) -> torch.Tensor:
    return x + shift


def _clamped(x: torch.Tensor, *, low: float) -> torch.Tensor:
    return x.clamp_min(low)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_partials_of_different_functions_do_not_share_a_recompilation_budget() -> None:
    """Dynamo traces every ``functools.partial`` through one shared wrapper: compiled as such,
    the shapers' partials of a process exhausted its budget and fell back to eager."""
    x = torch.arange(4.0)
    partials = [
        functools.partial(_scaled, scale=2.0),
        functools.partial(_shifted, shift=1.0),
        functools.partial(_clamped, low=1.5),
    ]
    with torch._dynamo.config.patch(recompile_limit=2):
        outs = [fused(f, True)(x) for f in partials]
    for f, out in zip(partials, outs, strict=True):
        torch.testing.assert_close(out, f(x))


def _run(compile: bool, steps: int = 30) -> list[torch.Tensor]:
    """A few steps of env + shaper + learner of the ball experiment, B = 3 (no experiment)."""
    torch.manual_seed(0)
    b, n = 3, BallGame.n_agents
    res = ReservoirConfig(n_res=24)
    env = BallGame(b, compile=compile)
    shaper = RewardShaper(
        8, list(range(n)), n, b, ShaperConfig(predictor=PredictorConfig(reservoir=res)), 0,
        compile=compile,
    )  # fmt: skip
    learner = ActorCritic(
        6, 2, n, b, ActorCriticConfig(reservoir=res), 1, rng=TrialRNG(0, b, stream=1),
        compile=compile,
    )  # fmt: skip
    obs = env.reset(seeds=list(range(b)))
    shaper.reset()
    learner.reset(obs)
    r_prev, mask = torch.zeros(b, n, n), torch.ones(b, n, n, dtype=torch.bool)
    seen = []
    for _ in range(steps):
        actions = learner.act()
        active = ~env.done
        next_obs, reward, _ = env.step(actions)
        out = shaper.shape(torch.cat([obs / 2, actions / 5], -1), active=active)
        learner.update(out.utility, next_obs, env.terminated, active)
        shaper.update(r_prev, mask)
        r_prev = reward[:, None, :].expand(b, n, n)
        obs = next_obs
        seen += [next_obs, out.utility, out.zeta, learner.policy_scale()]
    return seen


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_compiled_components_equal_eager_to_rounding() -> None:
    eager, compiled = _run(False), _run(True)
    for k, (a, c) in enumerate(zip(eager, compiled, strict=True)):
        torch.testing.assert_close(c, a, rtol=1e-4, atol=1e-5, msg=f"output {k}")
