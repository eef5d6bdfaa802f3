"""Meta-policy, twin meta-optimiser and meta-objectives (SPEC §2; eq. 3.9-3.14, 3.17-3.18)."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator

import pytest
import torch
from torch import Tensor

from bumarl.dynamics.losses import utopia_shift
from bumarl.dynamics.meta import (
    BetaMetaPolicy,
    MetaConfig,
    TwinMetaOptimizer,
    longterm_objective,
    uniform_per_trial_,
    weighted_objective,
)
from bumarl.dynamics.model import BatchedLinear, GaussianDynamicsModel
from bumarl.optim.tadam import TAdam

OBS, ACT = 3, 2


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    # Tiny matrices: intra-op threads only add contention.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _gens(n: int, seed: int = 0) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(seed + e) for e in range(n)]


def _data(n: int, seed: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g, dtype=torch.float64)
    act = torch.rand(n, ACT, generator=g, dtype=torch.float64)
    nxt = obs + 0.2 * act[:, :1] + 0.1 * torch.randn(n, OBS, generator=g, dtype=torch.float64)
    return obs, act, nxt


def _twin_model(n_rows: int, n_trials: int) -> GaussianDynamicsModel:
    model = GaussianDynamicsModel(OBS, ACT, n_rows, hidden=(8, 8)).double()
    gens = _gens(n_trials, seed=100)
    for layer in model.modules():
        if isinstance(layer, BatchedLinear):
            uniform_per_trial_(layer.weight, 0.5, gens)
            uniform_per_trial_(layer.bias, 0.5, gens)
    return model


@pytest.mark.parametrize(("sizes", "name"), [((0, 8), "n_policies"), ((2, 1.5), "hidden")])
def test_beta_policy_sizes_must_be_positive_ints(sizes: tuple, name: str) -> None:
    with pytest.raises(ValueError, match=rf"{name} must be an int >= 1"):
        BetaMetaPolicy(sizes[0], hidden=sizes[1])


def test_beta_policy_matches_torch_beta() -> None:
    policy = BetaMetaPolicy(4, hidden=16, init_concentration=3.0, output_scale=2.0).double()
    c1, c0 = policy.concentrations()
    torch.testing.assert_close(c1, torch.full((4,), 3.0, dtype=torch.float64))
    torch.testing.assert_close(policy.mean(), torch.full((4,), 0.5, dtype=torch.float64))
    with torch.no_grad():
        policy.output_layer.weight.normal_(0.0, 0.3)
        policy.output_layer.bias.normal_(0.0, 0.3)
    c1, c0 = policy.concentrations()
    assert bool((c1 > 1).all() and (c0 > 1).all()) and not torch.allclose(c1, c0)
    ref = torch.distributions.Beta(c1, c0)
    torch.testing.assert_close(policy.mean(), ref.mean)
    alpha = torch.tensor([[0.1, 0.5, 0.7, 0.99], [0.3, 0.02, 0.5, 0.6]], dtype=torch.float64)
    torch.testing.assert_close(policy.log_prob(alpha), ref.log_prob(alpha))

    draws = policy.sample(torch.Generator().manual_seed(0), n_samples=20_000)
    assert draws.shape == (20_000, 4)
    assert bool(((draws > 0) & (draws < 1)).all())
    torch.testing.assert_close(draws.mean(0), ref.mean.detach(), atol=0.01, rtol=0.0)
    torch.testing.assert_close(draws.var(0), ref.variance.detach(), atol=0.005, rtol=0.0)
    assert policy.sample(torch.Generator().manual_seed(0)).shape == (4,)


def test_per_policy_generators_make_a_batch_equal_separate_policies() -> None:
    batched = BetaMetaPolicy(3, hidden=8, generators=_gens(3))
    singles = [BetaMetaPolicy(1, hidden=8, generators=_gens(1, seed=e)) for e in range(3)]
    for name, p in batched.named_parameters():
        torch.testing.assert_close(
            p, torch.cat([dict(s.named_parameters())[name] for s in singles])
        )
    got = batched.sample(_gens(3, seed=7), n_samples=5)
    want = torch.cat(
        [s.sample(_gens(1, seed=7 + e), n_samples=5) for e, s in enumerate(singles)], 1
    )
    torch.testing.assert_close(got, want)


class _Recorder:
    """Training epoch and rigged meta-objective for the bookkeeping tests.

    ``train`` runs a few real minibatch steps of every row with its own alpha and snapshots the
    model and optimiser afterwards; ``objective`` returns fixed per-row values so that the winner
    of each trial is known in advance.
    """

    def __init__(self, model: GaussianDynamicsModel, opt: TAdam, meta_values: Tensor) -> None:
        self.model, self.opt, self.meta_values = model, opt, meta_values
        self.obs, self.act, self.nxt = _data(96)
        self.alpha_rows: Tensor | None = None

    def train(self, alpha_rows: Tensor) -> Tensor:
        self.alpha_rows = alpha_rows
        rows = self.model.n_models
        for j in range(3):
            batch = [
                t[32 * j : 32 * (j + 1)].expand(rows, 32, -1)
                for t in (self.obs, self.act, self.nxt)
            ]
            l = utopia_shift(self.model.nll(*batch))  # noqa: E741
            self.opt.zero_grad()
            (l.mean(-1) + alpha_rows * l.amax(-1)).sum().backward()
            self.opt.step()
        self.params = copy.deepcopy(dict(self.model.named_parameters()))
        self.state = copy.deepcopy(self.opt.state_dict()["state"])
        return torch.arange(rows, dtype=torch.float64).unsqueeze(1)

    def objective(self, model: GaussianDynamicsModel, rows: Tensor) -> Tensor:
        n_trials = self.meta_values.shape[1]
        assert rows.tolist() == [r % n_trials for r in range(model.n_models)]
        return self.meta_values.reshape(-1)


@pytest.mark.parametrize(
    ("meta_values", "winner_slot"),
    [
        # Slots x trials. One sample: sample better, base better, tie (-> sample, eq. 3.14).
        ([[1.0, 1.0, 1.0], [0.5, 2.0, 1.0]], [1, 0, 1]),
        # Two samples: the best of base and samples survives.
        ([[1.0, 1.0, 1.0], [0.5, 2.0, 3.0], [0.2, 1.5, 0.9]], [2, 0, 2]),
    ],
)
def test_twins_end_the_epoch_as_copies_of_the_better_twin(
    meta_values: list[list[float]], winner_slot: list[int]
) -> None:
    n_slots, n_trials = len(meta_values), 3
    model = _twin_model(n_slots * n_trials, n_trials)
    opt = TAdam(model.parameters(), lr=1e-2, n_batch_dims=1)
    values = torch.tensor(meta_values, dtype=torch.float64)
    rec = _Recorder(model, opt, values)
    policy = BetaMetaPolicy(n_trials, hidden=8).double()
    cfg = MetaConfig(n_alpha_samples=n_slots - 1)
    meta = TwinMetaOptimizer(model, opt, policy, rec.objective, cfg, generators=_gens(n_trials))
    # A first epoch gives the optimiser state to copy, a second one is checked.
    meta.epoch(rec.train)
    result = meta.epoch(rec.train)

    assert rec.alpha_rows is not None
    alpha = rec.alpha_rows.view(n_slots, n_trials)
    torch.testing.assert_close(alpha[0], result.alpha_mean)
    assert result.winner_rows.tolist() == [s * n_trials + e for e, s in enumerate(winner_slot)]
    torch.testing.assert_close(result.val_meta, values[winner_slot, range(n_trials)])
    torch.testing.assert_close(result.delta_meta, (values[1:] - values[0]).amin(0))
    torch.testing.assert_close(result.train_stats[:, 0], result.winner_rows.double())

    names = [name for name, _ in model.named_parameters()]
    state_after = opt.state_dict()["state"]
    for e, s in enumerate(winner_slot):
        src = s * n_trials + e
        for slot in range(n_slots):
            row = slot * n_trials + e
            for i, name in enumerate(names):
                p = dict(model.named_parameters())[name]
                torch.testing.assert_close(p[row], rec.params[name][src], rtol=0, atol=0)
                for key, value in rec.state[i].items():
                    if value.dim() == 0:
                        assert state_after[i][key] == value
                    else:
                        torch.testing.assert_close(
                            state_after[i][key][row], value[src], rtol=0, atol=0
                        )
    # The twins had really diverged before the copy (different alphas).
    w = rec.params["output_layer.weight"]
    assert not torch.equal(w[0], w[n_trials])


def _constant_twins(
    values: list[float], cfg: MetaConfig | None = None, n_trials: int = 2
) -> tuple[TwinMetaOptimizer, BetaMetaPolicy]:
    """``n_trials`` trials' twins (one row per value, slot-major) whose meta-objective is the
    fixed per-row ``values``."""
    model = _twin_model(len(values), n_trials)
    opt = TAdam(model.parameters(), n_batch_dims=1)
    policy = BetaMetaPolicy(n_trials, hidden=8).double()
    meta_values = torch.tensor(values, dtype=torch.float64)
    meta = TwinMetaOptimizer(
        model,
        opt,
        policy,
        lambda m, r: meta_values,
        cfg or MetaConfig(),
        generators=_gens(n_trials),
    )
    return meta, policy


def test_a_twin_whose_meta_objective_overflowed_stops_the_epoch_before_the_meta_step() -> None:
    meta, policy = _constant_twins([1.0, 1.0, math.inf, 2.0])
    before = copy.deepcopy(policy.state_dict())
    with pytest.raises(ValueError, match="meta-objective of a twin model is not finite"):
        meta.epoch(lambda a: torch.zeros(4, 1))
    for name, value in policy.state_dict().items():
        assert torch.equal(value, before[name]), name


def test_a_meta_policy_that_diverges_in_its_step_is_named() -> None:
    meta, policy = _constant_twins([1.0, 1.0, 0.0, 2.0])
    step = meta.meta_optimizer.step

    def overflowing_step() -> None:
        # What a step under extreme meta.lr / meta.output_scale leaves behind.
        step()
        with torch.no_grad():
            policy.output_layer.bias[1, 0, 0] = math.inf

    meta.meta_optimizer.step = overflowing_step  # type: ignore[method-assign]
    # Caught at the step, not as the NaN alpha that the next epoch would sample.
    with pytest.raises(ValueError, match=r"meta-policy diverged.*meta\.lr or meta\.output_scale"):
        meta.epoch(lambda a: torch.zeros(4, 1))


@pytest.mark.parametrize("normalize_dl", [False, True])
def test_reinforce_step_raises_log_prob_of_a_better_sample(normalize_dl: bool) -> None:
    # Adam (k_dof = inf): t-Adam's first step is ~1e-8 of Adam's (optim/tadam.py), too small to
    # see in ln pi, and has the same sign.
    cfg = MetaConfig(lr=1e-3, k_dof=math.inf, normalize_dl=normalize_dl)
    # Trial 0: the sample twin is better (dL = -1); trial 1: worse (dL = +1).
    meta, policy = _constant_twins([1.0, 1.0, 0.0, 2.0], cfg)
    before = copy.deepcopy(policy)
    result = meta.epoch(lambda a: torch.zeros(4, 1))
    torch.testing.assert_close(result.delta_meta, torch.tensor([-1.0, 1.0], dtype=torch.float64))
    change = policy.log_prob(result.alpha_sample) - before.log_prob(result.alpha_sample)
    assert change[0].item() > 0 > change[1].item()


def test_normalized_dl_divides_by_its_bias_corrected_running_rms() -> None:
    """``normalize_dl``: dL over the root of an EMA of its square (over the samples, per
    trial), bias-corrected as Adam's moments are: by hand for two epochs."""
    cfg = MetaConfig(normalize_dl=True)
    meta, _ = _constant_twins([0.0] * 4, cfg)
    d = cfg.dl_norm_decay
    first = torch.tensor([[-1.0, 3.0], [1.0, 4.0]], dtype=torch.float64)  # [K = 2, E = 2]
    torch.testing.assert_close(meta._scaled(first), first / torch.tensor([1.0, 12.5]).sqrt())
    second = torch.tensor([[2.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    ms = torch.tensor([2.0, 0.5])  # the mean over the samples of dL^2
    ema = d * (1 - d) * torch.tensor([1.0, 12.5]) + (1 - d) * ms
    rms = (ema / (1 - d**2)).sqrt().double()
    torch.testing.assert_close(meta._scaled(second), second / rms)


def test_every_alpha_sample_enters_the_meta_step() -> None:
    """Eq. 3.12 with two samples: the first twin ties with the base (dL = 0), the second is
    better (dL = -1); only the second can move the policy, towards its alpha."""
    cfg = MetaConfig(lr=1e-3, k_dof=math.inf, n_alpha_samples=2)
    # base, sample 1, sample 2
    meta, policy = _constant_twins([1.0, 1.0, 0.0], cfg, n_trials=1)
    before = copy.deepcopy(policy)
    drawn: list[Tensor] = []

    def train_epoch(alpha_rows: Tensor) -> Tensor:
        drawn.append(alpha_rows.clone())
        return torch.zeros(3, 1)

    result = meta.epoch(train_epoch)
    torch.testing.assert_close(result.delta_meta, torch.tensor([-1.0], dtype=torch.float64))
    second = drawn[0][2:3]
    assert (policy.log_prob(second) - before.log_prob(second)).item() > 0


@pytest.mark.parametrize(("scale", "low", "high"), [(1.0, 0.0, 0.05), (10.0, 0.1, 0.5)])
def test_output_scale_lets_alpha_move(scale: float, low: float, high: float) -> None:
    # Toy meta-objective |alpha - target| at Table 3.3's lr = 1e-4, 200 epochs (MetaConfig).
    n_trials = 8
    target = torch.tensor([0.05, 0.95]).repeat(n_trials // 2)
    model = GaussianDynamicsModel(OBS, ACT, 2 * n_trials, hidden=(1,))
    opt = TAdam(model.parameters(), n_batch_dims=1)
    policy = BetaMetaPolicy(n_trials, output_scale=scale, generators=_gens(n_trials))
    drawn: list[Tensor] = []

    def objective(m: GaussianDynamicsModel, rows: Tensor) -> Tensor:
        return (drawn[-1] - target[rows]).abs()

    meta = TwinMetaOptimizer(
        model, opt, policy, objective, MetaConfig(output_scale=scale), _gens(n_trials, 50)
    )

    def train_epoch(alpha_rows: Tensor) -> Tensor:
        drawn.append(alpha_rows)
        return torch.zeros(2 * n_trials, 1)

    for _ in range(200):
        meta.epoch(train_epoch)
    moved = (policy.mean().detach() - 0.5) * torch.sign(target - 0.5)
    assert low < moved.mean().item() < high


def test_longterm_objective_with_h1_is_the_one_step_nll() -> None:
    model = _twin_model(4, 2)
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(2, 10, 4, OBS, generator=g, dtype=torch.float64)  # E, K, L + 1 = 4
    act = torch.rand(2, 10, 3, ACT, generator=g, dtype=torch.float64)
    rows = torch.arange(4) % 2
    got = longterm_objective((obs, act), horizon=1)(model, rows)
    step = [obs[rows, :, 0], act[rows, :, 0], obs[rows, :, 1]]
    one_step = model.nll(*step)
    torch.testing.assert_close(got, one_step.mean(-1))
    # The same transitions as a weighted objective with w_wm = 0 (per-trial data), which is
    # utopia-shifted (eq. 3.17 on L_mean): it is lower by each row's minimum NLL.
    flat = [obs[:, :, 0], act[:, :, 0], obs[:, :, 1]]
    torch.testing.assert_close(got - one_step.amin(-1), weighted_objective(flat, 0.0)(model, rows))
    # Chunking does not change the result; H = 3 uses the whole window.
    h3 = longterm_objective((obs, act), horizon=3)(model, rows)
    torch.testing.assert_close(h3, longterm_objective((obs, act), 3, chunk_size=3)(model, rows))
    window = [obs[rows, :, :4], act[rows, :, :3]]
    torch.testing.assert_close(h3, model.rollout_nll(*window).mean(-1))
    with pytest.raises(ValueError, match=r"horizon must be at most 3 \(window length\), got 4"):
        longterm_objective((obs, act), horizon=4)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match=r"horizon must be an int >= 1"):
            longterm_objective((obs, act), horizon=bad)


def test_weighted_objective_eq_3_17_with_per_trial_weights() -> None:
    model = _twin_model(6, 3)
    data = _data(50)
    rows = torch.arange(6) % 3
    l = utopia_shift(model.nll(*(t.expand(6, -1, -1) for t in data)))  # noqa: E741
    w = torch.tensor([0.0, 0.3, 1.0])
    want = (1 - w[rows]) * l.mean(-1) + w[rows] * l.amax(-1)
    torch.testing.assert_close(
        weighted_objective(data, w, chunk_size=7)(model, rows), want.double()
    )
    torch.testing.assert_close(weighted_objective(data, 0.3)(model, rows)[1], want[1].double())
    with pytest.raises(ValueError, match="w_wm"):
        weighted_objective(data, 1.5)
    # One weight, and one data set, per trial: more are not cut to the first, fewer not indexed.
    for n in (2, 4):
        with pytest.raises(ValueError, match=rf"w_wm holds {n} trials' entries .* trains 3"):
            weighted_objective(data, torch.full((n,), 0.5))(model, rows)
        per_trial = [t.expand(n, -1, -1) for t in data]
        with pytest.raises(ValueError, match=rf"data holds {n} trials' entries .* trains 3"):
            weighted_objective(per_trial, 0.5)(model, rows)


@pytest.mark.parametrize("n", [0, -1, 1.5])
def test_beta_policy_sample_count_must_be_a_positive_int(n: object) -> None:
    with pytest.raises(ValueError, match="n_samples must be an int >= 1"):
        BetaMetaPolicy(2, hidden=4).sample(torch.Generator(), n_samples=n)  # type: ignore[arg-type]
