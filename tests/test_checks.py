import pytest
import torch

from bumarl.checks import all_finite


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_agrees_with_the_elementwise_test(dtype):
    gen = torch.Generator().manual_seed(0)
    for trial in range(200):
        x = torch.randn(7, 5, generator=gen).to(dtype)
        n_bad = trial % 4  # 0 to 3 entries replaced
        for _ in range(n_bad):
            i, j = torch.randint(7, (1,), generator=gen), torch.randint(5, (1,), generator=gen)
            x[i, j] = [float("nan"), float("inf"), float("-inf")][int(torch.randint(3, (1,)))]
        assert all_finite(x) == bool(torch.isfinite(x).all())


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_one_bad_entry_anywhere(bad):
    for k in range(12):
        x = torch.ones(3, 4)
        x.view(-1)[k] = bad
        assert not all_finite(x)


def test_inf_and_minus_inf_together():
    # Their sum is NaN, not finite: still caught.
    assert not all_finite(torch.tensor([float("inf"), float("-inf"), 1.0]))


@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_finite_entries_whose_sum_overflows(dtype):
    big = torch.finfo(dtype).max
    x = torch.tensor([big, big, big], dtype=dtype)
    assert torch.isinf(x.sum())  # the premise: the sum alone would say "not finite"
    assert all_finite(x)


def test_integers_bools_empty_and_complex():
    assert all_finite(torch.arange(5))
    assert all_finite(torch.ones(3, dtype=torch.bool))
    assert all_finite(torch.empty(0, 3))
    assert all_finite(torch.tensor([1 + 2j]))
    assert not all_finite(torch.tensor([complex(float("nan"), 0.0)]))
    assert not all_finite(torch.tensor([complex(0.0, float("inf"))]))


def test_zero_dim_and_non_contiguous():
    assert all_finite(torch.tensor(3.0))
    assert not all_finite(torch.tensor(float("nan")))
    x = torch.ones(4, 6)
    x[1, 0] = float("nan")
    assert not all_finite(x.t())
    assert all_finite(x[2:].t())


def test_a_tensor_that_requires_grad_is_checked_without_a_graph_or_warning(recwarn):
    x = torch.ones(3, requires_grad=True)
    assert all_finite(x * 2)
    assert not [w for w in recwarn if "requires_grad" in str(w.message)]
