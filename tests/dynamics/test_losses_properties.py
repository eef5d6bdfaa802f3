"""Property-based checks of dynamics/losses.py over extreme inputs (hypothesis)."""

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bumarl.dynamics.losses import (
    gaussian_nll,
    idmo_loss,
    mean_loss,
    spmo_loss,
    utopia_shift,
    weighted_meta_objective,
    worst_loss,
)

F64 = torch.float64
values = st.floats(-1e6, 1e6, allow_nan=False)
log_vars = st.floats(-27.6, 27.6)  # variances from about 1e-12 to 1e12 (sigma 1e-6 to 1e6)
unit = st.floats(0.0, 1.0)


@st.composite
def nll_batches(draw):
    n = draw(st.integers(1, 16))
    return torch.tensor(draw(st.lists(values, min_size=n, max_size=n)), dtype=F64)


@settings(max_examples=60, deadline=None)
@given(nll=nll_batches(), alpha=unit, beta=st.floats(0.0, 10.0))
def test_losses_are_finite_and_ordered(nll, alpha, beta):
    l = utopia_shift(nll)  # noqa: E741
    assert bool((l >= 0).all()) and float(l.min()) == 0.0
    lm, lw = mean_loss(l), worst_loss(l)
    assert 0 <= float(lm) <= float(lw) * (1 + 1e-12)
    for loss in (idmo_loss(l, alpha), spmo_loss(l, alpha, beta)):
        assert torch.isfinite(loss).all() and float(loss) >= 0
    # SPMO is bounded by the two objectives it trades (eq. 3.8).
    assert float(spmo_loss(l, alpha, 0.0)) == max(float(lm), alpha * float(lw))
    w = weighted_meta_objective(lm, lw, alpha)
    assert float(lm) - 1e-9 * abs(float(lw)) <= float(w) <= float(lw) * (1 + 1e-12) + 1e-300


@settings(max_examples=60, deadline=None)
@given(
    mean=st.lists(values, min_size=3, max_size=3),
    log_var=st.lists(log_vars, min_size=3, max_size=3),
    target=st.lists(values, min_size=3, max_size=3),
)
def test_gaussian_nll_is_finite_for_extreme_scales(mean, log_var, target):
    t = lambda v: torch.tensor([v], dtype=F64)  # noqa: E731
    out = gaussian_nll(t(mean), t(log_var), t(target))
    assert torch.isfinite(out).all()
    # Never below the density's peak value, which is attained at target == mean.
    assert float(out) >= float(gaussian_nll(t(mean), t(log_var), t(mean))) - 1e-6
