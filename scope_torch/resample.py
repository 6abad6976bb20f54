"""Particle-filter utilities shared by the contact and pose filters: log-weights and resampling."""

from __future__ import annotations

import torch

__all__ = ["normalize_log_weights", "low_variance_resample", "systematic_positions"]


def normalize_log_weights(log_w: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Return log-weights that sum to one along ``dim`` (logsumexp, never all -inf).

    Rows whose log-weights are all ``-inf`` (or NaN) become uniform rather than NaN.
    """
    bad = ~torch.isfinite(log_w)
    allbad = bad.all(dim=dim, keepdim=True)
    log_w = torch.where(bad, torch.full_like(log_w, -torch.inf), log_w)
    log_w = torch.where(allbad, torch.zeros_like(log_w), log_w)
    # shift by the row maximum first: exact in float32 even for log-weights of size 1e4
    log_w = log_w - log_w.amax(dim=dim, keepdim=True)
    return log_w - torch.logsumexp(log_w, dim=dim, keepdim=True)


def systematic_positions(u: torch.Tensor, n: int) -> torch.Tensor:
    """Positions ``(u + k) / n`` for k = 0..n-1; ``u (...,)`` uniform in [0, 1)."""
    k = torch.arange(n, dtype=u.dtype, device=u.device)
    return (u[..., None] + k) / n


def low_variance_resample(
    log_w: torch.Tensor,
    n: int | None = None,
    generator: torch.Generator | None = None,
    u: torch.Tensor | None = None,
    *,
    normalized: bool = False,
) -> torch.Tensor:
    """Low-variance (systematic) resampling, batched over all leading dimensions.

    Args:
        log_w: ``(..., N)`` unnormalised log-weights.
        n: number of draws (default N).
        generator: torch.Generator for the single uniform offset per row.
        u: optional ``(...)`` offsets in [0, 1) to use instead of drawing them.
        normalized: the caller guarantees that ``log_w`` is already normalised along its last
            axis (``logsumexp == 0`` up to rounding, no NaN or +inf; ``-inf`` entries, weight
            0, are fine), as :func:`normalize_log_weights` returns it: the normalisation is
            skipped and the weights are ``exp(log_w)``. Nothing is checked; False (the
            default) normalises.

    Returns:
        ``(..., n)`` int64 indices into the last dimension of ``log_w``. Each index i appears
        ``floor(n w_i)`` or ``ceil(n w_i)`` times, so the expected count is ``n w_i`` (unbiased).
    """
    n = log_w.shape[-1] if n is None else n
    w = (log_w.detach() if normalized else normalize_log_weights(log_w.detach())).exp()
    cdf = torch.cumsum(w, -1)
    cdf = cdf / cdf[..., -1:]  # exact 1 at the end despite rounding
    if u is None:
        u = torch.rand(log_w.shape[:-1], dtype=w.dtype, device=w.device, generator=generator)
    pos = systematic_positions(u.to(w.dtype), n)
    idx = torch.searchsorted(cdf.contiguous(), pos.contiguous(), right=True)
    return idx.clamp_(max=log_w.shape[-1] - 1)
