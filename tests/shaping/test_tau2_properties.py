"""Property checks of the DerSimonian-Laird tau^2 (eq. 2.8, SPEC §5 item 3)."""

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bumarl.shaping.functional import random_effects_tau2

F64 = torch.float64


@st.composite
def studies(draw):
    n = draw(st.integers(1, 6))
    v = draw(st.lists(st.floats(1e-12, 1e12), min_size=n, max_size=n))
    y = draw(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=n, max_size=n))
    return torch.tensor([v], dtype=F64), torch.tensor([y], dtype=F64)


@settings(max_examples=80, deadline=None)
@given(studies())
def test_tau2_is_finite_and_non_negative(vy):
    v, y = vy
    tau2 = random_effects_tau2(v, y)
    assert bool(torch.isfinite(tau2).all()) and float(tau2) >= 0.0


def test_tau2_by_hand():
    # w = (1, 1, 1/4), y = (0, 2, 6): y_fe = 2.2222, Q = 8.2222, C = 2.25 - 2.0625/2.25.
    v = torch.tensor([[1.0, 1.0, 4.0]], dtype=F64)
    y = torch.tensor([[0.0, 2.0, 6.0]], dtype=F64)
    w = 1 / v
    y_fe = (w * y).sum() / w.sum()
    q = (w * (y - y_fe) ** 2).sum()
    c = w.sum() - (w**2).sum() / w.sum()
    assert torch.allclose(random_effects_tau2(v, y), ((q - 2) / c).reshape(1))
    assert float(random_effects_tau2(v, torch.zeros_like(y))) == 0.0  # homogeneous: truncated
    assert float(random_effects_tau2(v[:, :1], y[:, :1])) == 0.0  # a single agent
