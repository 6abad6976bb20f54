"""Stroke geometry of a poke: where a poker moved along a commanded path first meets a tool.

Pure functions of the geometry they are given (object models, poses), batched over any leading
dimensions (e.g. candidates x pose hypotheses), below both the simulator and the estimator's
planning: the touch rig (:mod:`scope_torch.sim.touch_rig`) executes a poke with the *true*
in-hand poses through :func:`stroke_contact`; the next-touch selector
(:mod:`scope_torch.active`) and the touch planner (:mod:`scope_torch.planning`) call the same
function with *hypothesised* poses to predict what a poke would do. Nothing here reads a rig's
truth, and nothing here imports :mod:`scope_torch.sim`.

The model: the poking hand moves along a piecewise-linear path of hand poses (translation
linear, rotation along the geodesic between consecutive poses). The poker touches the tool at
the first path position where a surface sample of one object reaches the other's surface
(signed distance <= 0): poker samples in the tool's SDF and, with ``both_ways``, tool samples
in the poker's SDF (a sharp tool edge meeting the poker's side between its samples). Positions
are sampled ``substeps`` times per path segment (one batched SDF query for the whole stroke),
then the first crossing is refined by bisection. :func:`line_contact` answers the same question
for a straight stroke (a translation) by conservative advancement: a few queries per stroke
where the tool is far, the same hits and stops as a fine search (the planner's prediction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import geometry as geo
from .point_index import PointClusters, derived_table

__all__ = [
    "StrokeContact",
    "stroke_contact",
    "line_contact",
    "interpolate_path",
    "push_direction",
]


@dataclass
class StrokeContact:
    """Outcome of a stroke, batched over the leading dimensions ``(...)`` of the inputs.

    Attributes:
        hit: ``(...)`` bool, the poker met the tool before the end of the path.
        s: ``(...)`` path parameter where the hand stopped, in ``[0, P - 1]``: pose index plus
            the fraction of the next segment (``P - 1`` for a miss: the end of the stroke).
        T_world_ee_stop: ``(..., 4, 4)`` the poking hand's pose where it stopped.
        contact_point: ``(..., 3)`` world; for a hit the first contact, on the tool's surface
            (and, within the bisection tolerance, the poker's); for a miss the point of the tool
            surface closest to the poker over the stroke.
        normal: ``(..., 3)`` world, the tool's outward surface normal at the contact (for a
            contact found from a tool sample inside the poker, the poker's inward normal there).
        contact_tool: ``(..., 3)`` the contact point in the tool's object frame.
        contact_poker: ``(..., 3)`` the same point in the poker's object frame (at the stop).
        distance: ``(...)`` for a hit the signed gap at the stop (<= 0, within the bisection's
            tolerance of 0); for a miss the closest approach over the sampled positions, m.
    """

    hit: torch.Tensor
    s: torch.Tensor
    T_world_ee_stop: torch.Tensor
    contact_point: torch.Tensor
    normal: torch.Tensor
    contact_tool: torch.Tensor
    contact_poker: torch.Tensor
    distance: torch.Tensor


def axis_angle(v: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vectors ``(..., 3)`` -> rotations ``(..., 3, 3)``."""
    th = v.norm(dim=-1, keepdim=True)[..., None]
    K = geo.skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    small = th < 1e-12
    ths = torch.where(small, torch.ones_like(th), th)
    a = torch.where(small, torch.ones_like(th), torch.sin(ths) / ths)
    b = torch.where(small, 0.5 * torch.ones_like(th), (1 - torch.cos(ths)) / ths**2)
    return eye + a * K + b * (K @ K)


def _so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``(..., 3)`` of rotations ``(..., 3, 3)`` (angles below pi)."""
    tr = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    c = ((tr - 1) / 2).clamp(-1.0, 1.0)
    th = torch.acos(c)
    v = torch.stack(
        (R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1
    )
    s = torch.sin(th)
    small = s.abs() < 1e-9
    scale = torch.where(small, 0.5 + th**2 / 12, th / (2 * torch.where(small, 1.0, s)))
    return v * scale[..., None]


def _interp(A: torch.Tensor, B: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Poses between ``A`` and ``B (..., 4, 4)`` at fractions ``u (...)`` (broadcast)."""
    w = _so3_log(A[..., :3, :3].transpose(-1, -2) @ B[..., :3, :3])
    R = A[..., :3, :3] @ axis_angle(w * u[..., None])
    p = A[..., :3, 3] + u[..., None] * (B[..., :3, 3] - A[..., :3, 3])
    return geo.make_transform(R, p)


def interpolate_path(path: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Hand poses ``(..., 4, 4)`` at path parameters ``s (...)`` in ``[0, P - 1]`` of the
    piecewise-linear path ``path (..., P, 4, 4)`` (``s`` = pose index + segment fraction)."""
    P = path.shape[-3]
    if P == 1:
        return path[..., 0, :, :].expand(*s.shape, 4, 4).clone()
    s = s.to(path.dtype)
    lead = torch.broadcast_shapes(path.shape[:-3], s.shape)
    path = path.expand(*lead, P, 4, 4)
    s = s.expand(lead)
    j = s.floor().clamp(0, P - 2).long()
    u = s - j.to(s.dtype)
    idx = j[..., None, None, None].expand(*lead, 1, 4, 4)
    A = path.gather(-3, idx)[..., 0, :, :]
    B = path.gather(-3, idx + 1)[..., 0, :, :]
    return _interp(A, B, u)


def _clusters(obj, points: torch.Tensor) -> PointClusters:
    """The point clusters of ``points``, kept on the object model per point set (a stroke
    search of many candidates reuses the same surface samples call after call)."""
    pts = points.detach().cpu().contiguous()
    key = ("stroke_clusters", pts.dtype, tuple(pts.shape), hash(pts.numpy().tobytes()))
    return derived_table(obj, key, lambda: PointClusters(pts))


class _Gap:
    """Signed gap between the poker (placed by hand poses) and the fixed tool."""

    def __init__(
        self,
        poker,
        tool,
        T_to_w,
        T_pe_po,
        both_ways,
        poker_points,
        tool_points,
        indexed=False,
        reverse_margin=None,
    ):
        self.poker, self.tool = poker, tool
        self.indexed = indexed
        self.reverse_margin = reverse_margin
        self.T_to_w, self.T_pe_po = T_to_w, T_pe_po
        self.both = both_ways
        dt = T_to_w.dtype
        self.pp = (poker.surface_points if poker_points is None else poker_points).to(dt)
        self.tp = (tool.surface_points if tool_points is None else tool_points).to(dt)
        # 1 cm clusters of each point set: the fused gap search skips the far ones exactly
        self.pp_clusters = _clusters(poker, self.pp)
        self.tp_clusters = _clusters(tool, self.tp) if both_ways else None

    def __call__(self, T_w_pe: torch.Tensor, detail: bool = False):
        """``T_w_pe (..., M, 4, 4)`` -> gap ``(..., M)`` (and the contact details)."""
        T_to_po = self.T_to_w[..., None, :, :] @ T_w_pe @ self.T_pe_po[..., None, :, :]
        if not detail:
            return self.search_gap(T_to_po)
        if self.indexed:
            return self._indexed_detail(T_to_po)
        pf = geo.transform_points(T_to_po, self.pp)  # (..., M, Np, 3) tool frame
        df, gf = self.tool.sdf(pf, compute_grad=detail)
        gap_f, i_f = df.min(-1)
        if not self.both:
            gap = gap_f
        else:
            T_po_to = geo.invert(T_to_po)
            pr = geo.transform_points(T_po_to, self.tp)  # (..., M, Nt, 3) poker frame
            dr, gr = self.poker.sdf(pr, compute_grad=detail)
            gap_r, i_r = dr.min(-1)
            gap = torch.minimum(gap_f, gap_r)

        def take(x, i):
            return x.gather(-2, i[..., None, None].expand(*i.shape, 1, x.shape[-1]))[..., 0, :]

        # forward: a poker sample, projected onto the tool's surface along the SDF gradient
        p = take(pf, i_f)
        g = take(gf, i_f)
        n_f = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        c_f = p - gap_f[..., None] * n_f
        n_f2 = self.tool.sdf(c_f, compute_grad=True)[1]
        n_f2 = n_f2 / n_f2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        if not self.both:
            return gap, c_f, n_f2, T_to_po
        # reverse: a tool sample (on the tool's surface); normal = the poker's, reversed
        c_r = take(self.tp.expand(*pr.shape), i_r)
        g_r = take(gr, i_r)  # poker frame
        g_r = geo.transform_vectors(T_to_po, g_r[..., None, :])[..., 0, :]
        n_r = -g_r / g_r.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        rev = (gap_r < gap_f)[..., None]
        return gap, torch.where(rev, c_r, c_f), torch.where(rev, n_r, n_f2), T_to_po

    def search_gap(self, T_to_po: torch.Tensor) -> torch.Tensor:
        """The search's gap ``(...)`` at poker-in-tool placements ``T_to_po (..., 4, 4)``: only
        the smallest value per placement (a fused query on the CPU)."""
        gap, _ = self.tool.min_sdf(T_to_po, self.pp, self.pp_clusters)
        if not self.both:
            return gap
        if self.reverse_margin is None:
            rev, _ = self.poker.min_sdf(geo.invert(T_to_po), self.tp, self.tp_clusters)
            return torch.minimum(gap, rev)
        # the reverse test only where it can change the hit: a forward gap above the
        # margin means the surfaces are apart, so no tool sample is inside the poker
        near = gap <= self.reverse_margin
        rev, _ = self.poker.min_sdf(geo.invert(T_to_po[near]), self.tp, self.tp_clusters)
        gap = gap.clone()
        gap[near] = torch.minimum(gap[near], rev)
        return gap

    def _indexed_detail(self, T_to_po: torch.Tensor):
        """The contact details from the fused search's deepest samples: SDF values and
        gradients at those samples only, not at every sample of every pose."""

        def at(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
            return (T[..., :3, :3] @ pts[..., None])[..., 0] + T[..., :3, 3]

        _, i_f = self.tool.min_sdf(T_to_po, self.pp, self.pp_clusters)
        p = at(T_to_po, self.pp[i_f])  # (..., M, 3) tool frame
        gap_f, g = self.tool.sdf(p, compute_grad=True)
        n_f = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        c_f = p - gap_f[..., None] * n_f
        n_f2 = self.tool.sdf(c_f, compute_grad=True)[1]
        n_f2 = n_f2 / n_f2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        if not self.both:
            return gap_f, c_f, n_f2, T_to_po
        T_po_to = geo.invert(T_to_po)
        _, i_r = self.poker.min_sdf(T_po_to, self.tp, self.tp_clusters)
        c_r = self.tp[i_r]  # on the tool's surface
        gap_r, g_r = self.poker.sdf(at(T_po_to, c_r), compute_grad=True)
        g_r = (T_to_po[..., :3, :3] @ g_r[..., None])[..., 0]
        n_r = -g_r / g_r.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        rev = (gap_r < gap_f)[..., None]
        gap = torch.minimum(gap_f, gap_r)
        return gap, torch.where(rev, c_r, c_f), torch.where(rev, n_r, n_f2), T_to_po


def _check_poses(**poses: torch.Tensor) -> None:
    for name, T in poses.items():
        if T.dim() < 2 or T.shape[-2:] != (4, 4):
            raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(T.shape)}")


def _placed_gap(poker, tool, path_lead, grasps, opts) -> tuple[torch.Size, torch.Tensor, _Gap]:
    """The checks and set-up the two stroke searches share: ``grasps`` the poses
    ``(T_ee_obj_poker, T_world_ee_tool, T_ee_obj_tool)``, ``opts`` the options ``(both_ways,
    poker_points, tool_points, indexed_detail, reverse_margin)``; ``path_lead`` the stroke's own
    batch dimensions. Returns the broadcast batch shape, ``T_world_tool`` and the gap."""
    T_ee_obj_poker, T_world_ee_tool, T_ee_obj_tool = grasps
    reverse_margin = opts[-1]
    if reverse_margin is not None and not (
        isinstance(reverse_margin, (int, float))
        and not isinstance(reverse_margin, bool)
        and math.isfinite(reverse_margin)
        and reverse_margin >= 0
    ):
        raise ValueError(
            f"reverse_margin must be None or a finite number >= 0 (m), got {reverse_margin!r}"
        )
    _check_poses(
        T_ee_obj_poker=T_ee_obj_poker, T_world_ee_tool=T_world_ee_tool, T_ee_obj_tool=T_ee_obj_tool
    )
    lead = torch.broadcast_shapes(
        path_lead, T_ee_obj_poker.shape[:-2], T_world_ee_tool.shape[:-2], T_ee_obj_tool.shape[:-2]
    )
    T_pe_po = T_ee_obj_poker.expand(*lead, 4, 4)
    T_w_to = (T_world_ee_tool @ T_ee_obj_tool).expand(*lead, 4, 4)
    return lead, T_w_to, _Gap(poker, tool, geo.invert(T_w_to), T_pe_po, *opts)


def _contact(
    gap_fn: _Gap,
    T_w_to: torch.Tensor,
    T_detail: torch.Tensor,
    hit: torch.Tensor,
    s_stop: torch.Tensor,
    T_stop: torch.Tensor,
    miss_distance: torch.Tensor,
) -> StrokeContact:
    """The :class:`StrokeContact` of the strokes' detail poses ``T_detail (..., 4, 4)`` (the
    contact of a hit, the closest approach of a miss, whose distance is ``miss_distance``)."""
    g_d, c_to, n_to, T_to_po = gap_fn(T_detail[..., None, :, :], detail=True)
    g_d, c_to, n_to, T_to_po = g_d[..., 0], c_to[..., 0, :], n_to[..., 0, :], T_to_po[..., 0, :, :]
    c_w = geo.transform_points(T_w_to, c_to[..., None, :])[..., 0, :]
    n_w = geo.transform_vectors(T_w_to, n_to[..., None, :])[..., 0, :]
    c_po = geo.transform_points(geo.invert(T_to_po), c_to[..., None, :])[..., 0, :]
    distance = torch.where(hit, g_d, miss_distance)
    return StrokeContact(hit, s_stop, T_stop, c_w, n_w, c_to, c_po, distance)


def stroke_contact(
    poker,
    tool,
    T_world_ee_path: torch.Tensor,
    T_ee_obj_poker: torch.Tensor,
    T_world_ee_tool: torch.Tensor,
    T_ee_obj_tool: torch.Tensor,
    substeps: int = 4,
    n_bisect: int = 14,
    both_ways: bool = True,
    poker_points: torch.Tensor | None = None,
    tool_points: torch.Tensor | None = None,
    indexed_detail: bool = False,
    reverse_margin: float | None = None,
) -> StrokeContact:
    """Where the poker, moved along a commanded path of the poking hand, first meets the tool.

    Args:
        poker, tool: ObjectModels (surface samples and SDF).
        T_world_ee_path: ``(..., P, 4, 4)`` poking-hand poses along the stroke, in order
            (P >= 2).
        T_ee_obj_poker: ``(..., 4, 4)`` the poker's in-hand pose (true, or a hypothesis).
        T_world_ee_tool: ``(..., 4, 4)`` the holding hand's pose (fixed over the stroke).
        T_ee_obj_tool: ``(..., 4, 4)`` the tool's in-hand pose (true, or a hypothesis).
            The leading dimensions of the four broadcast against each other.
        substeps: positions sampled per path segment before the bisection (a contact that
            starts and ends between two samples is missed: keep the spacing below the
            objects' thinnest feature; the rig's strokes sample every 1 mm).
        n_bisect: bisection steps on the first segment in contact (each halves the bracket).
        both_ways: also test the tool's samples against the poker's SDF.
        poker_points, tool_points: the surface samples to test (default: all of each
            object's ``surface_points``; a subset trades accuracy for speed).
        indexed_detail: find the contact's samples with the fused gap search
            (:meth:`~scope_torch.objects.ObjectModel.min_sdf`) and evaluate SDF gradients at
            those samples only, instead of at every sample: the same contact but where two
            samples tie for the minimum within rounding, at a fraction of the cost (what
            :func:`~scope_torch.active.predict_touches` uses; the rig's own touches use the
            exhaustive pass).
        reverse_margin: with ``both_ways``, test the tool's samples only at the stroke
            positions whose forward gap (the poker's samples in the tool) is at most this (m);
            elsewhere the gap is the forward one. It leaves every hit and stop unchanged when
            it is at least the poker samples' coverage radius of its surface plus both SDFs'
            error bounds (a forward gap above that means the surfaces are apart); a miss's
            closest approach may then read a little larger. None: the reverse test everywhere.
    Returns:
        :class:`StrokeContact` with the batch shape of the broadcast inputs. A stroke already
        in contact at its first pose stops there (``s = 0``).
    """
    if T_world_ee_path.dim() < 3 or T_world_ee_path.shape[-2:] != (4, 4):
        raise ValueError(
            f"T_world_ee_path must have shape (..., P, 4, 4), got {tuple(T_world_ee_path.shape)}"
        )
    P = T_world_ee_path.shape[-3]
    if P < 2:
        raise ValueError(f"T_world_ee_path needs at least 2 poses, got P = {P}")
    if int(substeps) < 1 or int(n_bisect) < 0:
        raise ValueError("substeps must be >= 1 and n_bisect >= 0")
    opts = (both_ways, poker_points, tool_points, indexed_detail, reverse_margin)
    grasps = (T_ee_obj_poker, T_world_ee_tool, T_ee_obj_tool)
    lead, T_w_to, gap_fn = _placed_gap(poker, tool, T_world_ee_path.shape[:-3], grasps, opts)
    path = T_world_ee_path.expand(*lead, P, 4, 4)
    dt = path.dtype

    # 1. the sampled stroke: one batched query over all positions
    n = int(substeps)
    s_grid = torch.cat(
        (
            (torch.arange(P - 1, dtype=dt)[:, None] + torch.arange(n, dtype=dt) / n).reshape(-1),
            torch.tensor([P - 1.0], dtype=dt),
        )
    )  # (M,)
    M = s_grid.numel()
    # (the path's own batch dims: strokes shared by several placements are interpolated once)
    poses = interpolate_path(T_world_ee_path[..., None, :, :, :], s_grid)
    gap = gap_fn(poses).expand(*lead, M)  # (..., M)
    inside = gap <= 0
    hit = inside.any(-1)
    last = torch.full(hit.shape, M - 1, dtype=torch.long)
    first = torch.where(hit, inside.to(dt).argmax(-1), last)  # argmax: the first True
    # 2. bisection on the bracket (s[first - 1], s[first]]; a stroke in contact at its start
    # stops there, a miss at the end of the stroke
    hi = s_grid[first]
    lo = torch.where(first > 0, s_grid[(first - 1).clamp_min(0)], hi)
    for _ in range(int(n_bisect)):
        mid = 0.5 * (lo + hi)
        g_mid = gap_fn(interpolate_path(path, mid)[..., None, :, :])[..., 0]
        touch = g_mid <= 0
        hi = torch.where(touch, mid, hi)
        lo = torch.where(touch, lo, mid)
    # 3. the contact (hit) or the closest approach (miss)
    ar = torch.arange(M)
    upto = torch.where(ar <= first[..., None], gap, torch.full_like(gap, float("inf")))
    closest = upto.argmin(-1)
    s_detail = torch.where(hit, hi, s_grid[closest])
    T_detail = interpolate_path(path, s_detail)
    s_stop = torch.where(hit, hi, torch.full_like(hi, P - 1.0))
    T_stop = torch.where(hit[..., None, None], T_detail, path[..., -1, :, :])
    return _contact(gap_fn, T_w_to, T_detail, hit, s_stop, T_stop, upto.amin(-1))


def line_contact(
    poker,
    tool,
    T_world_ee_start: torch.Tensor,
    T_world_ee_end: torch.Tensor,
    T_ee_obj_poker: torch.Tensor,
    T_world_ee_tool: torch.Tensor,
    T_ee_obj_tool: torch.Tensor,
    step: float = 0.004,
    n_bisect: int = 5,
    both_ways: bool = True,
    poker_points: torch.Tensor | None = None,
    tool_points: torch.Tensor | None = None,
    indexed_detail: bool = False,
    reverse_margin: float | None = None,
) -> StrokeContact:
    """:func:`stroke_contact` for a straight stroke: the poking hand translated from
    ``T_world_ee_start`` to ``T_world_ee_end`` (``(..., 4, 4)``, the same rotation), the first
    contact found by conservative advancement instead of a fixed grid of positions.

    Each stroke advances by its gap over a Lipschitz bound of the gap along the line (the
    SDFs' :attr:`~scope_torch.objects.ObjectModel.sdf_lipschitz` plus 1 for the
    extrapolation outside their grids; with ``reverse_margin`` the gap less that margin, since
    a tool sample inside the poker can only hide within it), but at least ``step`` (m): no
    contact of the tested samples is skipped where the gap is above ``step`` times the bound,
    and none thinner than ``step`` along the line is found, as with :func:`stroke_contact`'s
    positions ``step`` apart. Far from the tool the strokes take long steps, so a stroke costs
    a few queries instead of one per position. Then ``n_bisect`` bisections of the bracket.

    Returns a :class:`StrokeContact` whose ``s`` is the travelled fraction in ``[0, 1]`` (the
    path parameter of the two-pose path start, end); other fields as :func:`stroke_contact`'s.
    """
    _check_poses(T_world_ee_start=T_world_ee_start, T_world_ee_end=T_world_ee_end)
    if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
        raise ValueError(f"step must be a finite length > 0 (m), got {step!r}")
    if int(n_bisect) < 0:
        raise ValueError("n_bisect must be >= 0")
    opts = (both_ways, poker_points, tool_points, indexed_detail, reverse_margin)
    grasps = (T_ee_obj_poker, T_world_ee_tool, T_ee_obj_tool)
    ends = torch.broadcast_shapes(T_world_ee_start.shape[:-2], T_world_ee_end.shape[:-2])
    lead, T_w_to, gap_fn = _placed_gap(poker, tool, ends, grasps, opts)
    A = T_world_ee_start.expand(*lead, 4, 4)
    E = T_world_ee_end.expand(*lead, 4, 4)
    if A.numel() and float((A[..., :3, :3] - E[..., :3, :3]).abs().amax()) > 1e-6:
        raise ValueError("line_contact: the start and end poses must have the same rotation")
    dt = A.dtype
    N = A[..., 0, 0].numel()
    A_f = A.reshape(N, 4, 4)
    T_to_w_f, T_pe_po_f = gap_fn.T_to_w.reshape(N, 4, 4), gap_fn.T_pe_po.reshape(N, 4, 4)
    delta = (E[..., :3, 3] - A[..., :3, 3]).reshape(N, 3)
    length = delta.norm(dim=-1)
    # the gap of a translated point set is Lipschitz with sqrt(L^2 + 1) (L the interpolant's,
    # + 1 for the distance to the grid box outside it, in the orthogonal direction)
    lip = math.sqrt(tool.sdf_lipschitz**2 + 1.0)
    if both_ways:
        lip = max(lip, math.sqrt(poker.sdf_lipschitz**2 + 1.0))
    margin = float(reverse_margin) if (both_ways and reverse_margin is not None) else None

    def at(u: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        T = A_f[rows].clone()
        T[:, :3, 3] = T[:, :3, 3] + u[:, None] * delta[rows]
        return T

    def gap_at(u: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        return gap_fn.search_gap(T_to_w_f[rows] @ at(u, rows) @ T_pe_po_f[rows])

    def bound_at(u: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The gap (as the search reads it: <= 0 is a contact) and a lower bound of the
        distance the stroke can go before it can reach 0, times the Lipschitz bound."""
        T_to_po = T_to_w_f[rows] @ at(u, rows) @ T_pe_po_f[rows]
        fwd, _ = tool.min_sdf(T_to_po, gap_fn.pp, gap_fn.pp_clusters)
        if not both_ways:
            return fwd, fwd
        # the reverse test only where it can decide the hit (margin): elsewhere no tool sample
        # is within (forward gap - margin) of entering the poker
        near = fwd <= (margin if margin is not None else math.inf)
        rev, _ = poker.min_sdf(geo.invert(T_to_po[near]), gap_fn.tp, gap_fn.tp_clusters)
        g = fwd.clone()
        g[near] = torch.minimum(fwd[near], rev)
        room = torch.where(near, g, fwd - (margin if margin is not None else 0.0))
        return g, room

    u = torch.zeros(N, dtype=dt)
    lo = torch.zeros(N, dtype=dt)
    hit = torch.zeros(N, dtype=torch.bool)
    done = length <= 0
    best = torch.full((N,), math.inf, dtype=dt)
    u_best = torch.zeros(N, dtype=dt)
    du_min = step / length.clamp_min(1e-12)
    for _ in range(int(math.ceil(float(length.max()) / step)) + 2 if N else 0):
        rows = torch.nonzero(~done).flatten()
        if len(rows) == 0:
            break
        ur = u[rows]
        g, room = bound_at(ur, rows)
        closer = g < best[rows]
        best[rows] = torch.where(closer, g, best[rows])
        u_best[rows] = torch.where(closer, ur, u_best[rows])
        inside = g <= 0
        hit[rows[inside]] = True
        end = ~inside & (ur >= 1)
        done[rows[inside | end]] = True
        go = ~(inside | end)
        r_go = rows[go]
        lo[r_go] = ur[go]
        adv = torch.maximum(room[go] / lip / length[r_go], du_min[r_go])
        u[r_go] = (ur[go] + adv).clamp(max=1.0)
    # a row still going after the budget (rounding) is read as a miss at the end
    u = torch.where(hit, u, torch.ones_like(u))
    lo = torch.where(hit, torch.minimum(lo, u), u)
    hi = u.clone()
    rows = torch.nonzero(hit & (hi > 0)).flatten()
    for _ in range(int(n_bisect) if len(rows) else 0):
        mid = 0.5 * (lo[rows] + hi[rows])
        touch = gap_at(mid, rows) <= 0
        hi[rows] = torch.where(touch, mid, hi[rows])
        lo[rows] = torch.where(touch, lo[rows], mid)
    all_rows = torch.arange(N)
    u_detail = torch.where(hit, hi, u_best)
    T_detail = at(u_detail, all_rows).reshape(*lead, 4, 4)
    hit = hit.reshape(lead)
    s_stop = torch.where(hit, hi.reshape(lead), torch.ones_like(hi).reshape(lead))
    T_stop = torch.where(hit[..., None, None], T_detail, E)
    return _contact(gap_fn, T_w_to, T_detail, hit, s_stop, T_stop, best.reshape(lead))


def push_direction(direction: torch.Tensor, normal: torch.Tensor, mu: float) -> torch.Tensor:
    """Unit direction ``(..., 3)`` of the force a push along ``direction`` applies through a
    contact with outward normal ``normal`` (of the pushed body), with friction ``mu``.

    A push inside the friction cone about ``-normal`` keeps its direction (the contact sticks);
    one outside it is projected onto the cone's boundary in the plane of the push and the
    normal (the contact slides, friction at its limit ``mu``). A push that does not press into
    the surface at all becomes ``-normal + mu t`` with ``t`` its tangential direction.
    """
    d = direction / direction.norm(dim=-1, keepdim=True)
    n = normal / normal.norm(dim=-1, keepdim=True)
    a = -(d * n).sum(-1, keepdim=True)  # the part pressing into the surface
    t = d + a * n  # tangential part
    tn = t.norm(dim=-1, keepdim=True)
    inside = tn <= mu * a
    t_hat = t / tn.clamp_min(1e-12)
    edge = -n + mu * t_hat
    edge = edge / edge.norm(dim=-1, keepdim=True)
    return torch.where(inside, d, edge)
