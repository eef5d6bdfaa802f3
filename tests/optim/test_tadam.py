"""t-Adam (SPEC §3): the Adam limit, two hand-worked steps, batched slices, state, validation."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import pytest
import torch

from bumarl.optim.tadam import TAdam

SHAPES = [(), (3,), (4, 5), (2, 3, 4)]


def _params(seed: int) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(s, generator=g, dtype=torch.float64)) for s in SHAPES]


def _grads(step: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(1000 + step)
    # Varying scales so that v differs from element to element.
    return [torch.randn(s, generator=g, dtype=torch.float64) * (1 + step) for s in SHAPES]


@pytest.mark.parametrize("weight_decay", [0.0, 0.1])
def test_infinite_dof_is_exactly_adam(weight_decay: float) -> None:
    ours, ref = _params(0), _params(0)
    opt = TAdam(ours, lr=0.01, betas=(0.8, 0.99), k_dof=math.inf, weight_decay=weight_decay)
    adam = torch.optim.Adam(ref, lr=0.01, betas=(0.8, 0.99), weight_decay=weight_decay)
    for step in range(8):
        for p, q, grad in zip(ours, ref, _grads(step), strict=True):
            p.grad, q.grad = grad.clone(), grad.clone()
        opt.step()
        adam.step()
        for p, q in zip(ours, ref, strict=True):
            torch.testing.assert_close(p, q, rtol=0.0, atol=1e-15)


def test_two_hand_worked_steps_with_an_outlier() -> None:
    # d = 2, k_dof = 1 -> nu = 2, d + nu = 4; beta1 = 0.9 -> W0 = 9, 2 - 1/beta1 = 8/9.
    lr, beta1, beta2, eps = 0.1, 0.9, 0.999, 0.01
    p = torch.nn.Parameter(torch.tensor([1.0, -1.0], dtype=torch.float64))
    opt = TAdam([p], lr=lr, betas=(beta1, beta2), eps=eps, k_dof=1.0)

    # Step 1: g1 = (0.1, -0.1), m0 = v0 = 0.
    # sum (g - m0)^2 / (v0 + eps) = 2 * 0.01 / 0.01 = 2  ->  w1 = 4 / (2 + 2) = 1.
    # m1 = 9/10 * 0 + 1/10 * g1 = (0.01, -0.01);  W1 = 8/9 * 9 + 1 = 9.
    # v1 = 0.001 * g1^2 = (1e-5, 1e-5).
    # step: m_hat = m1 / 0.1 = (0.1, -0.1); v_hat = v1 / 0.001 = (0.01, 0.01); sqrt = 0.1.
    # p1 = p0 - 0.1 * 0.1 / (0.1 + 0.01) = p0 -+ 0.01 / 0.11.
    p.grad = torch.tensor([0.1, -0.1], dtype=torch.float64)
    opt.step()
    p1 = [1.0 - 0.01 / 0.11, -1.0 + 0.01 / 0.11]
    torch.testing.assert_close(p.detach(), torch.tensor(p1, dtype=torch.float64))

    # Step 2: outlier g2 = (1.01, -1.01), so g2 - m1 = (1, -1).
    # sum = 2 * 1 / (1e-5 + 0.01) = 2 / 0.01001  ->  w2 = 4 / (2 + 2 / 0.01001).
    p.grad = torch.tensor([1.01, -1.01], dtype=torch.float64)
    opt.step()
    w2 = 4.0 / (2.0 + 2.0 / 0.01001)
    assert 0.0197 < w2 < 0.0199  # the outlier gets ~2 % of an inlier's weight
    m2 = 0.01 + w2 / (9.0 + w2) * 1.0  # first element; the second is its negative
    v2 = 0.999 * 1e-5 + 0.001 * 1.01**2
    m_hat = m2 / (1.0 - 0.9**2)
    v_hat = v2 / (1.0 - 0.999**2)
    delta = lr * m_hat / (math.sqrt(v_hat) + eps)
    p2 = [p1[0] - delta, p1[1] + delta]
    torch.testing.assert_close(p.detach(), torch.tensor(p2, dtype=torch.float64))
    # Adam would have moved m by (1 - beta1) * (g2 - m1) = 0.1: t-Adam moves it ~50x less.
    assert m2 - 0.01 < 0.1 / 40
    assert opt.state[p]["weight_sum"].item() == pytest.approx(8.0 / 9.0 * 9.0 + w2)


def test_batched_slices_step_like_separate_tensors() -> None:
    batched = torch.nn.Parameter(torch.zeros(3, 2, 4, dtype=torch.float64))
    separate = [torch.nn.Parameter(torch.zeros(2, 4, dtype=torch.float64)) for _ in range(3)]
    opt_b = TAdam([batched], lr=0.05, k_dof=1.0, n_batch_dims=1)
    opt_s = TAdam(separate, lr=0.05, k_dof=1.0)
    g = torch.Generator().manual_seed(3)
    for step in range(6):
        # A different scale per slice: a shared t-weight would couple the slices.
        grad = torch.randn(3, 2, 4, generator=g, dtype=torch.float64)
        grad = grad * torch.tensor([0.1, 1.0, 10.0], dtype=torch.float64).view(3, 1, 1)
        if step == 4:
            grad[1] += 50.0  # an outlier in one slice only
        batched.grad = grad.clone()
        for i, p in enumerate(separate):
            p.grad = grad[i].clone()
        opt_b.step()
        opt_s.step()
    torch.testing.assert_close(batched.detach(), torch.stack([p.detach() for p in separate]))
    assert opt_b.state[batched]["weight_sum"].shape == (3, 1, 1)


def _run(opt: TAdam, params: list[torch.nn.Parameter], steps: range) -> None:
    """Steps of ``opt`` on the gradients ``_grads(step)`` of each step."""
    for step in steps:
        for p, grad in zip(params, _grads(step), strict=True):
            p.grad = grad.clone()
        opt.step()


def test_state_dict_round_trip() -> None:
    params = _params(1)
    opt = TAdam(params, lr=0.01)
    _run(opt, params, range(3))
    saved_params = [p.detach().clone() for p in params]
    # state_dict() holds references to the live state tensors.
    saved_state = copy.deepcopy(opt.state_dict())

    _run(opt, params, range(3, 6))

    restored = [torch.nn.Parameter(p.clone()) for p in saved_params]
    opt2 = TAdam(restored, lr=0.01)
    opt2.load_state_dict(saved_state)
    _run(opt2, restored, range(3, 6))
    for p, q in zip(params, restored, strict=True):
        torch.testing.assert_close(p, q, rtol=0.0, atol=0.0)


def test_finite_dof_keeps_w_finite_on_first_step() -> None:
    p = torch.nn.Parameter(torch.ones(5))
    opt = TAdam([p], lr=0.1)
    p.grad = torch.full((5,), 3.0)
    opt.step()
    assert torch.isfinite(p).all()
    assert torch.isfinite(opt.state[p]["weight_sum"]).all()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"lr": -1e-3}, "lr"),
        ({"lr": math.nan}, "lr"),
        ({"betas": (0.0, 0.999)}, r"betas\[0\]"),
        ({"betas": (1.0, 0.999)}, r"betas\[0\]"),
        ({"betas": (0.4, 0.999)}, r"betas\[0\] must be in \[0\.5, 1\) with a finite k_dof"),
        ({"betas": (0.9, 1.0)}, r"betas\[1\]"),
        ({"betas": (0.9, -0.1)}, r"betas\[1\]"),
        ({"eps": 0.0}, "eps"),
        ({"k_dof": 0.0}, "k_dof"),
        ({"k_dof": math.nan}, "k_dof"),
        ({"weight_decay": -0.1}, "weight_decay"),
        ({"n_batch_dims": -1}, "n_batch_dims"),
        ({"n_batch_dims": 2}, "n_batch_dims"),  # exceeds the 1-d parameter below
    ],
)
def test_bad_arguments_name_the_argument(kwargs: dict[str, object], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        TAdam([torch.nn.Parameter(torch.zeros(3))], **kwargs)  # type: ignore[arg-type]


def test_a_small_beta1_is_refused_only_where_the_w_recursion_runs() -> None:
    """2 - 1/beta1 < 0 below beta1 = 0.5 (W alternates in sign); Adam has no W recursion."""
    p = torch.nn.Parameter(torch.zeros(3))
    TAdam([p], betas=(0.4, 0.999), k_dof=math.inf)
    TAdam([p], betas=(0.5, 0.999))  # the factor is 0: W = w, still a weight in [0, 1]
    with pytest.raises(ValueError, match="k_dof must be > 0"):  # named before beta1 reads it
        TAdam([p], betas=(0.4, 0.999), k_dof=math.nan)


def test_a_numpy_integer_n_batch_dims_steps_as_the_int() -> None:
    start = torch.randn(3, 2, 4, generator=torch.Generator().manual_seed(0))
    params = [torch.nn.Parameter(start.clone()) for _ in range(2)]
    opts = [
        TAdam([q], lr=0.05, n_batch_dims=k) for q, k in zip(params, (1, np.int64(1)), strict=True)
    ]
    assert type(opts[1].param_groups[0]["n_batch_dims"]) is int
    for step in range(3):
        for q in params:
            q.grad = torch.full_like(q, float(step + 1))
        for opt in opts:
            opt.step()
    assert torch.equal(params[0], params[1])
    for bad in (1.0, True, "1", np.int64(-1)):
        with pytest.raises(ValueError, match="n_batch_dims must be an int >= 0"):
            TAdam([torch.nn.Parameter(start.clone())], n_batch_dims=bad)  # type: ignore[arg-type]


def test_bad_group_override_is_rejected() -> None:
    with pytest.raises(ValueError, match="k_dof"):
        TAdam([{"params": [torch.nn.Parameter(torch.zeros(3))], "k_dof": -1.0}])


@pytest.mark.parametrize(
    ("group", "match"),
    [
        ({"lr": -1.0}, "lr must be >= 0"),
        ({"n_batch_dims": 2}, "n_batch_dims=2 exceeds"),
        ({"params_dtype": torch.complex64}, "complex parameters"),
    ],
)
def test_a_rejected_group_is_not_added(group: dict[str, object], match: str) -> None:
    opt = TAdam([torch.nn.Parameter(torch.zeros(3))])
    dtype = group.pop("params_dtype", torch.float32)
    q = torch.nn.Parameter(torch.ones(3, dtype=dtype))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=match):
        opt.add_param_group({"params": [q], **group})
    assert len(opt.param_groups) == 1
    q.grad = torch.ones_like(q)
    opt.step()
    torch.testing.assert_close(q.detach(), torch.ones(3, dtype=dtype))  # not stepped


def test_fused_step_takes_a_new_learning_rate_without_recompiling() -> None:
    """A scheduler's new lr is data for the compiled step: no recompilation (which torch is
    told to refuse here; a refusal would surface as the fallback warning), the same steps as
    the eager optimiser's."""
    g = torch.Generator().manual_seed(2)
    start = torch.randn(4, 3, generator=g, dtype=torch.float64)
    eager, fused = torch.nn.Parameter(start.clone()), torch.nn.Parameter(start.clone())
    opt_e, opt_f = TAdam([eager], lr=0.1), TAdam([fused], lr=0.1, fused=True)
    sched_e = torch.optim.lr_scheduler.ExponentialLR(opt_e, 0.5)
    sched_f = torch.optim.lr_scheduler.ExponentialLR(opt_f, 0.5)
    for step in range(6):
        grad = torch.randn(4, 3, generator=g, dtype=torch.float64)
        eager.grad, fused.grad = grad, grad.clone()
        opt_e.step()
        if step == 0:
            opt_f.step()  # compiles
        else:
            with (
                torch._dynamo.config.patch(error_on_recompile=True),
                warnings.catch_warnings(),
            ):
                warnings.simplefilter("error", RuntimeWarning)
                opt_f.step()
        sched_e.step()
        sched_f.step()
    torch.testing.assert_close(fused, eager, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(
    ("k_dof", "weight_decay", "n_batch_dims"),
    [(1.0, 0.0, 0), (math.inf, 0.1, 0), (0.5, 0.0, 1)],
)
def test_fused_step_equals_eager_step(k_dof: float, weight_decay: float, n_batch_dims: int) -> None:
    # With n_batch_dims = 1 a parameter of shape [E] is E one-entry models.
    shapes = SHAPES if n_batch_dims == 0 else [(3,), (3, 4), (3, 2, 5)]
    g = torch.Generator().manual_seed(5)
    start = [torch.randn(s, generator=g, dtype=torch.float64) for s in shapes]
    eager = [torch.nn.Parameter(t.clone()) for t in start]
    fused = [torch.nn.Parameter(t.clone()) for t in start]
    kw = {"lr": 0.05, "k_dof": k_dof, "weight_decay": weight_decay, "n_batch_dims": n_batch_dims}
    opt_e, opt_f = TAdam(eager, **kw), TAdam(fused, fused=True, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager fails the test
        for step in range(12):
            for p, q in zip(eager, fused, strict=True):
                grad = torch.randn(p.shape, generator=g, dtype=torch.float64) * (1 + step)
                grad.view(-1)[:1] *= 50.0 if step == 6 else 1.0  # an outlier step
                p.grad, q.grad = grad, grad.clone()
            opt_e.step()
            opt_f.step()
    for p, q in zip(eager, fused, strict=True):
        torch.testing.assert_close(q, p, rtol=1e-12, atol=1e-14)
    for p, q in zip(eager, fused, strict=True):
        for key in ("exp_avg", "exp_avg_sq", "weight_sum"):
            torch.testing.assert_close(opt_f.state[q][key], opt_e.state[p][key], rtol=1e-12, atol=0)


@pytest.mark.parametrize("fused", [False, True])
def test_a_vector_of_batched_scalars_steps_as_separate_models(fused: bool) -> None:
    # [E] with n_batch_dims = 1: every entry has its own t-weight and W.
    g = torch.Generator().manual_seed(9)
    start = torch.randn(4, generator=g, dtype=torch.float64)
    batched = torch.nn.Parameter(start.clone())
    separate = [torch.nn.Parameter(x.clone()) for x in start]
    opt_b = TAdam([batched], lr=0.05, n_batch_dims=1, fused=fused)
    opt_s = TAdam(separate, lr=0.05)
    for step in range(6):
        grad = torch.randn(4, generator=g, dtype=torch.float64) * (1 + 5 * (step == 3))
        batched.grad = grad.clone()
        for p, x in zip(separate, grad, strict=True):
            p.grad = x.clone()
        opt_b.step()
        opt_s.step()
    torch.testing.assert_close(batched.detach(), torch.stack([p.detach() for p in separate]))
    w_sums = opt_b.state[batched]["weight_sum"]
    torch.testing.assert_close(
        w_sums, torch.stack([opt_s.state[p]["weight_sum"] for p in separate])
    )
    assert len(set(w_sums.tolist())) > 1  # the models' weights differ: nothing was pooled


@pytest.mark.parametrize("resume_fused", [False, True])
def test_fused_state_resumes_in_either_mode(resume_fused: bool) -> None:
    params = _params(2)
    opt = TAdam(params, lr=0.01, fused=True)
    _run(opt, params, range(4))
    saved_params = [p.detach().clone() for p in params]
    saved_state = copy.deepcopy(opt.state_dict())
    _run(opt, params, range(4, 8))

    restored = [torch.nn.Parameter(p) for p in saved_params]
    opt2 = TAdam(restored, lr=0.01, fused=resume_fused)
    opt2.load_state_dict(saved_state)
    _run(opt2, restored, range(4, 8))
    for p, q in zip(params, restored, strict=True):
        if resume_fused:
            torch.testing.assert_close(q, p, rtol=0.0, atol=0.0)
        else:
            torch.testing.assert_close(q, p, rtol=1e-12, atol=1e-14)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_fused_step_reads_nothing_back_from_the_gpu() -> None:
    params = [torch.nn.Parameter(torch.randn(3, 4, 5, device="cuda")) for _ in range(2)]
    opt = TAdam(params, lr=0.01, n_batch_dims=1, fused=True)
    for p in params:
        p.grad = torch.randn_like(p)
    opt.step()  # creates the state and compiles
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(3):
            opt.step()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert all(opt.state[p]["step"].device.type == "cuda" for p in params)


def test_dof_beyond_the_dtype_range_is_adam() -> None:
    """nu = k_dof * d beyond float64's largest number would make w = inf / inf; the step is
    then Adam's, as the limit says (w = 1 to the dtype's precision)."""
    ours, ref = _params(0), _params(0)
    opt = TAdam(ours, lr=0.01, betas=(0.8, 0.99), k_dof=1e307)  # nu > 1.8e308 for d >= 20
    adam = torch.optim.Adam(ref, lr=0.01, betas=(0.8, 0.99))
    for step in range(5):
        for p, q, grad in zip(ours, ref, _grads(step), strict=True):
            p.grad, q.grad = grad.clone(), grad.clone()
        opt.step()
        adam.step()
    for p, q, shape in zip(ours, ref, SHAPES, strict=True):
        assert bool(torch.isfinite(p).all())
        if math.prod(shape) >= 20:
            torch.testing.assert_close(p, q, rtol=0.0, atol=1e-15)
