"""ModelTrainer (SPEC §2): batched trials equal separate runs; fixed-alpha training learns."""

from __future__ import annotations

import io
import math
import warnings
from collections.abc import Iterator
from dataclasses import replace

import pytest
import torch
from torch import Tensor

from bumarl.dynamics.meta import MetaConfig, weighted_objective
from bumarl.dynamics.trainer import EpochLog, ModelTrainer, TrainerConfig

OBS, ACT = 3, 2
TINY = {"hidden": (16, 16), "batch_size": 32, "lr": 1e-3}


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    # Tiny matrices: intra-op threads only add contention.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _linear_gaussian(n: int, seed: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """``s' = s A + a B + 0.05 * noise``, fixed ``A, B``: a toy system a model learns fast."""
    g = torch.Generator().manual_seed(1234)
    a_mat = torch.eye(OBS, dtype=torch.float64)
    a_mat += 0.1 * torch.randn(OBS, OBS, generator=g, dtype=torch.float64)
    b_mat = 0.5 * torch.randn(ACT, OBS, generator=g, dtype=torch.float64)
    g.manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g, dtype=torch.float64)
    act = 2 * torch.rand(n, ACT, generator=g, dtype=torch.float64) - 1
    noise = 0.05 * torch.randn(n, OBS, generator=g, dtype=torch.float64)
    return obs, act, obs @ a_mat + act @ b_mat + noise


@pytest.mark.parametrize(
    "config",
    [
        TrainerConfig(loss="idmo", alpha=0.4, **TINY),
        TrainerConfig(loss="spmo", meta_optimize=True, beta=0.1, **TINY),
        TrainerConfig(
            loss="idmo",
            meta_optimize=True,
            meta=MetaConfig(n_alpha_samples=2, normalize_dl=True, lr=1e-2),
            **TINY,
        ),
    ],
    ids=["fixed", "meta", "meta-2-samples"],
)
def test_batched_trials_equal_separate_runs(config: TrainerConfig) -> None:
    train, val = _linear_gaussian(200), _linear_gaussian(60, seed=1)
    objective = weighted_objective(val, 0.5)

    def run(n_trials: int, offset: int) -> tuple[list[EpochLog], ModelTrainer]:
        trainer = ModelTrainer(
            train, objective, config, n_trials, seed=5, trial_offset=offset, dtype=torch.float64
        )
        return trainer.train(2), trainer

    batched, trainer = run(3, 0)
    n_slots = trainer.model.n_models // 3
    for e in range(3):
        single, single_trainer = run(1, e)
        for log_b, log_s in zip(batched, single, strict=True):
            for name in EpochLog.__dataclass_fields__:
                torch.testing.assert_close(
                    getattr(log_b, name)[e : e + 1], getattr(log_s, name), equal_nan=True
                )
        for (name, p_b), p_s in zip(
            trainer.model.named_parameters(), single_trainer.model.parameters(), strict=True
        ):
            rows = [s * 3 + e for s in range(n_slots)]
            torch.testing.assert_close(p_b[rows], p_s, msg=name)
    # The trials are not copies of each other.
    assert not torch.equal(batched[-1].val_meta[0], batched[-1].val_meta[1])


@pytest.mark.parametrize("loss", ["mean", "worst", "idmo", "spmo"])
def test_fixed_alpha_training_decreases_the_nll(loss: str) -> None:
    train, val = _linear_gaussian(512), _linear_gaussian(200, seed=1)
    objective = weighted_objective(val, 0.0)  # utopia-shifted mean NLL on validation data
    config = TrainerConfig(loss=loss, alpha=0.5, hidden=(32, 32), batch_size=64, lr=3e-3)
    trainer = ModelTrainer(train, objective, config, n_trials=2, seed=0, dtype=torch.float64)

    def val_nll() -> Tensor:
        with torch.no_grad():
            return trainer.model.nll(*(t.expand(2, -1, -1) for t in val)).mean(-1)

    before = val_nll()
    logs = trainer.train(8)
    after = val_nll()
    assert bool((after < before - 0.5).all()), (before, after)
    assert bool((logs[-1].val_meta < logs[0].val_meta).all())
    alpha = logs[0].alpha_mean
    if loss in ("idmo", "spmo"):
        torch.testing.assert_close(alpha, torch.full((2,), 0.5, dtype=torch.float64))
    else:
        assert bool(alpha.isnan().all())
    assert bool(logs[0].delta_meta.isnan().all())
    assert bool((logs[-1].train_worst >= logs[-1].train_mean).all())
    torch.testing.assert_close(trainer.evaluate(objective), logs[-1].val_meta)


@pytest.mark.parametrize("loss", ["idmo", "spmo"])
def test_a_fixed_alpha_epoch_trains_with_its_alpha_and_logs_its_minibatches(
    loss: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every minibatch trains with the configured alpha, and the log's train_mean and
    train_worst are the minibatches' mean of the utopia-shifted mean and worst losses (eq. 3.6),
    recomputed here from the NLLs each minibatch trained on."""
    from bumarl.dynamics import trainer as trainer_module

    seen: list[tuple[Tensor, Tensor]] = []
    real = trainer_module.training_loss

    def recording(loss_name, nll, alpha, beta):
        seen.append((nll.detach().clone(), torch.as_tensor(alpha).clone()))
        return real(loss_name, nll, alpha, beta)

    monkeypatch.setattr(trainer_module, "training_loss", recording)
    train = _linear_gaussian(256)
    config = TrainerConfig(loss=loss, alpha=0.3, hidden=(16,), batch_size=64, lr=3e-3)
    trainer = ModelTrainer(
        train, weighted_objective(train, 0.0), config, n_trials=2, dtype=torch.float64
    )
    log = trainer.run_epoch()
    assert len(seen) == 4  # 256 transitions, minibatches of 64
    for _, alpha in seen:
        torch.testing.assert_close(alpha, torch.full((2,), 0.3, dtype=torch.float64))
    shifted = [nll - nll.amin(-1, keepdim=True) for nll, _ in seen]
    torch.testing.assert_close(log.train_mean, sum(s.mean(-1) for s in shifted) / 4)
    torch.testing.assert_close(log.train_worst, sum(s.amax(-1) for s in shifted) / 4)


def test_per_trial_training_data_and_invalid_settings() -> None:
    data = [torch.stack([t, t.flip(0)]) for t in _linear_gaussian(64)]
    objective = weighted_objective(_linear_gaussian(20, seed=1), 1.0)
    trainer = ModelTrainer(data, objective, TrainerConfig(**TINY), n_trials=2)
    log = trainer.run_epoch()
    assert log.val_meta.shape == log.train_mean.shape == (2,)
    with pytest.raises(ValueError, match="meta_optimize"):
        ModelTrainer(data, objective, TrainerConfig(loss="mean", meta_optimize=True), n_trials=2)
    with pytest.raises(ValueError, match="minibatch"):
        ModelTrainer(data, objective, TrainerConfig(batch_size=128), n_trials=2)
    with pytest.raises(ValueError, match="train_data"):
        ModelTrainer(data, objective, TrainerConfig(), n_trials=3)
    assert math.isclose(TrainerConfig().beta, 1e-4)


def test_slots_per_trial_and_their_bad_values() -> None:
    data = _linear_gaussian(64)
    objective = weighted_objective(_linear_gaussian(20, seed=1), 1.0)
    slots = ModelTrainer(data, objective, TrainerConfig(**TINY), n_trials=2, n_slots=3)
    assert slots.model.n_models == 6 and slots.rows.tolist() == [0, 1, 0, 1, 0, 1]
    log = slots.run_epoch()  # logs each trial's first slot
    assert log.val_meta.shape == log.train_mean.shape == (2,)
    meta = TrainerConfig(loss="spmo", meta_optimize=True, **TINY)
    with pytest.raises(ValueError, match="n_slots=3"):
        ModelTrainer(data, objective, meta, n_trials=2, n_slots=3)
    with pytest.raises(ValueError, match="n_slots must be an int >= 1"):
        ModelTrainer(data, objective, TrainerConfig(**TINY), n_trials=2, n_slots=0)
    with pytest.raises(ValueError, match=r"n_slots must be an int >= 1, got 2\.0"):
        ModelTrainer(data, objective, meta, n_trials=2, n_slots=2.0)  # equal to the twins' 2


@pytest.mark.parametrize(
    "config",
    [
        TrainerConfig(loss="spmo", alpha=0.3, **TINY),
        TrainerConfig(
            loss="idmo",
            meta_optimize=True,
            meta=MetaConfig(n_alpha_samples=2, normalize_dl=True, lr=1e-2),
            **TINY,
        ),
    ],
    ids=["fixed", "meta"],
)
def test_state_dict_round_trip_continues_the_same_run(config: TrainerConfig) -> None:
    train, val = _linear_gaussian(200), _linear_gaussian(60, seed=1)
    objective = weighted_objective(val, 0.5)

    def build() -> ModelTrainer:
        return ModelTrainer(train, objective, config, 2, seed=3, dtype=torch.float64)

    whole = build()
    whole.train(2)
    # Through torch.save, as a checkpoint is.
    buffer = io.BytesIO()
    torch.save(whole.state_dict(), buffer)
    buffer.seek(0)
    resumed = build()
    resumed.load_state_dict(torch.load(buffer, weights_only=False))
    assert resumed.epochs_done == 2
    logs_whole, logs_resumed = whole.train(2), resumed.train(2)
    for log_w, log_r in zip(logs_whole, logs_resumed, strict=True):
        for name in EpochLog.__dataclass_fields__:
            assert torch.equal(
                getattr(log_w, name).nan_to_num(-1.0), getattr(log_r, name).nan_to_num(-1.0)
            ), name
    for (name, p_w), p_r in zip(
        whole.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.equal(p_w, p_r), name
    if whole.meta is not None and resumed.meta is not None:
        for p_w, p_r in zip(
            whole.meta.policy.parameters(), resumed.meta.policy.parameters(), strict=True
        ):
            assert torch.equal(p_w, p_r)
        assert whole.meta.dl_steps == resumed.meta.dl_steps == 4
    # A trainer that was not restored draws differently.
    fresh = build()
    assert not torch.equal(fresh.train(1)[0].val_meta, logs_whole[0].val_meta)
    with pytest.raises(ValueError, match="meta_optimize"):
        other = replace(config, meta_optimize=not config.meta_optimize, loss="idmo")
        ModelTrainer(train, objective, other, 2, seed=3, dtype=torch.float64).load_state_dict(
            whole.state_dict()
        )
    # A state of an earlier version (trained log-variance bounds) is refused, not continued.
    earlier = whole.state_dict()
    del earlier["log_var_bounds"]
    with pytest.raises(ValueError, match=r"another version of bumarl \(the earlier ones trained"):
        build().load_state_dict(earlier)


def test_the_log_variance_bounds_stay_where_the_config_puts_them() -> None:
    train, val = _linear_gaussian(200), _linear_gaussian(60, seed=1)
    config = TrainerConfig(loss="worst", min_log_var=-6.0, max_log_var=0.25, **TINY)
    trainer = ModelTrainer(train, weighted_objective(val, 0.5), config, 2, seed=0)
    trainer.train(2)
    assert torch.equal(trainer.model.min_log_var, torch.full_like(trainer.model.min_log_var, -6.0))
    assert torch.equal(trainer.model.max_log_var, torch.full_like(trainer.model.max_log_var, 0.25))


def test_compiled_tadam_trains_the_same_models_to_rounding() -> None:
    train, val = _linear_gaussian(200), _linear_gaussian(60, seed=1)
    config = TrainerConfig(loss="spmo", meta_optimize=True, beta=0.1, **TINY)

    def run(compile: bool) -> tuple[list[EpochLog], ModelTrainer]:
        trainer = ModelTrainer(
            train,
            weighted_objective(val, 0.5),
            config,
            2,
            seed=3,
            dtype=torch.float64,
            compile=compile,
        )
        return trainer.train(2), trainer

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager fails the test
        (logs_c, compiled), (logs_e, eager) = run(True), run(False)
    for a, b in zip(logs_c, logs_e, strict=True):
        torch.testing.assert_close(a.alpha_sample, b.alpha_sample, rtol=1e-9, atol=0)
        torch.testing.assert_close(a.val_meta, b.val_meta, rtol=1e-9, atol=0)
    for (name, p), q in zip(
        compiled.model.named_parameters(), eager.model.parameters(), strict=True
    ):
        torch.testing.assert_close(p, q, rtol=1e-9, atol=1e-12, msg=name)


def test_a_diverged_model_stops_the_epoch_with_a_clear_error() -> None:
    train, val = _linear_gaussian(200), _linear_gaussian(60, seed=1)
    trainer = ModelTrainer(train, weighted_objective(val, 0.5), TrainerConfig(**TINY), 2)
    with torch.no_grad():
        trainer.model.output_layer.weight[1] = math.nan  # trial 1 diverged
    with pytest.raises(ValueError, match="diverged"):
        trainer.train_epoch(torch.zeros(2))
    with pytest.raises(ValueError, match=r"alpha_rows must lie in \[0, 1\]"):
        trainer.train_epoch(torch.full((2,), 1.5))
    with pytest.raises(ValueError, match=r"alpha_rows must have shape \[2\]"):
        trainer.train_epoch(torch.zeros(3))


def test_a_float64_trainer_starts_from_the_float32_trainers_weights() -> None:
    """Initial draws are float32 whatever the dtype, so a float64 run is a rounding reference
    for the float32 run of the same seed (models and meta-policies)."""
    train, val = _linear_gaussian(100), _linear_gaussian(40, seed=1)
    config = TrainerConfig(loss="spmo", meta_optimize=True, **TINY)

    def build(dtype: torch.dtype) -> ModelTrainer:
        data = [t.to(dtype) for t in train]
        objective = weighted_objective([t.to(dtype) for t in val], 0.5)
        return ModelTrainer(data, objective, config, 2, seed=4, dtype=dtype)

    single, double = build(torch.float32), build(torch.float64)
    pairs = [
        *zip(single.model.parameters(), double.model.parameters(), strict=True),
        *zip(single.meta.policy.parameters(), double.meta.policy.parameters(), strict=True),
    ]
    for p32, p64 in pairs:
        assert p64.dtype == torch.float64
        assert torch.equal(p32.double(), p64)
