"""t-Adam: Adam with a Student-t first moment (SPEC §3; dissertation §3.5.1, ref. [91]).

Ilboudo, Kobayashi and Sugimoto, "TAdam: A robust stochastic gradient optimizer"
(arXiv:2003.00179). The dissertation trains every network of chapter 3 with it (§3.5.1); the
update is fixed by SPEC §3. Per parameter tensor with ``d = numel`` and ``nu = k_dof * d``::

    w_t = (d + nu) / (nu + sum_j (g_t,j - m_{t-1},j)^2 / (v_{t-1},j + eps))
    m_t = W_{t-1} / (W_{t-1} + w_t) * m_{t-1} + w_t / (W_{t-1} + w_t) * g_t
    W_t = (2 - 1/beta1) * W_{t-1} + w_t,          W_0 = beta1 / (1 - beta1)
    v_t = beta2 * v_{t-1} + (1 - beta2) * g_t^2
    p_t = p_{t-1} - lr * (m_t / (1 - beta1^t)) / (sqrt(v_t / (1 - beta2^t)) + eps)

Reading of which moments enter ``w_t``: the **previous** ``m_{t-1}`` and ``v_{t-1}``, as in the
authors' reference implementation (github.com/Mahoumaru/TAdam, ``torchoptim/optimizers``: the
weight is computed before either moment is updated). ``w_t`` is the
E-step weight of the new gradient under the Student-t fitted so far; scoring ``g_t`` against a
``v_t`` that already contains ``g_t^2`` would let an outlier inflate its own scale and mask
itself. A consequence worth knowing: with ``v_0 = 0`` the first gradient is scored against
``eps`` alone, so the warm-up depends on the gradient's size. Where its entries exceed about
``sqrt(k_dof * eps)`` (1e-4 at the defaults) the distance dwarfs ``nu``, ``w_1`` is tiny and the
first updates are damped until ``W_0`` has decayed (by ``2 - 1/beta1`` per step) and ``v`` has
grown; below it ``w_1`` nears its ceiling ``(d + nu) / nu`` and the first steps exceed Adam's.
Measured on a 1000-element tensor of steady noisy gradients (entries ``s (1 + N(0, 0.5^2))``)
with the defaults, t-Adam's step over Adam's at t = 1, 5, 20, 40: 1.8e-8, 0.005, 0.22, 0.96 for
``s = 1``; 0.018, 0.034, 0.34, 0.97 for ``s = 1e-3``; 1.8, 1.4, 1.1, 1.0 for ``s = 1e-5``; equal
from t ~ 60 on in each.

``k_dof = inf`` is exactly Adam: ``w_t -> 1``, ``1 / (W_0 + 1) = 1 - beta1`` and ``W_0`` is the
fixed point of the ``W`` recursion at ``w = 1``, so the ``W`` state never changes. So is a
finite ``k_dof`` whose ``nu = k_dof * d`` exceeds the parameter dtype's largest number (``w`` is
then 1 to its precision, and computed it would be inf / inf). That branch
runs Adam's own operations (``lerp`` with ``1 - beta1``) so it matches ``torch.optim.Adam``
step for step. ``weight_decay`` is Adam's coupled L2 term (added to the gradient before the
moments), the reference code's choice.

The later journal version (t-momentum, IEEE TNNLS 2021) changed the recursion to
``W_t = beta1 * (W_{t-1} + w_t)``; SPEC §3 fixes the arXiv form above.

Extension for vectorised sweeps: ``n_batch_dims`` (default 0, the SPEC's per-tensor rule)
declares that the first ``n_batch_dims`` dimensions of every parameter in a group index
independent models (as in :class:`bumarl.dynamics.model.GaussianDynamicsModel`, whose
parameters are ``[E, ...]``). ``d``, ``nu``, ``w`` and ``W`` are then computed per model slice,
so a batch of E models steps exactly as E separately optimised models would.

Memory: the step writes its parameter-sized intermediates into scratch tensors that it keeps
between steps (not in ``state_dict``): one with ``k_dof = inf``, two otherwise (a
``weight_decay > 0`` still allocates the decayed gradient). A sweep's parameters are large
(M = 42 dynamics models: 1M entries, 4 MB per tensor), and fresh temporaries of that size are
returned to the operating system when freed and page-faulted back in at the next step; measured
on the model sweep (``benchmarks/model_sweep.py``), the step of 42 models took about twice as
long with them, for bit-identical results. Small parameters cost the same either way.

``fused=True`` runs each group's whole step as one ``torch.compile``-d function
(:func:`fused_step` through :func:`bumarl.fusion.fused`, the analogue of
``torch.optim.Adam(fused=True)``): the twelve elementwise passes per parameter become about two
loops. The learning rate enters it as a tensor, so that a scheduler's new values do not
compile it anew, and each optimiser compiles its own (one compilation per parameter shape,
within its own budget of recompilations). Its step counts live on the parameters' device, as
in ``torch.optim.Adam(fused=True)``, so that the bias corrections are computed there and
nothing is read back to the host. The results equal the eager step's to rounding; if
compiling fails, a warning says so and the same function runs eagerly.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor
from torch.optim.optimizer import Optimizer, ParamsT

from bumarl.checks import is_int
from bumarl.fusion import fused as _fused


def _validate(hp: dict[str, Any]) -> None:
    """Raise ValueError naming the first hyperparameter outside its allowed range."""
    lr, (beta1, beta2), eps = hp["lr"], hp["betas"], hp["eps"]
    k_dof, weight_decay, n_batch_dims = hp["k_dof"], hp["weight_decay"], hp["n_batch_dims"]
    # Comparisons are written so that NaN fails them.
    if not lr >= 0.0:
        raise ValueError(f"lr must be >= 0, got {lr}")
    # beta1 = 0 would make W_0 = 0 and 2 - 1/beta1 = -inf.
    if not 0.0 < beta1 < 1.0:
        raise ValueError(f"betas[0] must be in (0, 1), got {beta1}")
    if not 0.0 <= beta2 < 1.0:
        raise ValueError(f"betas[1] must be in [0, 1), got {beta2}")
    # eps also keeps w finite at t = 1, where v_0 = 0.
    if not eps > 0.0:
        raise ValueError(f"eps must be > 0, got {eps}")
    if not k_dof > 0.0:
        raise ValueError(f"k_dof must be > 0 (math.inf gives Adam), got {k_dof}")
    # Below 1/2 the W recursion's factor 2 - 1/beta1 is negative: W alternates in sign (the
    # first moment's weight w / (W + w) then leaves [0, 1] and m overshoots the gradient), and
    # below 1/3 |W| grows without bound and m stops moving. Adam (k_dof = inf) has no W.
    if not math.isinf(k_dof) and not beta1 >= 0.5:
        raise ValueError(
            f"betas[0] must be in [0.5, 1) with a finite k_dof (its W recursion multiplies by "
            f"2 - 1/beta1, negative below 0.5), got {beta1}; k_dof=math.inf (Adam) takes (0, 1)"
        )
    if not weight_decay >= 0.0:
        raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")
    if not is_int(n_batch_dims) or n_batch_dims < 0:
        raise ValueError(f"n_batch_dims must be an int >= 0, got {n_batch_dims!r}")


def _is_adam(k_dof: float, d: int, dtype: torch.dtype) -> bool:
    """Whether the step is Adam's: ``k_dof = inf``, or ``nu = k_dof * d`` beyond the largest
    number of ``dtype``. Then ``w = (d + nu) / (nu + dist)`` is 1 to that precision for any
    finite distance (as computed it would be inf / inf), and ``W`` stays at its fixed point."""
    return math.isinf(k_dof) or k_dof * d > torch.finfo(dtype).max


def _student_t_weight(mahalanobis: Tensor, d: int, nu: float, n_batch_dims: int) -> Tensor:
    """``w_t = (d + nu) / (nu + sum_j (g - m)_j^2 / (v + eps)_j)`` per model slice, from the
    per-element terms ``mahalanobis`` (shaped like the parameter)."""
    if n_batch_dims == 0:
        dist = mahalanobis.sum()
    elif mahalanobis.dim() > n_batch_dims:
        dist = mahalanobis.sum(dim=tuple(range(n_batch_dims, mahalanobis.dim())), keepdim=True)
    else:
        # Every entry is a model of its own (a parameter of shape [E]); an empty dim tuple
        # would make torch sum over all of them.
        dist = mahalanobis
    return (d + nu) / (nu + dist)


def fused_step(
    params: list[Tensor],
    grads: list[Tensor],
    exp_avgs: list[Tensor],
    exp_avg_sqs: list[Tensor],
    weight_sums: list[Tensor],
    steps: list[Tensor],
    *,
    lr: float | Tensor,
    beta1: float,
    beta2: float,
    eps: float,
    k_dof: float,
    weight_decay: float,
    n_batch_dims: int,
) -> None:
    """One t-Adam step of a group: a stateless function that updates its arguments in place
    (what ``fused`` compiles).

    The update of :meth:`TAdam.step` (module docstring). ``steps`` are the 0-dim step counts,
    on the parameters' device, which it advances: a new count needs no new compilation.
    """
    for p, g, m, v, big_w, t in zip(
        params, grads, exp_avgs, exp_avg_sqs, weight_sums, steps, strict=True
    ):
        if p.dim() == 0:
            # Measured with torch 2.13: the compiled step lost its in-place updates of a
            # 0-dim parameter. A 1-element view of each is updated like any other tensor.
            p, g, m, v, big_w = (x.view(1) for x in (p, g, m, v, big_w))
        if weight_decay != 0.0:
            g = g + weight_decay * p
        d = math.prod(p.shape[n_batch_dims:])
        if _is_adam(k_dof, d, p.dtype):
            m.lerp_(g, 1.0 - beta1)
        else:
            w = _student_t_weight((g - m).square() / (v + eps), d, k_dof * d, n_batch_dims)
            # This stack and the one below put the step's scalars (per model slice; per step)
            # into small tensors of their own, which inductor computes before the loop over the
            # parameter. Inlined, as it would otherwise generate them, they were evaluated
            # again for every vector of that loop (two powers, a square root, divisions: the
            # C++ compiler cannot hoist them), which took longer than the loop's memory
            # traffic. Measured on the M = 42 sweep's parameters, this CPU, 2 threads: 1.0 ms
            # per step against 1.6 ms, with bit-identical results.
            w, m_weight = torch.stack(torch.broadcast_tensors(w, w / (big_w + w)))
            m.lerp_(g, m_weight)
            big_w.mul_(2.0 - 1.0 / beta1).add_(w)
        v.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
        t.add_(1.0)
        count = t.to(p.dtype)
        step_size, bias_correction2_sqrt = torch.stack(
            [lr / (1.0 - beta1**count), (1.0 - beta2**count).sqrt()]
        )
        p.sub_(m * step_size / (v.sqrt() / bias_correction2_sqrt + eps))


class TAdam(Optimizer):
    """t-Adam (SPEC §3): Adam whose first moment is a Student-t weighted running mean.

    Args:
        params: parameters or parameter groups.
        lr: learning rate, >= 0.
        betas: ``(beta1, beta2)``, beta1 in [0.5, 1) (in (0, 1) with ``k_dof=math.inf``), beta2
            in [0, 1).
        eps: > 0; added to ``v`` in the t-weight and to ``sqrt(v_hat)`` in the step.
        k_dof: > 0; degrees of freedom per parameter element, ``nu = k_dof * d``;
            ``math.inf`` is exactly Adam.
        weight_decay: >= 0, coupled L2 penalty as in ``torch.optim.Adam``.
        n_batch_dims: >= 0; leading parameter dimensions that index independent models
            (see the module docstring). Every parameter of the group needs at least that many.
        fused: run each group's step as one compiled function (see the module docstring).
    """

    def __init__(
        self,
        params: ParamsT,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        k_dof: float = 1.0,
        weight_decay: float = 0.0,
        n_batch_dims: int = 0,
        fused: bool = False,
    ) -> None:
        defaults: dict[str, Any] = {
            "lr": lr,
            "betas": betas,
            "eps": eps,
            "k_dof": k_dof,
            "weight_decay": weight_decay,
            "n_batch_dims": n_batch_dims,
        }
        _validate(defaults)
        super().__init__(params, defaults)
        # Per-parameter scratch of the step's temporaries (see the module docstring); derived
        # storage, so it is neither saved nor restored with the state.
        self._scratch: dict[Tensor, tuple[Tensor, ...]] = {}
        # A partial per optimiser: compiled through a frame of its own (bumarl.fusion), so
        # that each optimiser has its own budget of recompilations (one per parameter shape).
        self._fused_step = _fused(functools.partial(fused_step), True) if fused else None
        # Per group, its learning rate as a 0-dim tensor for the fused step: a scheduler's new
        # value is new data for the compiled step, not a constant to compile it anew for.
        self._lr_tensors: dict[int, tuple[Tensor, float]] = {}

    def _scratch_for(self, p: Tensor, n: int) -> tuple[Tensor, ...]:
        """``n`` scratch tensors like ``p``, kept across steps (made anew if ``p`` changed)."""
        kept = self._scratch.get(p, ())
        if len(kept) < n or any(
            (k.shape, k.dtype, k.device) != (p.shape, p.dtype, p.device) for k in kept
        ):
            kept = tuple(torch.empty_like(p) for _ in range(n))
            self._scratch[p] = kept
        return kept

    def _state_for(self, p: Tensor, group: dict[str, Any]) -> dict[str, Any]:
        """The state of ``p``, created at the first step; its step count on the device that
        the mode computes on (the host for the eager step, ``p``'s device fused)."""
        state = self.state[p]
        count_device = p.device if self._fused_step is not None else torch.device("cpu")
        if not state:
            n_batch_dims, beta1 = group["n_batch_dims"], group["betas"][0]
            state["step"] = torch.zeros((), dtype=torch.float32, device=count_device)
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            # One W per model slice, shaped to broadcast against p.
            w_shape = p.shape[:n_batch_dims] + (1,) * (p.dim() - n_batch_dims)
            state["weight_sum"] = torch.full(
                w_shape, beta1 / (1.0 - beta1), dtype=p.dtype, device=p.device
            )
        elif state["step"].device != count_device:
            # A state saved by the other mode: moved once, not read back every step.
            state["step"] = state["step"].to(count_device)
        return state

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a group; its hyperparameters (defaults or overrides) and parameters are
        validated, and a group that fails is not added."""
        super().add_param_group(param_group)
        group = self.param_groups[-1]
        try:
            _validate(group)
            group["n_batch_dims"] = int(group["n_batch_dims"])  # a NumPy integer too
            for p in group["params"]:
                if p.is_complex():
                    # Adam steps a complex parameter as its real view (|g|^2, not g^2).
                    raise ValueError(
                        f"TAdam does not support complex parameters (got {p.dtype}); "
                        "optimise torch.view_as_real(p) instead"
                    )
                if p.dim() < group["n_batch_dims"]:
                    raise ValueError(
                        f"n_batch_dims={group['n_batch_dims']} exceeds the dimensions of a "
                        f"parameter of shape {tuple(p.shape)}"
                    )
        except ValueError:
            self.param_groups.pop()
            raise

    def _lr_tensor(self, index: int, group: dict[str, Any], like: Tensor) -> Tensor:
        """Group ``index``'s current learning rate as a 0-dim float64 tensor on ``like``'s
        device (kept, and made anew when the group's lr has changed)."""
        lr, value = self._lr_tensors.get(index, (None, None))
        if lr is None or lr.device != like.device or value != group["lr"]:
            lr = torch.tensor(float(group["lr"]), dtype=torch.float64, device=like.device)
            self._lr_tensors[index] = (lr, group["lr"])
        return lr

    def _eager_step(self, p: Tensor, state: dict[str, Any], group: dict[str, Any]) -> None:
        """One t-Adam step of ``p`` in place (module docstring), temporaries in scratch."""
        beta1, beta2 = group["betas"]
        lr, eps, k_dof = group["lr"], group["eps"], group["k_dof"]
        weight_decay, n_batch_dims = group["weight_decay"], group["n_batch_dims"]
        assert p.grad is not None
        state["step"] += 1
        grad = p.grad if weight_decay == 0 else p.grad.add(p, alpha=weight_decay)
        exp_avg, exp_avg_sq = state["exp_avg"], state["exp_avg_sq"]
        d = math.prod(p.shape[n_batch_dims:])
        if _is_adam(k_dof, d, p.dtype):
            (denom,) = self._scratch_for(p, 1)[:1]
            exp_avg.lerp_(grad, 1.0 - beta1)
        else:
            denom, scratch = self._scratch_for(p, 2)[:2]
            weight_sum = state["weight_sum"]
            # Uses the previous m and v: see the module docstring.
            mahalanobis = torch.sub(grad, exp_avg, out=scratch).square_()
            mahalanobis.div_(torch.add(exp_avg_sq, eps, out=denom))
            w = _student_t_weight(mahalanobis, d, k_dof * d, n_batch_dims)
            # m + w/(W+w) (g - m) is the printed W/(W+w) m + w/(W+w) g.
            exp_avg.lerp_(grad, w / (weight_sum + w))
            weight_sum.mul_(2.0 - 1.0 / beta1).add_(w)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
        step = state["step"].item()
        bias_correction1 = 1.0 - beta1**step
        bias_correction2_sqrt = (1.0 - beta2**step) ** 0.5
        # torch.optim.Adam's operations, in place: the same rounding.
        torch.sqrt(exp_avg_sq, out=denom).div_(bias_correction2_sqrt).add_(eps)
        p.addcdiv_(exp_avg, denom, value=-lr / bias_correction1)

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """Perform one t-Adam step; ``closure`` re-evaluates the loss if given."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for index, group in enumerate(self.param_groups):
            stepped = [p for p in group["params"] if p.grad is not None]
            if not stepped:
                continue
            if any(p.grad.is_sparse for p in stepped):
                raise RuntimeError("TAdam does not support sparse gradients")
            states = [self._state_for(p, group) for p in stepped]
            if self._fused_step is None:
                for p, state in zip(stepped, states, strict=True):
                    self._eager_step(p, state, group)
                continue
            beta1, beta2 = group["betas"]
            self._fused_step(
                stepped,
                [p.grad for p in stepped],
                [st["exp_avg"] for st in states],
                [st["exp_avg_sq"] for st in states],
                [st["weight_sum"] for st in states],
                [st["step"] for st in states],
                lr=self._lr_tensor(index, group, stepped[0]),
                beta1=beta1,
                beta2=beta2,
                eps=group["eps"],
                k_dof=group["k_dof"],
                weight_decay=group["weight_decay"],
                n_batch_dims=group["n_batch_dims"],
            )
        return loss
