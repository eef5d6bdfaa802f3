"""Losses of eq. 3.5-3.8 and meta-objectives of eq. 3.17-3.18 on hand-computed batches."""

from __future__ import annotations

import math

import pytest
import torch

from bumarl.dynamics.losses import (
    gaussian_nll,
    idmo_loss,
    longterm_meta_objective,
    mean_loss,
    spmo_loss,
    training_loss,
    utopia_shift,
    weighted_meta_objective,
    worst_loss,
)

L = torch.tensor([[0.0, 1.0, 2.0, 5.0]], dtype=torch.float64)  # mean 2, worst 5


def test_utopia_shift_subtracts_the_detached_minimum() -> None:
    nll = torch.tensor([[3.0, 1.0, 2.0], [-1.0, 4.0, 0.0]], requires_grad=True)
    shifted = utopia_shift(nll)
    torch.testing.assert_close(shifted, torch.tensor([[2.0, 0.0, 1.0], [0.0, 5.0, 1.0]]))
    shifted.sum().backward()
    # u is a constant: each NLL gets gradient 1, the minimiser included.
    assert nll.grad is not None
    torch.testing.assert_close(nll.grad, torch.ones(2, 3))


def test_utopia_shift_keeps_a_row_of_infinite_nlls_infinite() -> None:
    nll = torch.tensor([[math.inf, math.inf], [2.0, math.inf]])
    assert utopia_shift(nll).tolist() == [[math.inf, math.inf], [0.0, math.inf]]


def test_mean_worst_idmo() -> None:
    assert mean_loss(L).item() == 2.0
    assert worst_loss(L).item() == 5.0
    assert idmo_loss(L, 0.0).item() == 2.0
    assert idmo_loss(L, 0.5).item() == 2.0 + 0.5 * 5.0
    assert idmo_loss(L, 1.0).item() == 7.0


def test_spmo_max_switches_sides() -> None:
    # alpha = 0.5: max(2, 2.5) = 2.5 (worst side); + 0.1 * (2 + 2.5).
    assert spmo_loss(L, 0.5, 0.1).item() == pytest.approx(2.5 + 0.45)
    # alpha = 0.2: max(2, 1.0) = 2 (mean side); + 0.1 * (2 + 1).
    assert spmo_loss(L, 0.2, 0.1).item() == pytest.approx(2.0 + 0.3)

    # With beta = 0 the gradient flows through the winning side only.
    l_worst_side = L.clone().requires_grad_(True)
    spmo_loss(l_worst_side, 0.5, 0.0).sum().backward()
    assert l_worst_side.grad is not None
    torch.testing.assert_close(
        l_worst_side.grad, torch.tensor([[0.0, 0.0, 0.0, 0.5]], dtype=torch.float64)
    )
    l_mean_side = L.clone().requires_grad_(True)
    spmo_loss(l_mean_side, 0.2, 0.0).sum().backward()
    assert l_mean_side.grad is not None
    torch.testing.assert_close(l_mean_side.grad, torch.full((1, 4), 0.25, dtype=torch.float64))


def test_spmo_at_alpha_one_equals_idmo_up_to_scale() -> None:
    # alpha = 1: the max is always L_worst, so SPMO = L_worst + beta * IDMO (§3.4.2.2).
    torch.testing.assert_close(spmo_loss(L, 1.0, 0.1), 5.0 + 0.1 * idmo_loss(L, 1.0))


def test_per_model_alpha_tensor() -> None:
    losses = torch.tensor([[0.0, 1.0, 2.0, 5.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 4.0]])
    alpha = torch.tensor([0.5, 1.0, 0.1])
    torch.testing.assert_close(idmo_loss(losses, alpha), torch.tensor([4.5, 2.0, 1.4]))
    # max(2, 2.5), max(1, 1), max(1, 0.4); beta = 0.
    torch.testing.assert_close(spmo_loss(losses, alpha, 0.0), torch.tensor([2.5, 1.0, 1.0]))
    # Models x batches x samples, alpha per model broadcast over its batches.
    l3 = losses.unsqueeze(1).expand(3, 2, 4)
    torch.testing.assert_close(
        idmo_loss(l3, alpha.view(3, 1)), torch.tensor([4.5, 2.0, 1.4]).view(3, 1).expand(3, 2)
    )


def test_gaussian_nll_matches_torch_normal() -> None:
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    log_var = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    target = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    expected = -torch.distributions.Normal(mean, torch.exp(0.5 * log_var)).log_prob(target).sum(-1)
    torch.testing.assert_close(gaussian_nll(mean, log_var, target), expected)
    # Hand value: standard normal at its mean, 2 dims -> 2 * 0.5 * log(2 pi).
    zero = torch.zeros(1, 2, dtype=torch.float64)
    assert gaussian_nll(zero, zero, zero).item() == pytest.approx(math.log(2 * math.pi))


def test_meta_objectives() -> None:
    assert weighted_meta_objective(2.0, 10.0, 0.25) == pytest.approx(0.75 * 2.0 + 0.25 * 10.0)
    torch.testing.assert_close(
        weighted_meta_objective(torch.tensor([2.0, 1.0]), torch.tensor([10.0, 3.0]), 1.0),
        torch.tensor([10.0, 3.0]),
    )
    # A statistic weighted by 0 adds nothing, even an overflowed one (0 * inf would be NaN).
    assert weighted_meta_objective(math.inf, math.inf, 0.0) == math.inf
    assert weighted_meta_objective(1.0, math.inf, 0.0) == 1.0
    assert weighted_meta_objective(math.inf, 2.0, 1.0) == 2.0
    got = weighted_meta_objective(
        torch.tensor([1.0, math.inf, 3.0]),
        torch.tensor([math.inf, 2.0, 5.0]),
        torch.tensor([0.0, 1.0, 0.5]),
    )
    assert torch.equal(got, torch.tensor([1.0, 2.0, 4.0]))
    got = weighted_meta_objective(torch.tensor([1.0]), torch.tensor([math.inf]), 0.0)
    assert torch.equal(got, torch.tensor([1.0]))
    # eq. 3.18: the mean NLL over the windows, not shifted by their minimum.
    assert longterm_meta_objective(torch.tensor([3.0, 1.0, 2.0])).item() == pytest.approx(2.0)
    # A model worse on every window scores worse, however flat its NLLs (with the per-model
    # utopia shift (10, 10.5, 11) would score 0.5 and beat (0, 1, 2) at 1).
    scores = longterm_meta_objective(torch.tensor([[0.0, 1.0, 2.0], [10.0, 10.5, 11.0]]))
    torch.testing.assert_close(scores, torch.tensor([1.0, 10.5]))
    with pytest.raises(ValueError, match="window_nll must have a non-empty last"):
        longterm_meta_objective(torch.zeros(2, 0))


@pytest.mark.parametrize("alpha", [-0.1, 1.5, math.nan])
def test_alpha_out_of_range(alpha: float) -> None:
    with pytest.raises(ValueError, match="alpha"):
        idmo_loss(L, alpha)
    with pytest.raises(ValueError, match="alpha"):
        spmo_loss(L, torch.tensor([alpha], dtype=torch.float64), 0.1)


def test_bad_inputs_name_the_argument() -> None:
    nan_l = torch.tensor([[0.0, math.nan]])
    for fn in (utopia_shift, mean_loss, worst_loss, longterm_meta_objective):
        with pytest.raises(ValueError, match="contains NaN"):
            fn(nan_l)
    with pytest.raises(ValueError, match="l contains NaN"):
        idmo_loss(nan_l, 0.5)
    with pytest.raises(ValueError, match="contains NaN or -inf"):
        utopia_shift(torch.tensor([[1.0, -math.inf]]))
    # +inf is an NLL that overflowed: the worst score, which passes (the trainer reports it).
    assert utopia_shift(torch.tensor([[1.0, math.inf]]))[0, 1] == math.inf
    assert longterm_meta_objective(torch.tensor([[1.0, math.inf]]))[0] == math.inf
    with pytest.raises(ValueError, match="l_mean is NaN or -inf"):
        weighted_meta_objective(-math.inf, 1.0, 0.5)
    for beta in (-1.0, math.nan, math.inf, torch.tensor(0.1), True):
        with pytest.raises(ValueError, match="beta must be a finite number >= 0"):
            spmo_loss(L, 0.5, beta)
    with pytest.raises(ValueError, match="alpha of shape"):
        idmo_loss(L, torch.tensor([0.1, 0.2, 0.3]))  # leading shape of L is (1,)
    with pytest.raises(ValueError, match="alpha of shape"):
        idmo_loss(L, torch.full((2, 1), 0.5, dtype=torch.float64))  # would enlarge it
    with pytest.raises(ValueError, match="last"):
        mean_loss(torch.zeros(2, 0))
    x = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="log_var contains NaN"):
        gaussian_nll(x, torch.full((2, 3), math.nan), x)
    with pytest.raises(ValueError, match="same shape"):
        gaussian_nll(x, x, torch.zeros(2, 4))
    with pytest.raises(ValueError, match="w_wm"):
        weighted_meta_objective(1.0, 2.0, 1.2)
    with pytest.raises(ValueError, match="l_worst is NaN"):
        weighted_meta_objective(1.0, math.nan, 0.5)
    with pytest.raises(ValueError, match="l_mean contains NaN"):
        weighted_meta_objective(torch.tensor(math.nan), 1.0, 0.5)


def test_training_loss_equals_the_checked_functions() -> None:
    g = torch.Generator().manual_seed(0)
    nll = torch.randn(3, 7, generator=g, dtype=torch.float64)
    alpha = torch.tensor([0.0, 0.3, 1.0], dtype=torch.float64)
    l = utopia_shift(nll)  # noqa: E741
    expected = {
        "mean": mean_loss(l),
        "worst": worst_loss(l),
        "idmo": idmo_loss(l, alpha),
        "spmo": spmo_loss(l, alpha, 0.1),
    }
    for name, want in expected.items():
        loss, shifted = training_loss(name, nll, alpha, 0.1)
        torch.testing.assert_close(loss, want, rtol=0, atol=0)
        torch.testing.assert_close(shifted, l, rtol=0, atol=0)
    with pytest.raises(ValueError, match="loss must be mean, worst, idmo or spmo"):
        training_loss("median", nll, alpha, 0.1)
