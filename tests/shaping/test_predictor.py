"""Checks of :class:`bumarl.shaping.predictor.RewardPredictor` (SPEC §1 i-ii, eq. 2.1-2.4).

``eta_old``'s prediction of the reservoir backbone is derived from the rank-1 factors of the
latest update; here it is compared with an explicit copy of the readout (and of the whole
predictor) taken before that update. Learning is checked on streams whose rewards are fixed
functions of the input, and the masking, reset and checkpoint contracts one by one.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from bumarl.agents.reservoir import ReservoirConfig
from bumarl.shaping.functional import student_t_nll
from bumarl.shaping.predictor import Prediction, PredictorConfig, RewardPredictor

F64 = torch.float64
B, G, N, K = 3, 2, 3, 2  # trials, observers, predicted rewards, input size
BACKBONES = ["reservoir", "mlp"]


pytestmark = pytest.mark.usefixtures("one_thread")


def make(
    backbone: str = "reservoir",
    dtype: torch.dtype = F64,
    seed: int = 0,
    compile: bool = False,
    **cfg: object,
) -> RewardPredictor:
    config = PredictorConfig(
        **{
            "backbone": backbone,
            "reservoir": ReservoirConfig(n_res=24),
            "mlp_hidden": (16, 12),
            "lr": 1e-2,
            **cfg,
        }
    )
    return RewardPredictor(K, N, G, B, config, seed=seed, dtype=dtype, compile=compile)


def stream(seed: int, steps: int, dtype: torch.dtype = F64):
    """Random inputs ``x [B, G, K]``, rewards ``r [B, G, N]`` and masks (some entries dropped)."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(B, G, K, generator=g, dtype=dtype)
        r = torch.randn(B, G, N, generator=g, dtype=dtype) * 2
        mask = torch.rand(B, G, N, generator=g) < 0.8
        yield x, r, mask


def assert_prediction_close(a: Prediction, b: Prediction, atol: float, rtol: float = 0.0) -> None:
    for name, u, v in zip(Prediction._fields, a, b, strict=True):
        torch.testing.assert_close(u, v, rtol=rtol, atol=atol, msg=lambda m, n=name: f"{n}: {m}")


def readout_prediction(p: RewardPredictor, head: torch.Tensor) -> Prediction:
    """The prediction of readout ``head`` on the reservoir's current state, written out."""
    assert p.reservoir is not None
    state = p.reservoir.state
    h = state.reshape(B * G, -1).to(head.dtype)
    if p.config.normalize_features:  # features h / sqrt(n_res), see the predictor's docstring
        h = h / h.shape[-1] ** 0.5
    phi = F.pad(h, (0, 1), value=1.0)  # [R, F + 1]
    # In the readout's own precision, then in that of the predictor's outputs.
    out = torch.einsum("rof,rf->ro", head, phi).to(state.dtype)
    cfg = p.config
    mu = out[:, :N]
    sigma = F.softplus(out[:, N : 2 * N]) + cfg.sigma_min
    nu = 2 + cfg.nu_eps + F.softplus(out[:, -1])
    return Prediction(mu.reshape(B, G, N), sigma.reshape(B, G, N), nu.reshape(B, G))


# -- eta_old ------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_eta_old_equals_an_explicit_copy_of_the_readout(dtype: torch.dtype) -> None:
    """Reservoir backbone: the rank-1 reconstruction of eta_old matches a stored copy.

    The copies are taken before every update that learns; the first step of an episode learns
    nothing (there is no x_{t-1}), so across an episode start eta_old stays the parameters
    before the last update of the previous episode.
    """
    p = make(dtype=dtype, lr=5e-2)
    # float32: nu ~ 10 has an ulp of 1e-6, so the tolerance is relative as well.
    tol = (1e-12, 0.0) if dtype == F64 else (1e-6, 1e-6)
    starts = (0, 12)
    head_before: torch.Tensor | None = None
    twin: RewardPredictor | None = None
    for t, (x, r, mask) in enumerate(stream(1, 25, dtype)):
        if t in starts:
            p.reset()
            if twin is not None:
                twin.reset()
        cur, old = p.predict(x)
        assert_prediction_close(cur, readout_prediction(p, p.head), *tol)
        if head_before is None:
            assert_prediction_close(old, cur, 0.0)
        else:
            assert twin is not None
            assert_prediction_close(old, readout_prediction(p, head_before), *tol)
            assert_prediction_close(old, twin.predict(x)[0], *tol)
            # A real update happened, so the check is not vacuous.
            assert float((old.mu - cur.mu).abs().max()) > 1e-4
        if t not in starts:  # (otherwise the twin keeps pace through its predict above)
            head_before = p.head.clone()
            twin = copy.deepcopy(p)
        p.update(r, mask)


def _irregular_run(p: RewardPredictor, read_head: bool) -> list[torch.Tensor]:
    """Predictions, NLLs and the final readout of a stream with an episode start, two updates
    without a prediction in between, and (``read_head``) the readout read after each update."""
    seen: list[torch.Tensor] = []
    for t, (x, r, mask) in enumerate(stream(5, 14)):
        if t == 7:
            p.reset()
        seen += [v for prediction in p.predict(x) for v in prediction]  # current, old
        seen.append(p.update(r, mask))
        if read_head:
            p.head  # noqa: B018 (applies the recorded step now, not at the next prediction)
        if t == 4:
            seen.append(p.update(r * 0.5, mask))  # a second step at the same x_{t-1}
    return [*seen, p.head.clone()]


def test_reading_the_readout_between_steps_changes_nothing() -> None:
    """An update's step is applied by the next prediction, or by reading ``head`` before it:
    in eager mode the results are the same either way, to the last bit."""
    plain, read = _irregular_run(make(), False), _irregular_run(make(), True)
    for k, (u, v) in enumerate(zip(plain, read, strict=True)):
        assert torch.equal(u, v), f"output {k}"


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a fallback to eager would test nothing
def test_compiled_readout_step_equals_eager() -> None:
    """The fused pass applies each recorded step exactly once, in place (a lost in-place write
    or a step applied twice would show far above float64 rounding)."""
    eager, compiled = _irregular_run(make(), False), _irregular_run(make(compile=True), False)
    for k, (u, v) in enumerate(zip(eager, compiled, strict=True)):
        torch.testing.assert_close(v, u, rtol=0.0, atol=1e-12, msg=f"output {k}")


def test_eta_old_of_the_mlp_backbone_is_the_parameters_before_the_update() -> None:
    p = make("mlp", lr=5e-2)
    twin = None
    for t, (x, r, mask) in enumerate(stream(2, 10)):
        cur, old = p.predict(x)
        if twin is not None:
            twin_cur, _ = twin.predict(x)
            assert_prediction_close(old, twin_cur, 1e-12)
            if t > 1:
                assert float((old.mu - cur.mu).abs().max()) > 1e-4
        twin = copy.deepcopy(p)
        p.update(r, mask)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_before_any_update_eta_old_equals_eta(backbone: str) -> None:
    p = make(backbone)
    (x, _, _) = next(stream(3, 1))
    cur, old = p.predict(x)
    assert_prediction_close(cur, old, 0.0)
    # Every row starts from the same prediction: mu 0, sigma sigma_init, nu nu_init.
    torch.testing.assert_close(cur.mu, torch.zeros(B, G, N, dtype=F64))
    torch.testing.assert_close(cur.sigma, torch.full((B, G, N), 1.0, dtype=F64))
    torch.testing.assert_close(cur.nu, torch.full((B, G), 10.0, dtype=F64))


# -- learning -----------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", BACKBONES)
def test_predictor_learns_rewards_that_are_functions_of_the_input(backbone: str) -> None:
    """r_0 = +x_0, r_1 = -x_0: the streaming NLL falls.

    lr 5e-3 (10x the default) for the mlp; 5e-2 for the reservoir, whose features are scaled by
    1/sqrt(n_res) (about the same step on 40 neurons as 5e-3 on raw features).
    """
    lr = 5e-2 if backbone == "reservoir" else 5e-3
    cfg = PredictorConfig(
        backbone=backbone, reservoir=ReservoirConfig(n_res=40), mlp_hidden=(32,), lr=lr
    )
    b = 4
    p = RewardPredictor(2, 2, 1, b, cfg, seed=0)
    g = torch.Generator().manual_seed(1)
    ones = torch.ones(b, 1, 2, dtype=torch.bool)
    r_prev = torch.zeros(b, 1, 2)
    nll = []
    for _ in range(600):
        x = torch.randn(b, 1, 2, generator=g)
        p.predict(x)
        nll.append(p.update(r_prev, ones))
        r_prev = torch.cat([x[..., :1], -x[..., :1]], -1)
    # Entry k is the NLL of (x_k, r_k), learned at step k + 1; step 0 learns nothing.
    losses = torch.stack(nll[1:]).mean((1, 2))
    first, last = float(losses[:100].mean()), float(losses[-100:].mean())
    assert last < first - 0.5, (first, last)
    # The predictions themselves follow the rule (20 more inputs, no more learning).
    err, size = 0.0, 0.0
    for _ in range(20):
        x = torch.randn(b, 1, 2, generator=g)
        target = torch.cat([x[..., :1], -x[..., :1]], -1)
        err += float((p.predict(x)[0].mu - target).abs().mean())
        size += float(target.abs().mean())
    assert err < 0.5 * size, err / size


@pytest.mark.parametrize("backbone", BACKBONES)
def test_update_returns_the_nll_of_the_previous_pair(backbone: str) -> None:
    """update(r~_{t-1}) scores r~_{t-1} at x_{t-1} under eta as it stands before this step."""
    p = make(backbone)
    x_prev: torch.Tensor | None = None
    state_prev: torch.Tensor | None = None
    for x, r, mask in stream(4, 6):
        p.predict(x)
        if x_prev is None:
            nll = p.update(r, mask)
            torch.testing.assert_close(nll, torch.zeros(B, G, dtype=F64), rtol=0, atol=0)
        else:
            ref = _nll_at(p, state_prev, x_prev, r, mask)
            nll = p.update(r, mask)
            torch.testing.assert_close(nll, ref, rtol=0, atol=1e-12)
        x_prev = x
        state_prev = p.reservoir.state.clone() if p.reservoir is not None else None


def _nll_at(p: RewardPredictor, x_state: torch.Tensor | None, x: torch.Tensor, r, mask):
    """The NLL of ``r`` at input ``x`` (reservoir state ``x_state``) under eta as it stands."""
    if x_state is not None:
        assert p.reservoir is not None
        now = p.reservoir.state.clone()
        p.reservoir.load_state_dict({"h": x_state.transpose(0, 1).clone()})
        at_x = readout_prediction(p, p.head)
        p.reservoir.load_state_dict({"h": now.transpose(0, 1).clone()})
    else:
        at_x = copy.deepcopy(p).predict(x)[0]
    return student_t_nll(
        r.reshape(-1, N),
        at_x.mu.reshape(-1, N),
        at_x.sigma.reshape(-1, N),
        at_x.nu.reshape(-1),
        mask.reshape(-1, N),
    ).reshape(B, G)


@pytest.mark.parametrize(
    ("backbone", "fused"), [("reservoir", False), ("mlp", False), ("reservoir", True)]
)
def test_a_second_update_without_a_prediction_starts_from_the_stepped_parameters(
    backbone: str, fused: bool
) -> None:
    """Two updates on x_{t-1} in a row: the second scores r~ under eta after the first (the
    reservoir's output kept for x_{t-1} had missed the first step: a stale gradient), also
    when the first is the compiled one-call step."""
    p = make(backbone, compile=fused)
    (x0, r0, m0), (x1, r, mask), (x2, _, _) = stream(5, 3)
    p.predict(x0)
    p.update(r0, m0)  # the episode's first step learns nothing
    if fused:
        p.predict(x1)
        p.update(r0, m0)  # a recorded step, which the one-call step applies
        state, at = p.reservoir.state.clone(), x1
        stepped = p.learn_step(x2, r, mask, None, _no_tail, ())
        assert stepped is not None  # the compiled path ran
    else:
        state, at = (p.reservoir.state.clone() if p.reservoir is not None else None), x0
        p.predict(x1)
        p.update(r, mask)
    expected = _nll_at(p, state, at, r, mask)
    torch.testing.assert_close(p.update(r, mask), expected, rtol=0, atol=1e-12)


def _no_tail(out: torch.Tensor, out_old: torch.Tensor) -> torch.Tensor:
    return out


# -- masking ------------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", BACKBONES)
def test_nothing_observed_changes_nothing(backbone: str) -> None:
    p = make(backbone)
    none = torch.zeros(B, G, N, dtype=torch.bool)
    for t, (x, r, mask) in enumerate(stream(5, 8)):
        p.predict(x)
        if t < 4:
            p.update(r, mask)
            continue
        before = [q.clone() for q in p.params]
        nll = p.update(r * 1e30, none)  # huge unobserved values must not leak in either
        for q0, q1 in zip(before, p.params, strict=True):
            assert torch.equal(q0, q1)
        assert bool((nll == 0).all())


@pytest.mark.parametrize("backbone", BACKBONES)
def test_unobserved_rewards_leave_their_readout_rows_alone(backbone: str) -> None:
    p = make(backbone)
    mask = torch.zeros(B, G, N, dtype=torch.bool)
    mask[..., 0] = True  # only agent 0's reward is received, by every observer
    for t, (x, r, _) in enumerate(stream(6, 6)):
        p.predict(x)
        before = p.head.clone()
        p.update(r, mask)
        if t == 0:
            continue
        moved = (p.head - before).abs().amax(-1)  # [R, 2N + 1]
        for j in (1, 2):
            assert bool((moved[:, j] == 0).all()), f"mu_{j} readout moved"
            assert bool((moved[:, N + j] == 0).all()), f"sigma_{j} readout moved"
        assert bool((moved[:, 0] > 0).all()) and bool((moved[:, N] > 0).all())
        assert bool((moved[:, -1] > 0).all())  # the shared nu learns from agent 0


@pytest.mark.parametrize("backbone", BACKBONES)
def test_masked_rows_are_independent_of_the_other_rows(backbone: str) -> None:
    """Rows are separate predictors: a row's mask does not affect another row's parameters."""
    a, b = make(backbone), make(backbone)
    for x, r, mask in stream(7, 6):
        a.predict(x)
        b.predict(x)
        a.update(r, mask)
        mask_b = mask.clone()
        mask_b[1] = False  # trial 1 of b observes nothing
        b.update(r, mask_b)
    rows = torch.arange(B * G).reshape(B, G)
    other = rows[[0, 2]].reshape(-1)
    for qa, qb in zip(a.params, b.params, strict=True):
        assert torch.equal(qa[other], qb[other])


# -- reset --------------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", BACKBONES)
def test_first_step_after_reset_learns_nothing(backbone: str) -> None:
    p = make(backbone)
    data = list(stream(8, 8))
    for t, (x, r, mask) in enumerate(data):
        if t in (0, 5):
            p.reset()
        p.predict(x)
        before = [q.clone() for q in p.params]
        nll = p.update(r, mask)
        changed = any(not torch.equal(q0, q1) for q0, q1 in zip(before, p.params, strict=True))
        if t in (0, 5):
            assert not changed and bool((nll == 0).all())
        else:
            assert changed and bool((nll != 0).any())


def test_reset_zeroes_the_reservoir() -> None:
    p = make()
    for x, r, mask in stream(9, 3):
        p.predict(x)
        p.update(r, mask)
    p.reset()
    assert p.reservoir is not None and bool((p.reservoir.state == 0).all())


# -- ranges -------------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_sigma_above_sigma_min_and_nu_above_two(backbone: str, dtype: torch.dtype) -> None:
    """Rewards of scale 100, then a constant 0 (sigma shrinks), with a large lr of 5e-2."""
    p = make(backbone, dtype=dtype, lr=5e-2)
    g = torch.Generator().manual_seed(10)
    r = torch.zeros(B, G, N, dtype=dtype)
    ones = torch.ones(B, G, N, dtype=torch.bool)
    for t in range(250):
        x = torch.randn(B, G, K, generator=g, dtype=dtype)
        for pred in p.predict(x):
            assert bool((pred.sigma > p.config.sigma_min).all())
            assert bool((pred.nu > 2).all())
            assert all(bool(torch.isfinite(q).all()) for q in pred)
        p.update(r, ones)
        big = torch.randn(B, G, N, generator=g, dtype=dtype) * 100
        r = big if t < 120 else torch.zeros_like(big)


# -- checkpoints --------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("between", [False, True], ids=["after-update", "before-update"])
def test_state_dict_round_trip(backbone: str, between: bool) -> None:
    _check_round_trip(backbone, compile=False, between=between)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a fallback to eager would test nothing
@pytest.mark.parametrize("between", [False, True], ids=["after-update", "before-update"])
def test_state_dict_round_trip_of_the_compiled_readout(between: bool) -> None:
    """The fused readout applies each update's step at the next prediction: a checkpoint taken
    in between holds that step as recorded and resumes exactly where the run would have gone."""
    _check_round_trip("reservoir", compile=True, between=between)


def test_a_checkpoint_of_an_earlier_version_resumes_exactly() -> None:
    """Earlier versions applied each step in the update and saved neither ``pending`` nor
    ``dot_prev``; such a checkpoint, taken between a prediction and its update, resumes."""
    _check_round_trip("reservoir", compile=False, between=True, earlier_version=True)


def _check_round_trip(
    backbone: str, compile: bool, between: bool, earlier_version: bool = False
) -> None:
    """Checkpoint after 6 steps (``between``: after the 7th prediction, before its update),
    resume in a predictor with progress of its own, and compare with the run that went on."""
    data = list(stream(11, 14))
    p = make(backbone, compile=compile)
    for x, r, mask in data[:6]:
        p.predict(x)
        p.update(r, mask)
    if between:
        p.predict(data[6][0])
    if earlier_version:
        p.head  # noqa: B018 (applies the recorded step, as the earlier update did)
    saved = p.state_dict()
    if earlier_version:
        del saved["pending"], saved["dot_prev"]

    def go_on(pred: RewardPredictor) -> list[torch.Tensor]:
        seen: list[torch.Tensor] = []
        if between:
            seen.append(pred.update(*data[6][1:]))
        for x, r, mask in data[7 if between else 6 :]:
            seen += [t for prediction in pred.predict(x) for t in prediction]  # current, old
            seen.append(pred.update(r, mask))
        return [*seen, pred.head.clone()]

    expected = go_on(p)
    q = make(backbone, compile=compile)  # same seed: the reservoir is built, not loaded
    for x, r, mask in data[:2]:  # some unrelated progress, to be overwritten
        q.predict(x)
        q.update(r, mask)
    q.predict(data[2][0])  # and a step of its own recorded, not yet applied
    q.load_state_dict(saved)
    for k, (got, want) in enumerate(zip(go_on(q), expected, strict=True)):
        assert torch.equal(got, want), f"output {k}"
    # Loading into the original predictor rewinds it too.
    p.load_state_dict(saved)
    assert torch.equal(go_on(p)[-1], expected[-1])


# -- input checks -------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone", BACKBONES)
def test_bad_predict_input_names_x(backbone: str) -> None:
    p = make(backbone)
    for shape in [(B, G), (B, G + 1, K), (B + 1, G, K), (B, G, K, 1), (B, G, K + 1)]:
        with pytest.raises(ValueError, match=rf"x must have shape .* = \[{B}, {G}, {K}\]"):
            p.predict(torch.zeros(shape, dtype=F64))
    bad = torch.zeros(B, G, K, dtype=F64)
    bad[1, 0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"x \(the predictor's input\) must be finite"):
        p.predict(bad)


def test_bad_update_input_names_the_argument() -> None:
    p = make()
    p.predict(torch.zeros(B, G, K, dtype=F64))
    ok_r = torch.zeros(B, G, N, dtype=F64)
    ok_m = torch.ones(B, G, N, dtype=torch.bool)
    with pytest.raises(ValueError, match="r_prev must have shape"):
        p.update(torch.zeros(B, G, N + 1, dtype=F64), ok_m)
    expected = rf"mask must be a bool tensor of shape \[{B}, {G}, {N}\]"
    for mask in (torch.ones(B, G, dtype=torch.bool), torch.ones(B, G, N)):
        with pytest.raises(ValueError, match=expected):
            p.update(ok_r, mask)
    bad = ok_r.clone()
    bad[0, 1, 2] = float("inf")
    with pytest.raises(ValueError, match=r"r_prev .* must be finite"):
        p.update(bad, ok_m)


@pytest.mark.parametrize(
    ("cfg", "match"), [({"nu_init": 2.0005}, "nu_init"), ({"sigma_init": 0.01}, "sigma_init")]
)
def test_inconsistent_config_is_rejected(cfg: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make(**cfg)


@pytest.mark.parametrize("name", ["n_inputs", "n_targets", "n_groups", "batch_size"])
@pytest.mark.parametrize("value", [0, 2.5, True])
def test_sizes_that_are_not_positive_ints_are_named(name: str, value: object) -> None:
    sizes = {"n_inputs": 3, "n_targets": 2, "n_groups": 2, "batch_size": 2, name: value}
    with pytest.raises(ValueError, match=rf"{name} must be an int >= 1, got {value!r}"):
        RewardPredictor(**sizes, config=PredictorConfig(), seed=0)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
def test_identical_reward_streams_give_bit_identical_predictions(compile: bool) -> None:
    """Teammates' rewards are identical; their predictions must be too, to the last bit.

    Otherwise rounding noise, amplified by the streaming SGD, decorrelates them (eq. 2.6).
    The compiled readout (a row sum fused with the step) must treat every output alike too.
    """
    torch.manual_seed(0)
    b, g, n = 8, 4, 4
    cfg = PredictorConfig(reservoir=ReservoirConfig(n_res=120), lr=0.05)
    p = RewardPredictor(8, n, g, b, cfg, seed=3, compile=compile)
    ones = torch.ones(b, g, n, dtype=torch.bool)
    r_prev = torch.zeros(b, g, n)
    for _ in range(200):
        cur, _ = p.predict(torch.randn(b, g, 8))
        p.update(r_prev, ones)
        c = torch.randn(b, 1, 1) * 0.3
        r_prev = torch.cat([c, c, -c, -c], -1).expand(b, g, n)
    assert torch.equal(cur.mu[..., 0], cur.mu[..., 1])
    assert torch.equal(cur.mu[..., 2], -cur.mu[..., 0])
    assert torch.equal(cur.sigma[..., 0], cur.sigma[..., 3])


@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_an_inactive_trial_learns_nothing_whatever_its_mask(backbone: str) -> None:
    p = make(backbone)
    g = torch.Generator().manual_seed(11)
    active = torch.tensor([True, False, True])
    idle_rows = (~active).repeat_interleave(G)
    for _ in range(4):
        p.predict(torch.randn(B, G, K, generator=g, dtype=F64))
        before = [t.clone() for t in p.params]
        p.update(
            torch.randn(B, G, N, generator=g, dtype=F64),
            torch.ones(B, G, N, dtype=torch.bool),
            active,
        )
        after = p.params
    for old, new in zip(before, after, strict=True):
        assert torch.equal(old[idle_rows], new[idle_rows])
        assert not torch.equal(old[~idle_rows], new[~idle_rows])
    with pytest.raises(ValueError, match=r"active must be a bool tensor of shape \[3\]"):
        p.update(torch.zeros(B, G, N, dtype=F64), torch.ones(B, G, N, dtype=torch.bool), active[:2])


def test_reused_feature_row_buffers_change_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """The feature rows are written into reused buffers. A run with every case that keeps
    older rows alive (a prediction without an update before an episode start, so that the
    latest update's rows outlive the episode; idle trials; two updates at one input) gives
    bit for bit what fresh rows at every step give."""

    def run(p: RewardPredictor) -> list[torch.Tensor]:
        seen: list[torch.Tensor] = []
        active = torch.tensor([True, False, True])[:B]
        for t, (x, r, mask) in enumerate(stream(9, 16)):
            if t in (6, 11):
                p.reset()
            seen += [v for prediction in p.predict(x) for v in prediction]
            if t in (5, 10):  # an episode's last step: no update follows
                continue
            seen.append(p.update(r, mask, active if t % 3 == 0 else None))
            if t == 3:
                seen.append(p.update(r * 0.5, mask))
        return [*seen, p.head.clone()]

    reused = run(make())
    monkeypatch.setattr(
        RewardPredictor, "_free_row_buffer", lambda self: torch.empty_like(self._row_buffers[0])
    )
    fresh = run(make())
    for k, (u, v) in enumerate(zip(reused, fresh, strict=True)):
        assert torch.equal(u, v), f"output {k}"
