"""The joint contact model of the several-touch search: one point contact, from the geometry of
a pose pair, explaining both arms' wrenches (:func:`joint_contact`), with the model-error floor
that whitens each arm's residual (:func:`model_error_cov`)."""

from __future__ import annotations

import math
from typing import Any

import torch

from . import fast
from . import geometry as geo
from .point_index import surface_clusters

__all__ = ["JointContact", "joint_contact", "model_error_cov"]


def _cone_costs(R: torch.Tensor, p: torch.Tensor, cone: Any, w: torch.Tensor, W: torch.Tensor):
    """The friction-cone fit's cost ``(...)``: ``W`` the diagonal ``(..., 6)`` of Sigma_m^-1
    (the fused kernel on the CPU, else eager) or the full ``(..., 6, 6)`` (eager)."""
    full = W.dim() == w.dim() + 1
    if not full and fast.enabled() and R.device.type == "cpu" and not torch.is_grad_enabled():
        return fast.cone_fit(R, p, cone, w, W, check=False)[1]
    from .cone import cone_nnls_from_frame

    kind = "full" if full else "diagonal"
    return cone_nnls_from_frame(R, p, cone, w, W, weight_kind=kind, check=False).cost


def model_error_cov(
    wrench: torch.Tensor, cov: torch.Tensor, force_sigma: float, lever_sigma: float
) -> torch.Tensor:
    """``Sigma_m`` plus a model-error floor that scales with the measured force ``|f|``:
    ``(force_sigma |f|)^2`` on each force axis (a relative force error; 0.05 is ~3 deg of
    direction) and ``(lever_sigma |f|)^2`` on each torque axis (a lever-arm error in metres,
    i.e. a contact point that is ``lever_sigma`` off). ``wrench (..., 6)``, ``cov (..., 6, 6)``;
    returns ``(..., 6, 6)``, diagonal where ``cov`` is."""
    for name, v in (("force_sigma", force_sigma), ("lever_sigma", lever_sigma)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"model_error_cov needs a finite {name} >= 0, got {v!r}")
    f = wrench[..., :3].norm(dim=-1, keepdim=True)  # (..., 1)
    add = torch.cat(
        (
            force_sigma * f,
            force_sigma * f,
            force_sigma * f,
            lever_sigma * f,
            lever_sigma * f,
            lever_sigma * f,
        ),
        -1,
    ).square()
    return cov + torch.diag_embed(add.to(cov))


def joint_contact(
    event: Any,
    T_poker: torch.Tensor,
    T_tool: torch.Tensor,
    mu: float,
    n_f: int,
    gap_sigma: float,
    tangency_sigma: float | None = None,
    model_sigma: tuple[float, float] | None = None,
    pairwise: bool = False,
    normals: str = "tool",
) -> dict[str, torch.Tensor]:
    """One contact, from the geometry of a pose pair, explaining both arms' wrenches.

    For every pair ``(i, j)`` of ``T_poker (*B, Np, 4, 4)`` and ``T_tool (*B, Nt, 4, 4)``: the
    poker's surface point deepest in (or nearest to) the tool, ``gap`` its tool SDF (m), and its
    projection ``c`` onto the tool's surface, with the tool's normal there. A single point
    contact at ``c`` must explain the tool arm's wrench (a force in the friction cone about
    the tool's outward normal) and the poker arm's (one about the poker's, the reverse
    normal): ``qp_tool`` and ``qp_poker`` are those fits' whitened residuals (the CPFGrasp QP
    at one fixed point each). ``L_J = qp_tool + qp_poker + (gap / gap_sigma)^2``, plus, with
    ``tangency_sigma``, ``|n_tool + n_poker|^2 / tangency_sigma^2``: touching surfaces are
    tangent, their outward normals opposite (``n_poker`` is the normal of the poker's surface
    sample, so it carries the sampling's resolution).

    ``model_sigma = (force_sigma, lever_sigma)`` adds the model's own error to each arm's
    Sigma_m before whitening (:func:`model_error_cov`): the contact point of a pose pair is
    only as exact as the surface sampling and the SE(2) model (the rig's calibration error is
    outside it), a millimetre or so, while the poking arm's F/T sensor fixes the force's line
    of action to a fraction of that; without the floor one such touch outweighs all others.

    ``pairwise=True`` scores only the pairs ``(T_poker[..., i], T_tool[..., i])`` (both
    ``(*B, N, 4, 4)``), the same values as the diagonal of the full table at a ``1/N`` of the
    work (the pose search's chains).

    ``normals``: which contact normal the friction cones are about. "tool" (default): the
    tool SDF's gradient at the contact. "both": also the poker's own normal at its contact
    sample (reversed), and each pair takes the better of the two explanations (the tangency
    term belongs to the first only). Where the poker's smooth tip or rod rests on an edge or
    corner of the tool, the physical normal is the poker's, and the tool's gradient there is
    tens of degrees off it (docs/multitouch.md, "Edges"); on a face both agree.

    Returns ``{"L_J", "gap", "tangency", "qp_tool", "qp_poker"}``, each ``(*B, Np, Nt)``
    (``(*B, N)`` with ``pairwise``).
    """
    model = JointContact(
        event, mu, n_f, gap_sigma, tangency_sigma, model_sigma, normals, dtype=T_poker.dtype
    )
    return model(T_poker, T_tool, pairwise=pairwise)


class JointContact:
    """:func:`joint_contact` of one event with what does not depend on the pose hypotheses
    prepared once (the hands' frames, the poker's surface samples and their clusters, the
    friction cone, each arm's whitening weights): a search that scores many hypotheses on the
    same touches builds one and calls it. ``model(T_poker, T_tool, pairwise=False)`` returns
    what :func:`joint_contact` returns, the same operations on the same values."""

    def __init__(
        self,
        event: Any,
        mu: float,
        n_f: int,
        gap_sigma: float,
        tangency_sigma: float | None = None,
        model_sigma: tuple[float, float] | None = None,
        normals: str = "tool",
        dtype: torch.dtype | None = None,
    ) -> None:
        from .cone import FrictionCone
        from .cpf import measurement_weight

        if normals not in ("tool", "both"):
            raise ValueError(f"joint_contact: normals must be 'tool' or 'both', got {normals!r}")
        dt = event.poker.wrench.dtype if dtype is None else dtype
        self.event, self.dtype = event, dt
        self.gap_sigma, self.tangency_sigma, self.both = (
            gap_sigma,
            tangency_sigma,
            normals == "both",
        )
        poker, self.tool = event.poker.object, event.tool.object
        self.b = len(event.batch_shape)
        self.lead = (*event.batch_shape, 1, 4, 4)
        self.T_wp0 = event.poker.T_world_ee.reshape(self.lead)
        self.T_wt0 = event.tool.T_world_ee.reshape(self.lead)
        self.T_pe_inv = geo.invert(event.poker.T_world_ee).reshape(self.lead)
        self.pts = torch.as_tensor(poker.surface_points).to(dt)
        self.clusters = surface_clusters(poker, dt)
        self.n_po = torch.as_tensor(poker.surface_normals).to(dt)
        self.cone = FrictionCone(mu, n_f, dtype=dt, device=event.poker.wrench.device)
        self.arms = {}
        for k, arm in (("qp_tool", "tool"), ("qp_poker", "poker")):
            m = getattr(event, arm)
            cov = m.wrench_cov
            if model_sigma is not None:
                cov = model_error_cov(m.wrench, cov, *model_sigma)
            self.arms[k] = (m.wrench, measurement_weight(cov))  # W: (..., 6) or (..., 6, 6)
        # the fused kernel (scope_torch.fast): CPU, diagonal weights, no autograd
        self._fused = (
            event.poker.wrench.device.type == "cpu"
            and dt in (torch.float32, torch.float64)
            and all(W.dim() == w.dim() for w, W in self.arms.values())
            and hasattr(self.tool, "grid_args")
        )
        if self._fused:
            cl = self.clusters
            self._cl = (
                cl.centres.to(dt).contiguous(),
                cl.radii.to(dt).contiguous(),
                cl.members.contiguous(),
                cl.mask.sum(1).contiguous(),
            )

    def __call__(
        self, T_poker: torch.Tensor, T_tool: torch.Tensor, pairwise: bool = False
    ) -> dict[str, torch.Tensor]:
        for name, T in (("T_poker", T_poker), ("T_tool", T_tool)):
            if T.dtype != self.dtype:
                raise ValueError(
                    f"JointContact: {name} must be {self.dtype} (the model's dtype), got {T.dtype}"
                )
            if not bool(torch.isfinite(T).all()):  # the kernel would index the grid with NaN
                raise ValueError(f"JointContact: {name} contains NaN or inf")
        b = self.b
        T_wp = self.T_wp0 @ T_poker  # (*B, Np, 4, 4)
        T_wt = self.T_wt0 @ T_tool
        if pairwise:
            if T_poker.shape != T_tool.shape:
                raise ValueError(
                    "joint_contact(pairwise=True) needs T_poker and T_tool of one shape, got "
                    f"{tuple(T_poker.shape)} and {tuple(T_tool.shape)}"
                )
            T_rel = geo.invert(T_wt) @ T_wp  # poker -> tool, (*B, N, 4, 4)
            Tt = T_tool
            T_et = self.T_pe_inv @ T_wt  # tool -> poker E
        else:
            T_rel = geo.invert(T_wt)[..., None, :, :, :] @ T_wp[..., :, None, :, :]  # poker -> tool
            Tt = T_tool[..., None, :, :, :]
            T_et = self.T_pe_inv[..., None, :, :] @ T_wt[..., None, :, :, :]  # (*B, 1, Nt, 4, 4)
        pair = (1,) if pairwise else (1, 1)
        if (
            self._fused
            and fast.enabled()
            and not (torch.is_grad_enabled() and (T_poker.requires_grad or T_tool.requires_grad))
        ):
            return self._kernel(T_rel, Tt, T_et, pair)
        pts, tool = self.pts, self.tool
        with torch.no_grad():
            gap, i = tool.min_sdf(T_rel, pts, self.clusters)
        q = (T_rel[..., :3, :3] @ pts[i][..., None])[..., 0] + T_rel[..., :3, 3]  # tool frame
        d, g = tool.sdf(q)
        n = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        c = q - d[..., None] * n  # on the tool's surface
        # tangency: the poker's outward normal at its point, in the tool frame, against -n
        n_p = (T_rel[..., :3, :3] @ self.n_po[i][..., None])[..., 0]
        tangency = (n + n_p).square().sum(-1)  # 0 when the normals are opposite; 4 when aligned
        # the tool arm: contact frame (z = the tool's outward normal) and point in its E frame
        R_t = Tt[..., :3, :3] @ geo.rotation_from_z(n)
        r_t = (Tt[..., :3, :3] @ c[..., None])[..., 0] + Tt[..., :3, 3]
        # the poker arm: the same world point, the reverse normal, in the poker's E frame
        R_p = T_et[..., :3, :3] @ geo.rotation_from_z(-n)
        r_p = (T_et[..., :3, :3] @ c[..., None])[..., 0] + T_et[..., :3, 3]
        both = self.both
        if both:  # the second explanation: the normal is the poker's (reversed), same point
            n2 = -n_p / n_p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            R_t = torch.stack((R_t, Tt[..., :3, :3] @ geo.rotation_from_z(n2)))
            R_p = torch.stack((R_p, T_et[..., :3, :3] @ geo.rotation_from_z(-n2)))
            r_t, r_p = torch.stack((r_t, r_t)), torch.stack((r_p, r_p))
        out = {"gap": gap, "tangency": tangency}
        for k, R, r in (("qp_tool", R_t, r_t), ("qp_poker", R_p, r_p)):
            wrench, W = self.arms[k]
            w = wrench.reshape(*wrench.shape[:b], *pair, 6)
            tail = W.shape[b:]
            W = W.reshape(*W.shape[:b], *pair, *tail).expand(*R.shape[:-2], *tail)
            out[k] = _cone_costs(R, r, self.cone, w.expand(*R.shape[:-2], 6), W)
        g2 = (gap / self.gap_sigma).square()
        L = out["qp_tool"] + out["qp_poker"] + g2
        ts = self.tangency_sigma
        if not both:
            out["L_J"] = L if ts is None else L + tangency / ts**2
            return out
        L_tool = L[0] if ts is None else L[0] + tangency / ts**2
        use_poker = L[1] < L_tool
        out["normal_from_poker"] = use_poker
        out["L_J"] = torch.where(use_poker, L[1], L_tool)
        for k in ("qp_tool", "qp_poker"):
            out[k] = torch.where(use_poker, out[k][1], out[k][0])
        return out

    def _kernel(
        self, T_rel: torch.Tensor, Tt: torch.Tensor, T_et: torch.Tensor, pair: tuple
    ) -> dict[str, torch.Tensor]:
        """The same model in one fused kernel call (``joint_contact_pairs``): the eager
        path's operations per placement, in C++ (agreement tested at 1e-11 relative)."""
        b, dt = self.b, self.dtype
        batch = torch.broadcast_shapes(T_rel.shape[:-2], Tt.shape[:-2], T_et.shape[:-2])
        S = math.prod(batch)

        def rows(x: torch.Tensor, tail: tuple) -> torch.Tensor:
            return x.detach().expand(*batch, *tail).reshape(S, math.prod(tail)).contiguous()

        arm = []
        for k in ("qp_tool", "qp_poker"):
            w, W = self.arms[k]
            lead = w.shape[:b]
            arm += [
                rows(w.reshape(*lead, *pair, 6).to(dt), (6,)),
                rows(W.reshape(*W.shape[:b], *pair, 6).to(dt), (6,)),
            ]
        K = self.cone.consts(dt)
        ts = self.tangency_sigma
        out = fast.call(
            "joint_contact_pairs",
            rows(T_rel, (4, 4)),
            rows(Tt, (4, 4)),
            rows(T_et, (4, 4)),
            *arm,
            self.pts.contiguous(),
            self.n_po.contiguous(),
            *self._cl,
            self.tool.sdf_lipschitz,
            *self.tool.grid_args(dt),
            K["E"].contiguous(),
            K["nrm"].contiguous(),
            float(self.gap_sigma),
            0.0 if ts is None else 1.0 / float(ts) ** 2,
            self.both,
        ).reshape(*batch, 6)
        res = {
            "L_J": out[..., 0],
            "gap": out[..., 1],
            "tangency": out[..., 2],
            "qp_tool": out[..., 3],
            "qp_poker": out[..., 4],
        }
        if self.both:
            res["normal_from_poker"] = out[..., 5] > 0
        return res
