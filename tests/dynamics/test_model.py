"""Batched Gaussian dynamics model (SPEC §2): likelihood, normaliser, sweep, eq. 3.18."""

from __future__ import annotations

import math

import pytest
import torch

from bumarl.dynamics.losses import spmo_loss, utopia_shift
from bumarl.dynamics.model import GaussianDynamicsModel
from bumarl.optim.tadam import TAdam

OBS, ACT = 4, 2


def _data(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = 3.0 + 2.0 * torch.randn(n, OBS, generator=g, dtype=torch.float64)
    act = torch.rand(n, ACT, generator=g, dtype=torch.float64)
    delta = 0.1 * torch.randn(n, OBS, generator=g, dtype=torch.float64) + 0.05 * act[:, :1]
    return obs, act, obs + delta


def _model(n_models: int, seed: int = 0, **kwargs: object) -> GaussianDynamicsModel:
    torch.manual_seed(seed)
    return GaussianDynamicsModel(OBS, ACT, n_models=n_models, **kwargs).double()  # type: ignore[arg-type]


def test_nll_matches_torch_normal() -> None:
    model = _model(2, hidden=(16, 16))
    obs, act, nxt = _data(50)
    model.set_normalizer(obs, act, nxt)
    batch = [t.expand(2, *t.shape) for t in (obs, act, nxt)]
    mean, log_var = model(batch[0], batch[1])
    assert mean.shape == log_var.shape == (2, 50, OBS)
    expected = -torch.distributions.Normal(mean, torch.exp(0.5 * log_var)).log_prob(batch[2])
    nll = model.nll(*batch)
    assert nll.shape == (2, 50)
    torch.testing.assert_close(nll, expected.sum(-1))
    torch.testing.assert_close(model.predict_mean(batch[0], batch[1]), mean)


def test_normalizer_buffers() -> None:
    model = _model(3)
    obs, act, nxt = _data(40)
    obs[:, 1] = 7.0  # a constant feature keeps std 1 instead of ~0
    nxt[:, 1] = 7.0
    model.set_normalizer(obs, act, nxt)
    inputs = torch.cat([obs, act], dim=-1)
    assert model.input_mean.shape == (3, 1, OBS + ACT)
    torch.testing.assert_close(model.input_mean[2, 0], inputs.mean(0))
    std = inputs.std(0, correction=0)
    std[1] = 1.0
    torch.testing.assert_close(model.input_std[0, 0], std)
    torch.testing.assert_close(model.delta_mean[1, 0], (nxt - obs).mean(0))
    assert model.delta_std[0, 0, 1].item() == 1.0

    # One fit per model from [E, n, dim].
    per_model = [torch.stack([t, 2.0 * t, 3.0 * t]) for t in (obs, act, nxt)]
    model.set_normalizer(*per_model)
    torch.testing.assert_close(model.input_mean[1, 0], 2.0 * inputs.mean(0))


def test_log_variance_stays_within_soft_bounds() -> None:
    model = _model(1, hidden=(8,))
    obs, act, _ = _data(10)
    with torch.no_grad():
        for bias in (1e3, -1e3):
            model.output_layer.bias.fill_(bias)
            _, log_var = model(obs[None], act[None])
            # Identity normaliser: log_var is in the bounds' units. The bounds are soft: the
            # outer softplus lifts the top by softplus(-(0.5 + 10)) ~ 3e-5.
            target = 0.5 if bias > 0 else -10.0
            torch.testing.assert_close(log_var, torch.full_like(log_var, target), atol=3e-5, rtol=0)
    assert model.log_var_bound_penalty().tolist() == [pytest.approx(OBS * 10.5)]


def test_log_variance_bounds_are_fixed_unless_learnt() -> None:
    """mbrl-lib's default: the bounds are buffers (saved, never stepped); with
    ``learn_log_var_bounds`` they are parameters (PETS) that the penalty pulls together."""
    fixed, learnt = _model(2, hidden=(8,)), _model(2, hidden=(8,), learn_log_var_bounds=True)
    names = {n for n, _ in fixed.named_parameters()}
    assert not names & {"max_log_var", "min_log_var"}
    assert {"max_log_var", "min_log_var"} <= set(fixed.state_dict())
    assert {"max_log_var", "min_log_var"} <= {n for n, _ in learnt.named_parameters()}
    obs, act, nxt = _data(32)
    for model in (fixed, learnt):
        # Adam (k_dof = inf): t-Adam damps its first steps (see bumarl.optim.tadam).
        opt = TAdam(model.parameters(), lr=1e-2, k_dof=math.inf, n_batch_dims=1)
        batch = [t.expand(2, *t.shape) for t in (obs, act, nxt)]
        for _ in range(3):
            opt.zero_grad()
            (model.nll(*batch).mean(-1) + 0.01 * model.log_var_bound_penalty()).sum().backward()
            opt.step()
    assert torch.equal(fixed.min_log_var, torch.full((2, 1, OBS), -10.0, dtype=torch.float64))
    assert torch.equal(fixed.max_log_var, torch.full((2, 1, OBS), 0.5, dtype=torch.float64))
    # Learnt, both move: the ceiling with the NLL, the floor (far below every prediction, so
    # the NLL hardly reaches it) up with the penalty's gradient of -1.
    assert not torch.equal(learnt.max_log_var, torch.full_like(learnt.max_log_var, 0.5))
    assert bool((learnt.min_log_var > -10.0).all())
    with pytest.raises(ValueError, match="learn_log_var_bounds must be a bool"):
        GaussianDynamicsModel(OBS, ACT, learn_log_var_bounds=1)  # type: ignore[arg-type]


@pytest.mark.parametrize("learn_bounds", [False, True], ids=["fixed-bounds", "learnt-bounds"])
def test_batched_sweep_equals_separate_models(learn_bounds: bool) -> None:
    n_models, alphas = 3, torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    sweep = _model(n_models, hidden=(32, 32), learn_log_var_bounds=learn_bounds)
    singles = [
        _model(1, seed=10 + i, hidden=(32, 32), learn_log_var_bounds=learn_bounds)
        for i in range(n_models)
    ]
    initial = {k: v.clone() for k, v in sweep.state_dict().items()}
    for i, single in enumerate(singles):
        single.load_state_dict({k: v[i : i + 1].clone() for k, v in initial.items()})

    obs, act, nxt = _data(64, seed=1)
    for m in (sweep, *singles):
        m.set_normalizer(obs, act, nxt)
    opt_sweep = TAdam(sweep.parameters(), lr=1e-2, n_batch_dims=1)
    opt_singles = [TAdam(m.parameters(), lr=1e-2) for m in singles]

    def loss(model: GaussianDynamicsModel, alpha: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        e = model.n_models
        batch = [t[idx].expand(e, -1, -1) for t in (obs, act, nxt)]
        per_model = spmo_loss(utopia_shift(model.nll(*batch)), alpha, 1e-4)
        # Summing over models keeps them independent: each slice gets its own gradient.
        return (per_model + 0.01 * model.log_var_bound_penalty()).sum()

    g = torch.Generator().manual_seed(2)
    for _ in range(5):
        idx = torch.randperm(64, generator=g)[:16]
        opt_sweep.zero_grad()
        loss(sweep, alphas, idx).backward()
        opt_sweep.step()
        for alpha, single, opt in zip(alphas, singles, opt_singles, strict=True):
            opt.zero_grad()
            loss(single, alpha.view(1), idx).backward()
            opt.step()

    trained = sweep.state_dict()
    for i, single in enumerate(singles):
        for key, value in single.state_dict().items():
            torch.testing.assert_close(trained[key][i : i + 1], value, msg=key)
    # The models did train, and differently (their alphas differ).
    assert not torch.equal(trained["output_layer.weight"], initial["output_layer.weight"])
    assert not torch.allclose(trained["output_layer.weight"][0], trained["output_layer.weight"][2])


def _windows(e: int, k: int, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    obs = torch.randn(e, k, horizon + 1, OBS, generator=g, dtype=torch.float64)
    act = torch.randn(e, k, horizon, ACT, generator=g, dtype=torch.float64)
    return obs, act


def test_rollout_nll_with_one_step_is_the_one_step_nll() -> None:
    model = _model(2, hidden=(16,))
    obs_w, act_w = _windows(2, 7, 1)
    out = model.rollout_nll(obs_w, act_w)
    assert out.shape == (2, 7)
    torch.testing.assert_close(out, model.nll(obs_w[:, :, 0], act_w[:, :, 0], obs_w[:, :, 1]))


def test_rollout_nll_rolls_the_mean_open_loop() -> None:
    model = _model(2, hidden=(16,))
    obs_w, act_w = _windows(2, 5, 3)
    s = model.predict_mean(obs_w[:, :, 0], act_w[:, :, 0])
    s = model.predict_mean(s, act_w[:, :, 1])
    expected = model.nll(s, act_w[:, :, 2], obs_w[:, :, 3])
    torch.testing.assert_close(model.rollout_nll(obs_w, act_w), expected)


def test_a_rollout_that_overflows_scores_inf_for_its_model_alone() -> None:
    model = _model(2, hidden=(16,))
    obs_w, act_w = _windows(2, 5, 10)
    healthy = model.rollout_nll(obs_w, act_w)[0]
    with torch.no_grad():
        for p in model.parameters():
            p[1].mul_(1e30)  # model 1 diverged: its mean state overflows within the rollout
    out = model.rollout_nll(obs_w, act_w)
    assert out[1].tolist() == [math.inf] * 5
    torch.testing.assert_close(out[0], healthy)


def test_configurable_activation_changes_the_function() -> None:
    obs, act, _ = _data(5)
    relu = _model(1, hidden=(8,))
    tanh = _model(1, hidden=(8,), activation=torch.nn.Tanh)
    tanh.load_state_dict(relu.state_dict())
    assert not torch.allclose(relu(obs[None], act[None])[0], tanh(obs[None], act[None])[0])


@pytest.mark.parametrize(("low", "high"), [(-10.0, math.inf), (-math.inf, 0.5), (math.nan, 0.5)])
def test_log_variance_bounds_must_be_finite(low: float, high: float) -> None:
    with pytest.raises(ValueError, match="min_log_var and max_log_var must be finite"):
        GaussianDynamicsModel(OBS, ACT, min_log_var=low, max_log_var=high)


def test_bounds_beyond_the_dtype_are_refused_at_construction() -> None:
    """Before any normalisation is fitted the units are the normalised ones; the range is the
    dtype's the model is built in."""
    with pytest.raises(ValueError, match=r"reach \[-100, .*narrow min_log_var"):
        GaussianDynamicsModel(OBS, ACT, min_log_var=-100.0)
    with pytest.raises(ValueError, match=r"reach \[-800, .*torch.float64 holds"):
        GaussianDynamicsModel(OBS, ACT, min_log_var=-800.0, dtype=torch.float64)


def test_bounds_beyond_the_dtype_in_the_datas_units_are_refused_leaving_the_model() -> None:
    """The bounds are on the normalised log-variance: a state change of std 1e-2 moves them by
    2 log 1e-2 = -9.2, and -80 - 9.2 is beyond float32's exp(-log var)."""
    model = GaussianDynamicsModel(OBS, ACT, min_log_var=-80.0, max_log_var=0.5)
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(50, OBS, generator=g), torch.randn(50, ACT, generator=g)
    nxt = obs + 1e-2 * torch.randn(50, OBS, generator=g)
    with pytest.raises(ValueError, match=r"reach \[-89\.\d+, .*narrow min_log_var"):
        model.set_normalizer(obs, act, nxt)
    assert torch.equal(model.delta_std, torch.ones_like(model.delta_std))  # nothing stored
    assert torch.equal(model.input_std, torch.ones_like(model.input_std))
    model.set_normalizer(obs, act, obs + 0.1 * torch.randn(50, OBS, generator=g))  # -84.6
    assert torch.isfinite(model.nll(obs[None], act[None], nxt[None])).all()


def test_bad_inputs() -> None:
    model = _model(2, hidden=(8,))
    obs = torch.zeros(2, 5, OBS, dtype=torch.float64)
    act = torch.zeros(2, 5, ACT, dtype=torch.float64)
    with pytest.raises(ValueError, match="obs must be"):
        model(obs[:1], act[:1])  # wrong E
    with pytest.raises(ValueError, match="obs must be"):
        model(obs[0], act[0])  # missing the model dimension
    with pytest.raises(ValueError, match="act must have shape"):
        model(obs, act[..., :1])
    with pytest.raises(ValueError, match="next_obs must have shape"):
        model.nll(obs, act, obs[:, :4])
    with pytest.raises(ValueError, match="H\\+1 states"):
        model.rollout_nll(torch.zeros(2, 3, 3, OBS), torch.zeros(2, 3, 3, ACT))
    with pytest.raises(ValueError, match="H\\+1 states"):
        model.rollout_nll(torch.zeros(2, 3, 1, OBS), torch.zeros(2, 3, 0, ACT))
    with pytest.raises(ValueError, match="disagree"):
        model.rollout_nll(torch.zeros(2, 3, 2, OBS), torch.zeros(2, 4, 1, ACT))
    with pytest.raises(ValueError, match="obs_window must be"):
        model.rollout_nll(obs, act)
    # The windows are checked where they enter (the rolled-out states are the model's own).
    windows = [torch.zeros(2, 3, 4, OBS, dtype=torch.float64), torch.zeros(2, 3, 3, ACT)]
    with pytest.raises(ValueError, match="act_window must have the model's dtype"):
        model.rollout_nll(*windows)
    windows[1] = windows[1].double()
    with pytest.raises(ValueError, match=r"obs_window must be \[E=2, K, H\+1, obs_dim=4\]"):
        model.rollout_nll(windows[0][:1], windows[1][:1])
    windows[0][0, 1, 2, 0] = math.nan  # an intermediate state of one window
    with pytest.raises(ValueError, match="obs_window contains NaN or inf"):
        model.rollout_nll(*windows)
    with pytest.raises(ValueError, match="states must be"):
        model.set_normalizer(torch.zeros(3, 5, OBS), torch.zeros(3, 5, ACT), torch.zeros(3, 5, OBS))
    with pytest.raises(ValueError, match="actions must have shape"):
        model.set_normalizer(torch.zeros(5, OBS), torch.zeros(4, ACT), torch.zeros(5, OBS))
    with pytest.raises(ValueError, match="at least one"):
        model.set_normalizer(torch.zeros(0, OBS), torch.zeros(0, ACT), torch.zeros(0, OBS))
    ints = torch.zeros(5, OBS, dtype=torch.int64)
    with pytest.raises(
        ValueError, match=r"states must be a floating-point tensor, got torch\.int64"
    ):
        model.set_normalizer(ints, torch.zeros(5, ACT), ints.double())
    with pytest.raises(ValueError, match="next_states contains NaN or inf"):
        model.set_normalizer(
            torch.zeros(5, OBS), torch.zeros(5, ACT), torch.full((5, OBS), math.inf)
        )
    # Bad values are named where they enter, not as the prediction they would spoil.
    with pytest.raises(ValueError, match="obs contains NaN or inf"):
        model.nll(torch.full_like(obs, math.nan), act, obs)
    with pytest.raises(ValueError, match="next_obs contains NaN or inf"):
        model.nll(obs, act, torch.full_like(obs, math.inf))
    with pytest.raises(ValueError, match=r"act must have the model's dtype torch\.float64"):
        model(obs, act.float())
    with pytest.raises(ValueError, match="activation must be a factory"):
        GaussianDynamicsModel(OBS, ACT, 2, hidden=(8,), activation=torch.nn.Tanh())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hidden width"):
        GaussianDynamicsModel(OBS, ACT, hidden=(100, 0))
    with pytest.raises(ValueError, match="n_models"):
        GaussianDynamicsModel(OBS, ACT, n_models=0)
    with pytest.raises(ValueError, match="min_log_var"):
        GaussianDynamicsModel(OBS, ACT, min_log_var=1.0, max_log_var=0.5)


def test_bounds_are_checked_against_the_dtype_the_model_is_built_in() -> None:
    """-100 is beyond float32's exp range but inside float64's (log of its smallest normal
    number is -708.4): a model built in float64 takes it, and converting that model to float32
    is refused with the model left as it was."""
    model = GaussianDynamicsModel(OBS, ACT, min_log_var=-100.0, dtype=torch.float64)
    assert all(t.dtype == torch.float64 for t in (*model.parameters(), *model.buffers()))
    assert float(model.min_log_var.amin()) == -100.0
    with pytest.raises(ValueError, match=r"reach \[-100, .*torch.float32 holds"):
        model.float()
    assert all(t.dtype == torch.float64 for t in (*model.parameters(), *model.buffers()))


@pytest.mark.parametrize("dtype", [torch.long, "float64"])
def test_a_model_of_a_dtype_that_is_not_floating_point_is_refused(dtype: object) -> None:
    with pytest.raises(ValueError, match=r"dtype must be a floating-point torch.dtype"):
        GaussianDynamicsModel(OBS, ACT, dtype=dtype)  # type: ignore[arg-type]
