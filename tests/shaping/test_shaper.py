"""Checks of :class:`bumarl.shaping.shaper.RewardShaper` (SPEC §1, Alg. 1 lines 14-19).

A batch of trials is compared with single trials stacked; the utility and the bonus are
recomputed by hand from the predictions (the bonus with an explicit copy of the predictor
taken before each update); the no-interests ablation, the handling of ended trials and the
core claim of chapter 2 (interests recover the team structure of a 2 v 2 game) are checked.
"""

from __future__ import annotations

import copy
import io

import pytest
import torch

from bumarl.agents.reservoir import ReservoirConfig
from bumarl.shaping.functional import random_effects_utility, student_t_kl
from bumarl.shaping.shaper import (
    BonusConfig,
    InterestConfig,
    PredictorConfig,
    RewardShaper,
    ShaperConfig,
    ShapingOutput,
)

F64 = torch.float64
N, K = 3, 2  # agents (rewards), input size
SELF = [0, 1, 2]  # one shaper serves every agent


pytestmark = pytest.mark.usefixtures("one_thread")


def config(interests: bool = True, backbone: str = "reservoir", lr: float = 2e-2) -> ShaperConfig:
    return ShaperConfig(
        predictor=PredictorConfig(
            backbone=backbone, reservoir=ReservoirConfig(n_res=20), mlp_hidden=(12,), lr=lr
        ),
        bonus=BonusConfig(alpha1=0.5, alpha2=0.9),
        interests=InterestConfig(enabled=interests, t_max=10),
    )


def make(
    batch_size: int, dtype: torch.dtype = torch.float32, seed: int = 0, **cfg: object
) -> RewardShaper:
    return RewardShaper(K, SELF, N, batch_size, config(**cfg), seed=seed, dtype=dtype)


def learned(shaper: RewardShaper) -> dict:
    """The shaper's state without the record of its build (which assert_close cannot compare)."""
    state = copy.deepcopy(shaper.state_dict())
    del state["built_with"]
    return state


def stream(batch_size: int, steps: int, seed: int = 0, dtype: torch.dtype = torch.float32):
    """Random ``x [B, G, K]``, rewards ``r [B, G, N]``, masks and trial activity per step."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(batch_size, len(SELF), K, generator=g, dtype=dtype)
        r = torch.randn(batch_size, 1, N, generator=g, dtype=dtype).expand(-1, len(SELF), -1)
        r = r + 0.1 * torch.randn(batch_size, len(SELF), N, generator=g, dtype=dtype)
        mask = torch.rand(batch_size, len(SELF), N, generator=g) < 0.9
        active = torch.rand(batch_size, generator=g) < 0.9
        yield x, r, mask, active


# -- batch = stacked single trials ------------------------------------------------------------
@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_batch_equals_single_trials_stacked(backbone: str) -> None:
    """B = 7 against seven B = 1 shapers of the same seed, over 30 steps with an episode start.

    float32 with atol 1e-6 (rtol 1e-5): a batched matmul may round differently for different
    batch sizes, so bit-equality is not required.
    """
    b = 7
    batch = make(b, backbone=backbone)
    singles = [make(1, backbone=backbone) for _ in range(b)]
    for shaper in [batch, *singles]:
        shaper.reset()
    for t, (x, r, mask, active) in enumerate(stream(b, 30, seed=1)):
        if t == 15:
            for shaper in [batch, *singles]:
                shaper.reset()
        out = batch.shape(x, active=active)
        batch.update(r, mask)
        refs = []
        for i, s in enumerate(singles):
            refs.append(s.shape(x[i : i + 1], active=active[i : i + 1]))
            s.update(r[i : i + 1], mask[i : i + 1])
        for name, got, *parts in zip(ShapingOutput._fields, out, *refs, strict=True):
            torch.testing.assert_close(
                got,
                torch.cat(parts),
                atol=1e-6,
                rtol=1e-5,
                msg=lambda m, n=name, t=t: f"{n} at step {t}: {m}",
            )
    # The run did learn something, so the comparison is not of constants.
    assert float(out.bonus.abs().max()) > 0
    assert float(out.mu.std()) > 1e-2


def test_same_seed_same_run_different_seed_different_reservoir() -> None:
    data = list(stream(2, 10, seed=2))

    def run(seed: int) -> torch.Tensor:
        s = make(2, seed=seed)
        s.reset()
        for x, r, mask, _ in data:
            u = s.shape(x).utility
            s.update(r, mask)
        return u

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))


# -- ablation -----------------------------------------------------------------------------------
def test_no_interests_ablation_gives_zeta_one() -> None:
    s = make(3, interests=False)
    s.reset()
    for x, r, mask, active in stream(3, 15, seed=3):
        out = s.shape(x, active=active)
        s.update(r, mask)
        assert torch.equal(out.zeta, torch.ones(3, len(SELF), N))
        ref = random_effects_utility(
            out.mu.reshape(-1, N), out.sigma.reshape(-1, N), out.nu.reshape(-1), torch.ones(9, N)
        ).reshape(3, len(SELF))
        torch.testing.assert_close(out.utility, ref + out.bonus, rtol=0, atol=0)


# -- utility and bonus by hand ------------------------------------------------------------------
@pytest.mark.parametrize("interests", [True, False])
def test_utility_is_random_effects_plus_bonus_by_hand(interests: bool) -> None:
    """u = random_effects_utility(mu, sigma, nu, zeta) + bonus, and the bonus is eq. 2.3-2.5.

    rho is recomputed against eta_old's prediction from readouts kept here: each trial's
    readout before its latest update as an active trial (an inactive trial's updates are
    empty and leave its eta_old alone); beta is tracked here.
    """
    b, alpha1, alpha2 = 4, 0.5, 0.9
    s = make(b, dtype=F64, interests=interests)
    s.reset()
    beta = torch.zeros(b, len(SELF), dtype=F64)
    heads = None  # per trial, the readout before its latest update as an active trial
    for t, (x, r, mask, active) in enumerate(stream(b, 20, seed=4, dtype=F64)):
        old = None
        if heads is not None:
            # eta_old's prediction at x: a copy of the predictor (same reservoir state) whose
            # readout is replaced by the heads kept here, with no step recorded or pending.
            ref = copy.deepcopy(s.predictor)
            ref._params[-1], ref._pending, ref._last_step = heads.clone(), False, None
            old = ref.predict(x)[0]
        out = s.shape(x, active=active)
        pooled = random_effects_utility(
            out.mu.reshape(-1, N),
            out.sigma.reshape(-1, N),
            out.nu.reshape(-1),
            out.zeta.reshape(-1, N),
        ).reshape(b, len(SELF))
        torch.testing.assert_close(out.utility, pooled + out.bonus, rtol=0, atol=1e-12)
        if old is None:
            old = (out.mu, out.sigma, out.nu)  # no update yet: eta_old = eta
        rho = student_t_kl(
            out.mu.reshape(-1, N),
            out.sigma.reshape(-1, N),
            out.nu.reshape(-1),
            old[0].reshape(-1, N),
            old[1].reshape(-1, N),
            old[2].reshape(-1),
        ).reshape(b, len(SELF), N)
        rho = rho.sum(-1)
        new_beta = alpha2 * beta + (1 - alpha2) * rho
        bonus = alpha1 / new_beta.clamp_min(1.0) * rho
        torch.testing.assert_close(out.bonus, bonus, rtol=1e-10, atol=1e-12)
        beta = torch.where(active[:, None], new_beta, beta)
        torch.testing.assert_close(s.bonus.beta, beta, rtol=0, atol=1e-12)
        if t > 1:  # step 0 learns nothing, so rho_1 = 0
            assert float(rho.max()) > 0
        head = s.predictor.head.clone()  # eta before this update
        rows = active.repeat_interleave(len(SELF))[:, None, None]
        heads = head if heads is None else torch.where(rows, head, heads)
        s.update(r, mask)


def test_zeta_is_the_observers_row_of_its_correlation_matrix() -> None:
    s = make(2, dtype=F64)
    s.reset()
    for x, r, mask, _ in stream(2, 25, seed=5, dtype=F64):
        out = s.shape(x)
        s.update(r, mask)
    mat = s.interests.matrix()  # [B, G, N, N]
    for g, i in enumerate(SELF):
        torch.testing.assert_close(out.zeta[:, g], mat[:, g, i])
        assert torch.equal(out.zeta[:, g, i], torch.ones(2, dtype=F64))
    assert bool((out.zeta.abs() <= 1).all())
    assert float((out.zeta - 1).abs().max()) > 1e-3  # not the ablation's constant


# -- ended trials -------------------------------------------------------------------------------
def test_inactive_trials_keep_interests_beta_and_readout() -> None:
    """Rows of ended trials stay as they are while the other trials go on.

    The readout is compared from the second inactive step on: the first one learns from
    ``r~_{t-1}`` at ``x_{t-1}``, a step at which the trial was still active (whether that pair
    is learned is a separate question, see the report).
    """
    b = 4
    s = make(b)
    s.reset()
    data = list(stream(b, 16, seed=6))
    for x, r, mask, _ in data[:10]:  # warm up with every trial active
        s.shape(x)
        s.update(r, mask)
    active = torch.tensor([True, False, True, False])
    idle = ~active
    grid = torch.arange(b * len(SELF)).reshape(b, len(SELF))
    rows, other = grid[idle].reshape(-1), grid[active].reshape(-1)
    mean, cov, t = s.interests.mean.clone(), s.interests.cov.clone(), s.interests.t.clone()
    beta = s.bonus.beta.clone()
    assert float(beta[idle].abs().min()) > 0
    head = None
    for x, r, mask, _ in data[10:]:
        s.shape(x, active=active)
        s.update(r, torch.ones_like(mask))
        head = s.predictor.head.clone() if head is None else head
    assert torch.equal(s.interests.mean[idle], mean[idle])
    assert torch.equal(s.interests.cov[idle], cov[idle])
    assert torch.equal(s.interests.t[idle], t[idle])
    assert torch.equal(s.bonus.beta[idle], beta[idle])
    assert torch.equal(s.predictor.head[rows], head[rows])
    # The active trials did move on.
    assert not torch.equal(s.interests.cov[active], cov[active])
    assert not torch.equal(s.bonus.beta[active], beta[active])
    assert bool((s.interests.t[active] == t[active] + 6).all())
    assert not torch.equal(s.predictor.head[other], head[other])


# -- the core claim of chapter 2 ----------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_interests_recover_the_team_structure_of_a_2v2_game(seed: int) -> None:
    """r = [+c, +c, -c, -c] + noise, every observer sees c (noisily) in its own input.

    Default lr (5e-4), t_max 100, n_res 30, episodes of 50 steps, 300 steps in all, comm
    noise 0.3 on each received reward: every observer's interest in its teammate ends > 0.5
    and in each opponent < -0.5 (in practice about +-0.99).
    """
    b, n = 3, 4
    cfg = ShaperConfig(predictor=PredictorConfig(reservoir=ReservoirConfig(n_res=30)))
    s = RewardShaper(2, [0, 1, 2, 3], n, b, cfg, seed=seed)
    g = torch.Generator().manual_seed(100 + seed)
    team = torch.tensor([1.0, 1.0, -1.0, -1.0])
    r_prev = torch.zeros(b, n, n)
    mask = torch.zeros(b, n, n, dtype=torch.bool)
    for t in range(300):
        if t % 50 == 0:
            s.reset()
            mask = torch.zeros_like(mask)
        c = torch.randn(b, 1, 1, generator=g)
        # Observer input: a noisy view of c and an unrelated second feature (its "action").
        x = torch.cat(
            [c + 0.1 * torch.randn(b, n, 1, generator=g), torch.randn(b, n, 1, generator=g)], -1
        )
        out = s.shape(x)
        s.update(r_prev, mask)
        r = team * c[:, :, 0]  # [b, n]
        r_prev = r[:, None, :] + 0.3 * torch.randn(b, n, n, generator=g)
        mask = torch.ones_like(mask)
    same_team = torch.outer(team, team)  # +1 for teammates (and self), -1 across teams
    zeta = out.zeta  # [b, observer, target]
    off_diag = ~torch.eye(n, dtype=torch.bool)
    teammates = same_team > 0
    assert bool((zeta[:, teammates & off_diag] > 0.5).all()), zeta
    assert bool((zeta[:, ~teammates] < -0.5).all()), zeta


@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_a_diverged_predictor_raises_instead_of_returning_nan(backbone: str) -> None:
    """The components run unchecked kernels; the shaper's one check names the divergence."""
    shaper = make(2, backbone=backbone)
    shaper.reset()
    shaper.shape(torch.zeros(2, len(SELF), K))
    shaper.predictor.head[0, 0, -1] = float("inf")  # trial 0's first predicted mean overflows
    with pytest.raises(ValueError, match="diverged"):
        shaper.shape(torch.zeros(2, len(SELF), K))


@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_bad_shape_input_names_the_argument(backbone: str) -> None:
    shaper = make(2, backbone=backbone)
    shaper.reset()
    with pytest.raises(ValueError, match=rf"x must have shape .* = \[2, {len(SELF)}, {K}\]"):
        shaper.shape(torch.zeros(2, len(SELF), K + 2))
    x = torch.zeros(2, len(SELF), K)
    for active in (
        torch.ones(3, dtype=torch.bool),
        torch.ones(2),
        torch.ones(2, 1, dtype=torch.bool),
    ):
        with pytest.raises(ValueError, match=r"active must be a bool tensor of shape \[2\]"):
            shaper.shape(x, active=active)
    assert shaper.shape(x, active=torch.tensor([True, False])).utility.shape == (2, len(SELF))


# -- the one-call form of Alg. 1 lines 14-19 ----------------------------------------------------
@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_one_call_equals_shape_then_update(backbone: str) -> None:
    """``shape(x, r_prev, mask)`` computes exactly ``shape(x)`` followed by ``update``."""
    one, two = make(3, backbone=backbone), make(3, backbone=backbone)
    for t, (x, r, mask, active) in enumerate(stream(3, 25, seed=7)):
        if t % 12 == 0:
            one.reset()
            two.reset()
        got = one.shape(x, r, mask, active=active)
        want = two.shape(x, active=active)
        two.update(r, mask)
        for name, a, b in zip(ShapingOutput._fields, got, want, strict=True):
            assert torch.equal(a, b), f"{name} at step {t}"
    assert torch.equal(one.predictor.head, two.predictor.head)
    assert float(got.bonus.abs().max()) > 0  # it learned: the comparison is not of constants


def test_one_call_without_mask_observes_every_reward() -> None:
    one, two = make(2), make(2)
    for shaper in (one, two):
        shaper.reset()
    for x, r, _, _ in stream(2, 6, seed=8):
        got = one.shape(x, r)
        want = two.shape(x)
        two.update(r, torch.ones(r.shape, dtype=torch.bool))
        assert torch.equal(got.utility, want.utility)
    assert torch.equal(one.predictor.head, two.predictor.head)


def test_one_call_bad_rewards_leave_the_shaper_as_it_was() -> None:
    shaper = make(2)
    shaper.reset()
    x, r, mask, _ = next(stream(2, 1, seed=9))
    shaper.shape(x, r, mask)
    before = learned(shaper)
    nan_r = r.clone()
    nan_r[1, 0, 2] = float("nan")
    cases = [
        ((x, r[:, :, :2], mask), r"r_prev must have shape \[2, 3, 3\]"),
        ((x, nan_r, mask), r"r_prev .* must be finite"),
        ((x, r, mask.float()), r"mask must be a bool tensor of shape \[2, 3, 3\]"),
        ((x, None, mask), "mask was given without r_prev"),
        ((x[:, :, :1], r, mask), r"x must have shape"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            shaper.shape(*args)
        torch.testing.assert_close(learned(shaper), before, rtol=0, atol=0, msg=message)


@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_an_inactive_trial_is_as_if_it_had_not_been_called(backbone: str) -> None:
    """Trial 1 of a batch ends its episode early and waits, inactive, for the others; the
    single shaper of that trial is simply not called meanwhile. From the next episode on the
    two agree: learning, ``beta`` and the bonus, whose ``eta_old`` is the parameters before the
    trial's latest real update (not the empty updates of its idle steps)."""
    b = 3
    batch = make(b, dtype=F64, backbone=backbone)
    singles = [make(1, dtype=F64, backbone=backbone) for _ in range(b)]
    data = list(stream(b, 24, seed=10, dtype=F64))
    for shaper in [batch, *singles]:
        shaper.reset()
    for t, (x, r, mask, _) in enumerate(data):
        if t == 12:  # every trial's next episode
            for shaper in [batch, *singles]:
                shaper.reset()
        active = torch.tensor([True, not 8 <= t < 12, True])
        out = batch.shape(x, r, mask, active=active)
        for i, single in enumerate(singles):
            if not active[i]:
                continue
            got = single.shape(x[i : i + 1], r[i : i + 1], mask[i : i + 1])
            for name, a, ref in zip(ShapingOutput._fields, out, got, strict=True):
                torch.testing.assert_close(
                    a[i : i + 1], ref, rtol=1e-12, atol=1e-12, msg=f"{name}, trial {i}, step {t}"
                )
    assert float(out.bonus[1].abs().min()) > 0  # the comparison is not of zeros


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a fallback to eager would test nothing
def test_compiled_one_call_is_one_fused_step_equal_to_the_three_calls() -> None:
    """Compiled, ``shape(x, r_prev, mask)`` runs the readout, the tail and the update as one
    compiled call (RewardPredictor.learn_step) from an episode's third step on. It computes
    what predict, the tail and update compute apart (to float64 rounding), with inactive
    trials, episode starts and an ablation trial; a bad argument leaves it as it was; and a
    shaper resumed from its state mid-episode continues exactly as it does."""
    ablation = torch.tensor([True, False, True])  # trial 1 is the no-interests ablation

    def compiled() -> RewardShaper:
        return RewardShaper(
            K, SELF, N, 3, config(), seed=0, dtype=F64, interests_enabled=ablation, compile=True
        )

    one, two = compiled(), compiled()
    resumed = None
    fused_steps = 0
    learn_step = one.predictor.learn_step

    def counting(*args: object) -> object:
        nonlocal fused_steps
        out = learn_step(*args)  # type: ignore[arg-type]
        fused_steps += out is not None
        return out

    one.predictor.learn_step = counting  # type: ignore[method-assign]
    for t, (x, r, mask, active) in enumerate(stream(3, 26, seed=11, dtype=F64)):
        if t % 13 == 0:
            for shaper in (one, two, resumed):
                if shaper is not None:
                    shaper.reset()
        if t == 9:
            before = copy.deepcopy(one.state_dict())
            learned_before = learned(one)
            with pytest.raises(ValueError, match=r"r_prev \(communicated rewards\) must be finite"):
                one.shape(x, r * float("nan"), mask, active=active)
            torch.testing.assert_close(learned(one), learned_before, rtol=0, atol=0)
            resumed = compiled()
            resumed.load_state_dict(before)
        got = one.shape(x, r, mask, active=active)
        want = two.shape(x, active=active)
        two.update(r, mask)
        for name, a, b in zip(ShapingOutput._fields, got, want, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, msg=f"{name}, step {t}")
        if resumed is not None:
            again = resumed.shape(x, r, mask, active=active)
            for name, a, b in zip(ShapingOutput._fields, got, again, strict=True):
                assert torch.equal(a, b), f"resumed: {name}, step {t}"
    torch.testing.assert_close(one.predictor.head, two.predictor.head, rtol=1e-12, atol=1e-12)
    assert fused_steps == 2 * (13 - 2)  # every step but each episode's first two
    assert float(got.bonus.abs().max()) > 0  # it learned: the comparison is not of constants
    assert bool((got.zeta[1] == 1).all()) and not bool((got.zeta[0] == 1).all())


def test_a_state_taken_between_shape_and_update_resumes_the_update_exactly() -> None:
    """Two-call form: the state after ``shape(x, active=...)`` holds which trials were active,
    so the resumed ``update`` leaves an idle trial's readout alone, as the running one does."""
    run = make(3, dtype=F64)
    run.reset()
    data = list(stream(3, 6, seed=12, dtype=F64))
    for x, r, mask, _ in data[:4]:
        run.shape(x, r, mask)
    x, r, mask, _ = data[4]
    run.shape(x, active=torch.tensor([True, False, True]))
    resumed = make(3, dtype=F64)
    resumed.load_state_dict(copy.deepcopy(run.state_dict()))
    run.update(r, mask)
    resumed.update(r, mask)
    assert torch.equal(resumed.predictor.head, run.predictor.head)
    x, r, mask, _ = data[5]
    for name, a, b in zip(
        ShapingOutput._fields, run.shape(x, r, mask), resumed.shape(x, r, mask), strict=True
    ):
        assert torch.equal(a, b), name


@pytest.mark.parametrize(
    ("other", "match"),
    [
        (dict(seed=1), "seed was 0, here 1"),
        (dict(batch_size=4), "batch_size was 3, here 4"),
        (dict(backbone="mlp"), "backbone was 'reservoir', here 'mlp'"),
    ],
)
def test_a_state_of_a_shaper_built_differently_is_refused(other: dict, match: str) -> None:
    """Another reservoir draw (seed) or other shapes: refused on loading, naming the
    difference, and the shaper is left as it was."""
    run = make(3)
    run.reset()
    for x, r, mask, _ in stream(3, 3):
        run.shape(x, r, mask)
    kw = {"batch_size": 3, "seed": 0, **other}
    target = make(kw.pop("batch_size"), seed=kw.pop("seed"), **kw)
    before = copy.deepcopy(target.state_dict())
    with pytest.raises(ValueError, match=match):
        target.load_state_dict(run.state_dict())
    after = target.state_dict()
    assert all(
        torch.equal(a, b)
        for a, b in zip(before["predictor"]["params"], after["predictor"]["params"], strict=True)
    )


def test_a_state_without_its_build_is_checked_by_its_shapes() -> None:
    """States of earlier versions carry no record of their build: their readout's shape is
    compared."""
    state = make(3).state_dict()
    del state["built_with"]
    with pytest.raises(ValueError, match="predictor parameters have shapes"):
        make(4).load_state_dict(state)
    make(3).load_state_dict(state)


def test_non_tensor_inputs_and_non_bool_switches_are_refused() -> None:
    shaper = make(2)
    shaper.reset()
    with pytest.raises(ValueError, match=r"x must be a torch.Tensor .* got ndarray"):
        shaper.shape(torch.zeros(2, len(SELF), K).numpy())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"interests_enabled must be a bool tensor of shape \[2\]"):
        RewardShaper(K, SELF, N, 2, config(), seed=0, interests_enabled=torch.tensor([1.0, 0.5]))


@pytest.mark.parametrize("bad", [[], [0, N], [0, -1], [1.0], [True]])
def test_the_interest_estimator_checks_each_observers_own_index(bad: list) -> None:
    from bumarl.shaping.interests import InterestEstimator

    with pytest.raises(ValueError, match=r"self_index .*observer"):
        InterestEstimator(2, bad, N, InterestConfig())
    # The shaper checks it first, in its own words (not as the predictor's n_groups = 0).
    with pytest.raises(ValueError, match=r"self_index .*agent"):
        RewardShaper(K, bad, N, 2, config(), seed=0)


def test_a_state_loads_across_settings_that_shape_nothing_it_holds() -> None:
    """A learning rate is not part of the state's build; a record entry that this version
    does not know (a later version's) is not compared; the record survives torch.load's
    weights_only mode."""
    run = make(3)
    state = run.state_dict()
    state["built_with"]["a_later_field"] = 1
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    loaded = torch.load(buf)  # weights_only=True, torch's default
    make(3, lr=5e-3).load_state_dict(loaded)
    state["built_with"]["seed"] = 7  # a copy: the shaper's own record is unchanged
    make(3).load_state_dict(run.state_dict())


def _tensors(obj: object, seen: set[int] | None = None) -> dict[str, torch.Tensor]:
    """Every tensor attribute of ``obj`` and of the bumarl objects it holds, by path."""
    seen = set() if seen is None else seen
    found: dict[str, torch.Tensor] = {}
    if id(obj) in seen:
        return found
    seen.add(id(obj))
    for name, value in vars(obj).items():
        if isinstance(value, torch.Tensor):
            found[name] = value
        elif type(value).__module__.startswith("bumarl"):
            found.update({f"{name}.{k}": v for k, v in _tensors(value, seen).items()})
    return found


def test_every_state_tensor_lives_on_the_requested_device() -> None:
    """'meta' stands in for a GPU (construction only): a counter or index made on the CPU
    would meet the device's tensors at the first step and fail there."""
    cfg = ShaperConfig(predictor=PredictorConfig(reservoir=ReservoirConfig(n_res=20)))
    switch = torch.tensor([True, False, True])  # a per-trial switch given on the CPU
    for enabled in (None, switch):
        shaper = RewardShaper(
            5, [0, 1], 2, 3, cfg, seed=0, device="meta", interests_enabled=enabled
        )
        tensors = _tensors(shaper)
        assert {"interests.t", "interests.enabled", "interests.self_index"} <= set(tensors)
        assert {name for name, t in tensors.items() if t.device.type != "meta"} == set()
