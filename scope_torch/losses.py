"""SCOPE's pose-pair losses (the paper's penetration, contact-consistency and force-alignment
equations), batched over pose pairs and differentiable.

Shapes: contact beliefs of the poker ``(..., Np)`` particles and the tool ``(..., Nt)``; every
function returns one value per pair ``(...)``; the caller arranges ``...`` (SCOPE scores all
``N_opp x N_opp`` pairs by broadcasting ``(..., N_opp, 1, N)`` against ``(..., 1, N_opp, N)``).
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = [
    "all_pairs",
    "contact_consistency",
    "force_alignment",
    "penetration_count",
    "penetration_loss",
    "penetration_smooth",
    "scope_score",
    "LOSS_NAMES",
]

LOSS_NAMES = ("penetration", "contact", "force")


def _safe_norm(x: torch.Tensor, eps: float = 1e-18) -> torch.Tensor:
    """Euclidean norm along the last axis with a finite gradient at zero.

    The sum of squares goes through a matrix product with ones: eager torch's reduction over a
    trailing axis of size 3 is several times slower on the CPU (measured)."""
    ones = torch.ones(x.shape[-1], 1, dtype=x.dtype, device=x.device)
    return ((x.square() @ ones)[..., 0] + eps).sqrt()


def _pairwise_weighted_norm(
    a: torch.Tensor, wa: torch.Tensor, b: torch.Tensor, wb: torch.Tensor
) -> torch.Tensor:
    diff = a[..., :, None, :] - b[..., None, :, :]  # (..., Na, Nb, 3)
    return (wa[..., :, None] * wb[..., None, :] * _safe_norm(diff)).sum((-1, -2))


def contact_consistency(
    points_poker: torch.Tensor,
    weights_poker: torch.Tensor,
    points_tool: torch.Tensor,
    weights_tool: torch.Tensor,
) -> torch.Tensor:
    """L_C = sum_{p, t} p_S t_S ||p_c - t_c||: world-frame contact points ``(..., N, 3)`` and
    their normalised particle weights ``(..., N)``; metres."""
    return _pairwise_weighted_norm(points_poker, weights_poker, points_tool, weights_tool)


def force_alignment(
    forces_poker: torch.Tensor,
    weights_poker: torch.Tensor,
    forces_tool: torch.Tensor,
    weights_tool: torch.Tensor,
) -> torch.Tensor:
    """L_F = sum_{p, t} p_S t_S ||-p_F - t_F||: world-frame contact forces ``(..., N, 3)``; N."""
    return _pairwise_weighted_norm(forces_poker, weights_poker, -forces_tool, weights_tool)


def all_pairs(a: torch.Tensor, wa: torch.Tensor, b: torch.Tensor, wb: torch.Tensor) -> torch.Tensor:
    """L_C (or L_F) of every pair of hypotheses at once: ``a (..., Na, N, 3)`` with weights
    ``wa (..., Na, N)`` against ``b (..., Nb, M, 3)``, ``wb (..., Nb, M)`` -> ``(..., Na, Nb)``,
    ``out[i, j] = sum_{p, t} wa[i, p] wb[j, t] ||a[i, p] - b[j, t]||``.

    The same numbers as broadcasting :func:`contact_consistency` over ``(..., Na, 1, N)`` and
    ``(..., 1, Nb, M)``, from one ``torch.cdist`` (exact differences, not the matrix-product
    shortcut) and two weighted sums: what SCOPE scores its N_opp^2 pairs with. For the force
    loss pass ``-forces_tool`` as ``b``. Its gradient at coincident points is not defined; the
    differentiable losses above are the ones to refine with.
    """
    *batch, na, n, _ = a.shape
    nb, m = b.shape[-3], b.shape[-2]
    D = torch.cdist(
        a.reshape(*batch, na * n, 3),
        b.reshape(*batch, nb * m, 3),
        compute_mode="donot_use_mm_for_euclid_dist",
    )  # (..., Na N, Nb M)
    t = (wa.reshape(*batch, na, n, 1) * D.reshape(*batch, na, n, nb * m)).sum(-2)
    return (t * wb.reshape(*batch, 1, nb * m)).reshape(*batch, na, nb, m).sum(-1)


def penetration_count(sdf_values: torch.Tensor) -> torch.Tensor:
    """N_PP: how many of the poker's surface points lie inside the tool, ``(..., M) -> (...)``."""
    return (sdf_values < 0).sum(-1).to(sdf_values.dtype)


def penetration_loss(sdf_values: torch.Tensor, eps_pp: float) -> torch.Tensor:
    """The paper's L_P = max(0, N_PP - eps_PP) (piecewise constant: no useful gradient)."""
    return (penetration_count(sdf_values) - eps_pp).clamp(min=0)


def penetration_smooth(sdf_values: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """A hinge on the signed distance, ``sum relu(margin - sdf)`` (m): zero without overlap,
    growing with depth, with a gradient that pushes points out along the SDF gradient."""
    return (margin - sdf_values).clamp(min=0).sum(-1)


def scope_score(
    l_p: torch.Tensor | None,
    l_c: torch.Tensor | None,
    l_f: torch.Tensor | None,
    eta_p: float,
    eta_c: float,
    eta_f: float = 1.0,
) -> torch.Tensor:
    """S_OPP = eta_P L_P + eta_C L_C + eta_F L_F; a term given as None is switched off."""
    terms: list[Any] = []
    for w, term in ((eta_p, l_p), (eta_c, l_c), (eta_f, l_f)):
        if term is not None:
            terms.append(w * term)
    if not terms:
        raise ValueError("scope_score needs at least one enabled loss term")
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out
