import math
import re

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

from bumarl.checks import (
    all_finite,
    check_float_dtype,
    check_number,
    check_positive_ints,
    check_tensors,
)
from bumarl.envs.ball import BallGame
from bumarl.shaping.predictor import PredictorConfig, RewardPredictor
from bumarl.shaping.shaper import RewardShaper, ShaperConfig

BAD = (float("nan"), float("inf"), float("-inf"))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_agrees_with_the_elementwise_test(dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(0)
    for trial in range(200):
        x = torch.randn(7, 5, generator=gen).to(dtype)
        for _ in range(trial % 4):  # 0 to 3 entries replaced
            i, j = torch.randint(7, (1,), generator=gen), torch.randint(5, (1,), generator=gen)
            x[i, j] = BAD[int(torch.randint(3, (1,), generator=gen))]
        assert all_finite(x) == bool(torch.isfinite(x).all())


@pytest.mark.parametrize("bad", BAD)
def test_one_bad_entry_anywhere(bad: float) -> None:
    for k in range(12):
        x = torch.ones(3, 4)
        x.view(-1)[k] = bad
        assert not all_finite(x)


def test_inf_and_minus_inf_together() -> None:
    # Their sum is NaN, not finite: still caught.
    assert not all_finite(torch.tensor([float("inf"), float("-inf"), 1.0]))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_finite_entries_whose_sum_overflows(dtype: torch.dtype) -> None:
    big = torch.finfo(dtype).max
    x = torch.tensor([big, big, big], dtype=dtype)
    assert torch.isinf(x.sum())  # the premise: the sum alone would say "not finite"
    assert all_finite(x)


def test_integers_bools_empty_complex_and_float8() -> None:
    assert all_finite(torch.arange(5))
    assert all_finite(torch.ones(3, dtype=torch.bool))
    assert all_finite(torch.empty(0, 3))
    assert all_finite(torch.tensor([1 + 2j]))
    assert not all_finite(torch.tensor([complex(float("nan"), 0.0)]))
    assert not all_finite(torch.tensor([complex(0.0, float("inf"))]))
    assert all_finite(torch.tensor([1.0, -2.0]).to(torch.float8_e5m2))
    assert not all_finite(torch.tensor([1.0, float("inf")]).to(torch.float8_e5m2))
    assert not all_finite(torch.tensor([1.0, float("nan")]).to(torch.float8_e4m3fn))


def test_zero_dim_and_non_contiguous() -> None:
    assert all_finite(torch.tensor(3.0))
    assert not all_finite(torch.tensor(float("nan")))
    x = torch.ones(4, 6)
    x[1, 0] = float("nan")
    assert not all_finite(x.t())
    assert all_finite(x[2:].t())
    assert not all_finite(x[1:2].expand(5, 6))  # stride 0


class _SumInputs(TorchFunctionMode):
    """Records whether each tensor summed requires grad."""

    def __init__(self) -> None:
        super().__init__()
        self.requires_grad: list[bool] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        if func in (torch.Tensor.sum, torch.sum):
            self.requires_grad.append(bool(args[0].requires_grad))
        return func(*args, **(kwargs or {}))


def test_a_tensor_that_requires_grad_is_summed_outside_any_graph() -> None:
    x = torch.ones(3, requires_grad=True) * 2
    with _SumInputs() as mode:
        assert all_finite(x)
    assert mode.requires_grad == [False]


def test_positive_ints_and_float_dtypes_are_named_when_wrong() -> None:
    check_positive_ints(a=1, b=7, c=np.int64(3))  # a size taken from NumPy is a size
    for bad in (0, -2, 1.0, True, "3", np.int64(0)):
        with pytest.raises(
            ValueError, match=rf"^b must be an int >= 1, got {re.escape(repr(bad))}$"
        ):
            check_positive_ints(a=1, b=bad)
    for dtype in (torch.float32, torch.float64, torch.bfloat16):
        check_float_dtype(dtype)
    for bad in (torch.int64, torch.bool, "float32", None):
        with pytest.raises(ValueError, match=r"dtype must be a floating-point torch\.dtype"):
            check_float_dtype(bad)
    check_float_dtype(torch.float32, "why")
    for narrow in (torch.float16, torch.bfloat16):
        with pytest.raises(ValueError, match=rf"float32 or torch.float64 \(why\), got {narrow}"):
            check_float_dtype(narrow, "why")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_the_shaper_and_predictor_refuse_half_precision(dtype: torch.dtype) -> None:
    """float16 failed at the first step as a "diverged" predictor (the KL's outer quadrature
    node squared overflows it); bfloat16 learned nothing (its SGD steps rounded away)."""
    with pytest.raises(ValueError, match="KL's quadrature overflows"):
        RewardShaper(3, [0], 2, 1, ShaperConfig(), seed=0, dtype=dtype)
    with pytest.raises(ValueError, match="SGD steps round away"):
        RewardPredictor(3, 2, 1, 1, PredictorConfig(), seed=0, dtype=dtype)


def test_the_batched_components_refuse_a_non_float_dtype_and_a_bool_batch_size() -> None:
    with pytest.raises(ValueError, match="dtype must be a floating-point"):
        BallGame(1, dtype=torch.int64)
    with pytest.raises(ValueError, match="batch_size must be an int >= 1, got True"):
        RewardShaper(3, [0], 2, True, ShaperConfig(), seed=0)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("value", "low", "high", "high_open", "message"),
    [
        ("x", 0.0, math.inf, False, r"^a must be a number finite and >= 0, got 'x'$"),
        (True, 0.0, 1.0, False, r"^a must be a number in \[0, 1\], got True$"),
        (torch.tensor(0.5), 0.0, 1.0, False, r"^a must be a number in \[0, 1\]"),
        (math.inf, 0.0, math.inf, False, r"^a must be finite and >= 0, got inf$"),
        (math.nan, 0.0, 1.0, False, r"^a must be in \[0, 1\], got nan$"),
        (1.0, 0.0, 1.0, True, r"^a must be in \[0, 1\), got 1.0$"),
        (-1, 0.0, 1.0, False, r"^a must be in \[0, 1\], got -1$"),
    ],
)
def test_check_number_names_the_range(value, low, high, high_open, message):
    with pytest.raises(ValueError, match=message):
        check_number("a", value, low, high, high_open=high_open)


def test_check_number_takes_numbers_in_range():
    assert check_number("a", np.int64(1), 0.0, 1.0) == 1.0
    assert check_number("a", 0.0, 0.0, 1.0, high_open=True) == 0.0


def test_check_tensors_names_a_non_tensor_and_a_stray_device():
    check_tensors(a=torch.zeros(1), b=None, c=torch.ones(2))
    with pytest.raises(ValueError, match=r"^b must be a torch.Tensor, got list$"):
        check_tensors(a=torch.zeros(1), b=[0.0])
    with pytest.raises(ValueError, match=r"^b must be on a's device meta, got cpu$"):
        check_tensors(a=torch.zeros(1, device="meta"), b=torch.zeros(1))
