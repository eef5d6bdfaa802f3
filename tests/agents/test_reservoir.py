"""Checks of :class:`bumarl.agents.reservoir.EchoStateNetwork` (SPEC §3, dissertation §2.5.1).

The recurrent weights are checked with ``torch.linalg.eigvals`` and by counting non-zeros; one
step is recomputed by hand in column-vector form ``tanh(W h + W_in u + b)`` for every group;
the echo-state property is checked by starting two copies from different states.
"""

from __future__ import annotations

import copy

import pytest
import torch

from bumarl.agents.reservoir import (
    EchoStateNetwork,
    ReservoirConfig,
    block_diagonal_csr,
    draw_weights,
)

F64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def make(
    n_inputs: int = 3,
    n_groups: int = 2,
    batch_size: int = 4,
    seed: int = 0,
    dtype: torch.dtype = F64,
    **cfg: float,
) -> EchoStateNetwork:
    config = ReservoirConfig(**{"n_res": 30, **cfg})
    return EchoStateNetwork(n_inputs, n_groups, batch_size, config, seed=seed, dtype=dtype)


def recurrent_matrices(esn: EchoStateNetwork) -> torch.Tensor:
    """``W [G, n, n]`` in column-vector form (the module stores its transpose)."""
    return esn.w_rec.transpose(1, 2)


@pytest.mark.parametrize("radius", [0.5, 0.9, 0.95, 0.99])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_spectral_radius_equals_the_configured_value(radius: float, dtype: torch.dtype) -> None:
    esn = make(n_groups=3, dtype=dtype, spectral_radius=radius, n_res=40)
    eig = torch.linalg.eigvals(recurrent_matrices(esn).to(F64)).abs().amax(-1)
    tol = 1e-10 if dtype == F64 else 1e-5
    torch.testing.assert_close(eig, torch.full((3,), radius, dtype=F64), atol=tol, rtol=0)


@pytest.mark.parametrize("density", [0.05, 0.1, 0.3, 1.0])
def test_density_is_roughly_as_configured(density: float) -> None:
    n = 50
    esn = make(n_groups=4, density=density, n_res=n)
    frac = (esn.w_rec != 0).to(F64).mean((1, 2))
    # Binomial std of one group's fraction: sqrt(d (1 - d) / n^2) <= 0.01; allow 4 of them.
    assert torch.all((frac - density).abs() < 0.04), frac
    # Input weights and biases are dense; the recurrent weights take both signs.
    assert bool((esn.w_in != 0).all()) and bool((esn.bias != 0).all())
    assert bool((esn.w_rec < 0).any()) and bool((esn.w_rec > 0).any())


def test_input_and_bias_scales_bound_the_weights() -> None:
    """U(-s, s): within the bound, reaching near both of its ends."""
    esn = make(input_scale=0.3, bias_scale=0.05, n_res=50)
    for w, s in ((esn.w_in, 0.3), (esn.bias, 0.05)):
        assert float(w.abs().max()) <= s
        assert float(w.max()) > 0.6 * s and float(w.min()) < -0.6 * s


def test_state_starts_at_zero_and_reset_zeroes_it() -> None:
    esn = make()
    assert esn.state.shape == (4, 2, 30)
    assert bool((esn.state == 0).all())
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        esn.step(torch.randn(4, 2, 3, generator=g, dtype=F64))
    assert float(esn.state.abs().max()) > 0
    esn.reset()
    assert bool((esn.state == 0).all())
    # After a reset the reservoir behaves exactly like a fresh one.
    fresh = make()
    u = torch.randn(4, 2, 3, generator=g, dtype=F64)
    torch.testing.assert_close(esn.step(u), fresh.step(u), rtol=0, atol=0)


def test_echo_state_property_forgets_the_initial_state() -> None:
    esn = make(n_groups=2, batch_size=2, n_res=50, spectral_radius=0.9)
    g = torch.Generator().manual_seed(1)
    h0 = torch.rand(2, 2, 50, generator=g, dtype=F64) * 2 - 1  # [G, B, n]
    h0[:, 1] = -h0[:, 0]  # trial 1 starts from the opposite state of trial 0
    esn.load_state_dict({"h": h0})
    first_gap = None
    for _ in range(150):
        # The same input for both trials, so only their initial states differ.
        u = torch.randn(1, 2, 3, generator=g, dtype=F64).expand(2, 2, 3)
        s = esn.step(u)
        gap = float((s[0] - s[1]).abs().max())
        first_gap = gap if first_gap is None else first_gap
    assert first_gap > 0.1
    assert gap < 1e-8


@pytest.mark.parametrize("leak", [1.0, 0.3])
def test_step_equals_a_hand_written_update(leak: float) -> None:
    b, gr, k, n = 3, 2, 4, 20
    esn = make(n_inputs=k, n_groups=gr, batch_size=b, n_res=n, leak=leak)
    # W from the draw itself (its W^T transposed), not from the reservoir's sparse form.
    w_draw = draw_weights(k, gr, ReservoirConfig(n_res=n, leak=leak), 0)[0].transpose(1, 2)
    gen = torch.Generator().manual_seed(2)
    h = torch.zeros(b, gr, n, dtype=F64)
    for _ in range(4):
        u = torch.randn(b, gr, k, generator=gen, dtype=F64)
        out = esn.step(u)
        for g in range(gr):
            w = w_draw[g]  # [n, n]
            w_in = esn.w_in[g].T  # [n, k]
            bias = esn.bias[g, 0]  # [n]
            for t in range(b):
                new = torch.tanh(w @ h[t, g] + w_in @ u[t, g] + bias)
                h[t, g] = (1 - leak) * h[t, g] + leak * new
        torch.testing.assert_close(out, h, rtol=0, atol=1e-12)


def test_trials_share_the_weights_and_are_independent() -> None:
    """A batch of B trials equals B single-trial reservoirs of the same seed, stacked."""
    big = make(batch_size=5, seed=3)
    singles = [make(batch_size=1, seed=3) for _ in range(5)]
    gen = torch.Generator().manual_seed(4)
    for _ in range(6):
        u = torch.randn(5, 2, 3, generator=gen, dtype=F64)
        out = big.step(u)
        ref = torch.cat([s.step(u[i : i + 1]) for i, s in enumerate(singles)])
        torch.testing.assert_close(out, ref, rtol=0, atol=1e-14)


def test_seeds_pick_the_weights() -> None:
    a, b, c = make(seed=7), make(seed=7), make(seed=8)
    for name in ("w_rec", "w_in", "bias"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
        assert not torch.equal(getattr(a, name), getattr(c, name)), name
    # Groups within one reservoir have their own draws.
    assert not torch.equal(a.w_rec[0], a.w_rec[1])
    # The draw does not depend on the batch size.
    assert torch.equal(make(seed=7, batch_size=1).w_rec, a.w_rec)


def test_dtype_and_n_features() -> None:
    esn = make(dtype=torch.float32, n_res=12)
    assert esn.n_features == 12
    assert esn.step(torch.zeros(4, 2, 3)).dtype == torch.float32


@pytest.mark.parametrize(
    "shape", [(4, 2), (3, 2, 3), (4, 1, 3), (4, 2, 2), (4, 2, 3, 1), (2, 4, 3)]
)
def test_step_rejects_bad_shapes(shape: tuple[int, ...]) -> None:
    esn = make()
    with pytest.raises(ValueError, match="u must have shape"):
        esn.step(torch.zeros(shape, dtype=F64))


@pytest.mark.parametrize(
    ("args", "name"),
    [
        ((0, 1, 1), "n_inputs"),
        ((1, 0, 1), "n_groups"),
        ((1, 1, 0), "batch_size"),
        ((1.5, 1, 1), "n_inputs"),  # not truncated to 1
        ((1, True, 1), "n_groups"),  # a bool is not a size
    ],
)
def test_constructor_rejects_sizes_that_are_not_positive_ints(args: tuple, name: str) -> None:
    with pytest.raises(ValueError, match=rf"{name} must be an int >= 1"):
        EchoStateNetwork(*args, config=ReservoirConfig(n_res=4), seed=0)


def test_state_dict_round_trip() -> None:
    esn = make()
    gen = torch.Generator().manual_seed(5)
    for _ in range(3):
        esn.step(torch.randn(4, 2, 3, generator=gen, dtype=F64))
    saved = esn.state_dict()
    u = torch.randn(4, 2, 3, generator=gen, dtype=F64)
    expected = esn.step(u).clone()
    esn.reset()
    esn.load_state_dict(saved)
    torch.testing.assert_close(esn.step(u), expected, rtol=0, atol=0)


def test_a_returned_state_is_not_changed_by_later_steps() -> None:
    """The readouts read the previous step's features after the next step."""
    esn = EchoStateNetwork(3, 2, 4, ReservoirConfig(n_res=30), seed=0)
    u = torch.randn(4, 2, 3, generator=torch.Generator().manual_seed(0))
    first = esn.step(u)
    kept = first.clone()
    second = esn.step(-u)
    esn.step(u)
    assert torch.equal(first, kept)
    assert not torch.equal(second, kept)


# -- the sparse recurrent product ---------------------------------------------------------------
def test_block_diagonal_csr_equals_torch_block_diag() -> None:
    g = torch.Generator().manual_seed(6)
    w = torch.randn(3, 5, 4, generator=g, dtype=F64)
    w = w * (torch.rand(3, 5, 4, generator=g) < 0.4)
    w[1] = 0.0  # a group without connections
    w[2, 3] = 0.0  # and a row without
    got = block_diagonal_csr(w)
    assert got.layout == torch.sparse_csr and got.shape == (15, 12)
    assert got.crow_indices().dtype == torch.int32  # what MKL takes without a conversion
    assert got.values().numel() == int((w != 0).sum())  # the zeros are not stored
    torch.testing.assert_close(got.to_dense(), torch.block_diag(*w), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_w_rec_is_the_draw_and_counts_its_non_zeros(dtype: torch.dtype) -> None:
    """The dense view equals the draw; the step's multiply-adds count the non-zeros only."""
    b, gr, k, n = 4, 2, 3, 30
    esn = make(n_inputs=k, n_groups=gr, batch_size=b, n_res=n, dtype=dtype)
    w_t = draw_weights(k, gr, ReservoirConfig(n_res=n), 0)[0]
    assert torch.equal(esn.w_rec, w_t.to(dtype))
    nnz = int((w_t != 0).sum())
    assert 0 < nnz < gr * n * n
    assert esn.multiply_adds_per_step() == b * (nnz + gr * n * k)
    assert esn.dense_multiply_adds_per_step() == b * (gr * n * n + gr * n * k)


def test_a_deep_copy_steps_alike_and_apart() -> None:
    """torch deep-copies no sparse CSR tensor: the reservoir copies its own."""
    esn = make()
    gen = torch.Generator().manual_seed(7)
    esn.step(torch.randn(4, 2, 3, generator=gen, dtype=F64))
    twin = copy.deepcopy(esn)
    pairs = [(twin._w_rec.values(), esn._w_rec.values()), (twin._h, esn._h)]
    pairs += [(getattr(twin, k), getattr(esn, k)) for k in ("w_in", "bias")]
    assert all(a.data_ptr() != b.data_ptr() for a, b in pairs)  # a copy shares no memory
    u = torch.randn(4, 2, 3, generator=gen, dtype=F64)
    torch.testing.assert_close(twin.step(u), esn.step(u), rtol=0, atol=0)
    twin.step(u)  # the copy moves on alone
    assert not torch.equal(twin.state, esn.state)
    assert twin.state.data_ptr() != esn.state.data_ptr()


def test_a_loaded_state_shares_no_memory_with_the_state_dict() -> None:
    """A state_dict's h lies in the columns' order; loading it must still copy it."""
    esn = make()
    gen = torch.Generator().manual_seed(9)
    esn.step(torch.randn(4, 2, 3, generator=gen, dtype=F64))
    saved = esn.state_dict()
    esn.load_state_dict(saved)
    kept = esn.state.clone()
    saved["h"].fill_(7.0)
    assert torch.equal(esn.state, kept)


@pytest.mark.parametrize("shape", [(2, 5, 30), (4, 2, 30), (2, 4, 31)])
def test_load_state_dict_refuses_another_shape(shape: tuple[int, ...]) -> None:
    esn = make()
    with pytest.raises(ValueError, match=r"h must have shape \[G, B, n_res\] = \[2, 4, 30\]"):
        esn.load_state_dict({"h": torch.zeros(shape, dtype=F64)})


def test_state_dict_holds_the_state_as_g_b_n() -> None:
    """The checkpoints' layout, that of the versions before (``[G, B, n_res]``, contiguous)."""
    esn = make()
    esn.step(torch.randn(4, 2, 3, generator=torch.Generator().manual_seed(8), dtype=F64))
    h = esn.state_dict()["h"]
    assert h.shape == (2, 4, 30) and h.is_contiguous()
    assert torch.equal(h, esn.state.transpose(0, 1))


def test_load_state_dict_converts_to_the_reservoir_dtype() -> None:
    esn = make()  # float64
    h = torch.rand(2, 4, 30, generator=torch.Generator().manual_seed(10))  # float32
    esn.load_state_dict({"h": h})
    assert esn.state.dtype == F64
    assert torch.equal(esn.state, h.transpose(0, 1).to(F64))


def test_w_rec_on_the_meta_device() -> None:
    """The dense view is computed where the weights are, without reading a count back."""
    esn = EchoStateNetwork(3, 2, 4, ReservoirConfig(n_res=30), seed=0, device="meta")
    assert esn.w_rec.device.type == "meta" and esn.w_rec.shape == (2, 30, 30)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_narrow_dtypes_are_refused(dtype: torch.dtype) -> None:
    with pytest.raises(ValueError, match=r"float32 or torch\.float64"):
        make(dtype=dtype)
