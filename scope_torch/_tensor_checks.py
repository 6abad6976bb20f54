"""Input checks and float-mask helpers shared by the two exact solvers (:mod:`scope_torch.nnls`,
:mod:`scope_torch.cone`).

The checks raise ``ValueError`` naming the argument; they cost about one reduction per tensor
(plus a batched Cholesky for a full weight matrix), so the solvers can skip them in hot loops
(``check=False``).

Implementation note: in this CPU build of PyTorch, comparisons, ``where``, bool casts and
``argmax`` over a leading dimension are several times slower than float arithmetic, so the
solvers' kernels build their masks as exact 0/1 floats from ``sign``/``clamp``
(:func:`nonneg`) and reduce with ``amax``/``amin``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "as_tensor",
    "as_tensors",
    "batch_shape",
    "check_finite",
    "check_weight",
    "needs_grad",
    "nonneg",
    "same_kind",
    "weight_is_full",
    "whiten_full",
]


def as_tensor(x, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name} must be float32 or float64, got {x.dtype}")
    return x


def same_kind(ref: Tensor, ref_name: str, **others: Tensor | None) -> None:
    for name, t in others.items():
        if t is None:
            continue
        if t.dtype != ref.dtype:
            raise ValueError(f"{name} has dtype {t.dtype} but {ref_name} has {ref.dtype}")
        if t.device != ref.device:
            raise ValueError(f"{name} is on {t.device} but {ref_name} is on {ref.device}")


def as_tensors(**named) -> tuple[Tensor, ...]:
    """:func:`as_tensor` of each named argument, in order."""
    return tuple(as_tensor(x, name) for name, x in named.items())


def check_finite(**named: Tensor | None) -> None:
    """ValueError naming the first of the tensors that holds a NaN or inf."""
    for name, t in named.items():
        # one reduction: NaN/inf make the sum non-finite (an overflowing sum of finite values
        # is re-checked elementwise)
        if t is None or t.numel() == 0 or bool(torch.isfinite(t.sum())):
            continue
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} contains NaN or inf")


def batch_shape(**shapes) -> torch.Size:
    """The broadcast of the named batch shapes; ValueError naming them where they do not."""
    try:
        return torch.broadcast_shapes(*shapes.values())
    except RuntimeError as exc:
        names = ", ".join(shapes)
        raise ValueError(f"batch dimensions of {names} do not broadcast: {exc}") from None


def weight_is_full(weight: Tensor, m: int, weight_kind: str) -> bool:
    if weight_kind == "diagonal":
        return False
    if weight_kind == "full":
        return True
    if weight_kind != "auto":
        raise ValueError(f"weight_kind must be 'auto', 'diagonal' or 'full', got {weight_kind!r}")
    return weight.ndim >= 2 and tuple(weight.shape[-2:]) == (m, m)


def check_weight(weight: Tensor, m: int, full: bool, check: bool) -> None:
    if full:
        if weight.ndim < 2 or tuple(weight.shape[-2:]) != (m, m):
            raise ValueError(
                f"weight must be (..., {m}) or (..., {m}, {m}), got {tuple(weight.shape)}"
            )
    elif weight.ndim < 1 or weight.shape[-1] != m:
        raise ValueError(f"weight must be (..., {m}) or (..., {m}, {m}), got {tuple(weight.shape)}")
    if not check:
        return
    check_finite(weight=weight)
    if not full:
        if weight.numel() and not bool(weight.amin() > 0):
            raise ValueError("weight (diagonal of W) must be strictly positive")
        return
    wt = weight.transpose(-1, -2)
    scale = weight.abs().amax(dim=(-1, -2), keepdim=True)
    tol = 1e3 * torch.finfo(weight.dtype).eps * scale
    if not bool(((weight - wt).abs() <= tol).all()):
        raise ValueError("weight (full W) must be symmetric")
    info = torch.linalg.cholesky_ex(0.5 * (weight + wt))[1]
    if bool((info != 0).any()):
        raise ValueError("weight (full W) must be positive definite")


def whiten_full(weight: Tensor) -> Tensor:
    """``L^T`` with ``W = L L^T`` (W symmetrised), so ``r^T W r = |L^T r|^2``."""
    L = torch.linalg.cholesky_ex(0.5 * (weight + weight.transpose(-1, -2)))[0]
    return L.transpose(-1, -2)


def nonneg(x: Tensor) -> Tensor:
    """Exact 0/1 float indicator of ``x >= 0`` from fast float ops (in this CPU build,
    comparisons, ``where`` and bool casts are several times slower than float arithmetic)."""
    return (torch.sign(x) + 1.0).clamp_max_(1.0)


def needs_grad(*ts: Tensor | None) -> bool:
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in ts)
